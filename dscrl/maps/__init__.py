"""dscrl.maps."""
