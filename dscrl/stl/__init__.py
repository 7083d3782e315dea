"""dscrl.stl."""
