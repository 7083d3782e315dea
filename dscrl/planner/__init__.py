"""dscrl.planner."""
