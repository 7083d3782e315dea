"""dscrl.losses: the planner objectives and the Lagrange multiplier that weighs phi.

- :class:`STLConstrainedPGLoss`: the paper's eq. (4), policy gradient on r^h plus lambda * phi
  backpropagated through the reparameterised plan;
- :class:`RewardShapingLoss`: eq. (5), phi folded into the reward (baseline);
- :class:`RewardMachineLoss`: reward shaped by progress along a given region order (baseline);
- :class:`PIDLagrangian`: lambda by the PID Lagrangian of Stooke, Achiam and Abbeel (2020).

The three losses share one constructor ``(planner, task, lagrangian=, semantics=,
temperature=, baseline=, ...)``, the same keys and the same logged entries, so a recipe swaps
them by changing the class. See ``docs/losses.md``.
"""

from dscrl.losses.common import (ESTIMATORS, LearnedBaseline, PlannerLoss, fit_length_model, group_baseline,
                                 plan_length, planner_step)
from dscrl.losses.lagrangian import PIDLagrangian
from dscrl.losses.reward_machine import RewardMachineLoss
from dscrl.losses.reward_shaping import RewardShapingLoss
from dscrl.losses.stl_constrained import STLConstrainedPGLoss

__all__ = [
    "planner_step",
    "STLConstrainedPGLoss",
    "RewardShapingLoss",
    "RewardMachineLoss",
    "PIDLagrangian",
    "PlannerLoss",
    "LearnedBaseline",
    "group_baseline",
    "fit_length_model",
    "plan_length",
    "ESTIMATORS",
]
