"""dscrl.envs."""
