"""dscrl.losses."""
