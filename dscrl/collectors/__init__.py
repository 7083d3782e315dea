"""dscrl.collectors."""
