"""dscrl.planner: the planning policy pi^h (section 4-A-2, figure 2, eq. 6) and control modules (section 4-B).

- :class:`PlanningPolicy`: mask + start -> plan ``tau = (g_0..g_T)``, a TensorDict module.
- :class:`BestOfNPlans`: deploys the most robust of N plans (sample and verify by exact phi).
- :class:`WidePassagePlans`: closes the tight passage a plan squeezes through and plans again.
- :class:`RefinedPlans`: refines deployed plans that fall short of phi's margin by gradient ascent on phi.
- :class:`MapEncoder`: the frozen map encoder; :mod:`dscrl.planner.pretrain` pre-trains it
  (``python -m dscrl.planner.pretrain``), weights cached in :func:`cache_dir`.
- :func:`make_control_modules`: goal-conditioned actor / critic for torchrl's ``ClipPPOLoss``.
"""

from dscrl.planner.control import GoalConditionedMLP, make_control_modules
from dscrl.planner.encoder import ENCODER_CACHE_ENV, MapEncoder, cache_dir
from dscrl.planner.passages import WidePassagePlans
from dscrl.planner.policy import PlanningPolicy, masks_from_images, tanh_deviation_log_prob
from dscrl.planner.refine import RefinedPlans
from dscrl.planner.select import BestOfNPlans, exact_phi_score, plan_score

__all__ = ["PlanningPolicy", "BestOfNPlans", "RefinedPlans", "WidePassagePlans", "plan_score", "exact_phi_score", "MapEncoder", "cache_dir", "ENCODER_CACHE_ENV", "make_control_modules",
           "GoalConditionedMLP", "masks_from_images", "tanh_deviation_log_prob"]
