"""dscrl: planning and control policies constrained by differentiable Signal Temporal Logic.

Packages: ``dscrl.stl`` (specs and robustness), ``dscrl.maps`` (layouts, masks, signed distance
fields), ``dscrl.envs`` (TurtleBot3 and Doggo), ``dscrl.planner`` (planning policy and control
modules), ``dscrl.losses`` (planner objectives), ``dscrl.collectors`` (plan-then-follow
collection) and ``dscrl.eval`` (success rate and time to reach).
"""

__version__ = "0.1.0"
