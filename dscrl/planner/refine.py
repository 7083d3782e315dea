"""Test-time refinement: gradient ascent on phi(tau) of the deployed plans that fall short.

The planning policy is trained to put phi(tau) past a margin on random maps, and on a held-out
map some of its deterministic plans fall just short (most failures are a subgoal a few centimetres
inside an obstacle's band, ``docs/results/planner.md``). phi is differentiable in the plan and needs
only the map's SDF, which deployment has, so those plans can be repaired where they are: a few
Adam steps on the plan's pre-tanh deviations (eq. 6's parameters, so every refined plan still keeps
consecutive subgoals within ``delta_g``) against the same hinge the planner trained on,
``relu(margin - phi_sound)``, then the deployed clearance projection. A refined plan is kept only
where its *exact* phi is higher than the original's, so refinement never lowers the deployed
robustness, and a kept plan with phi > 0 is still a verified one.

Why segment points too (``segment_points = K``). phi's ``G avoid`` reads the subgoals only, while
the robot drives the straight segments between them. On the co-learning evaluation every plan
whose segment passed within the robot radius of an obstacle failed (6 of 8 failures of 100
Sequence episodes, none of the 92 successes): the controller drives at a subgoal behind a corner
and the collision monitor holds it there. With K > 0 the score refined (and the one a refined plan
must raise to be kept) is :func:`~dscrl.planner.plan_score`'s ``min(phi, clearance at K points
inside every segment)``, the hinge gets the same margin on the segment points, and phi may not
fall below ``min(phi before, margin)``. A plan that violates phi is refined and scored on phi
alone: satisfying the spec comes first (with both hinges at once, 0.5% of Loop's test plans stayed
violated that phi alone repairs).
"""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from tensordict.nn import interaction_type

from dscrl.planner.policy import _DETERMINISTIC, PlanningPolicy, segment_points, tanh_deviation_log_prob
from dscrl.planner.select import PlannerWrapper, segment_clearance

__all__ = ["RefinedPlans"]


class RefinedPlans(PlannerWrapper):
    """Deploys a planner's plans, refined by gradient ascent on phi where they fall short of ``margin``.

    In deterministic mode (how plans are deployed and evaluated) it runs ``deployed`` (a
    :class:`~dscrl.planner.PlanningPolicy` or a :class:`~dscrl.planner.BestOfNPlans` around one),
    takes the plans whose exact phi is below ``margin``, runs ``steps`` Adam steps of size ``lr``
    on their pre-tanh deviations to lower ``relu(margin - phi_sound)`` (the planner's training
    hinge), projects them as deployed plans are, and keeps a refined plan where its exact phi is
    higher than before. In any other mode it *is* ``deployed``: training samples and their
    log-probabilities are unchanged.

    Args:
        deployed: the planner (or best-of-N wrapper) whose plans are refined.
        task: the :class:`dscrl.tasks.Task` whose phi is refined.
        steps: Adam steps per plan (>= 1).
        lr: Adam's step size on the pre-tanh deviations.
        margin: metres of exact phi a plan needs to be left alone (the planner's training margin, 0.03).
        temperature: of the sound semantics the steps follow.
        segment_points: K > 0: also refine and score the clearance beyond the robot radius at K
            evenly spaced points inside every segment (0: phi alone).

    Out keys: ``deployed``'s, with the kept plans' deviations as ``"plan_loc"`` / ``"plan_pretanh"``
    (noise zero), plus ``"plan_refined"`` ``[B]`` (bool: the plan was replaced).

    Example:
        >>> import warnings; warnings.simplefilter("ignore")
        >>> from tensordict import TensorDict
        >>> from torchrl.envs.utils import ExplorationType, set_exploration_type
        >>> from dscrl.tasks import make_task
        >>> task = make_task("sequence", "turtlebot3", horizon=20)
        >>> refined = RefinedPlans(PlanningPolicy(horizon=20, delta_g=0.2), task, steps=5)
        >>> td = TensorDict({("map", "mask"): torch.zeros(2, 64, 64, dtype=torch.bool),
        ...                  ("map", "extent"): torch.tensor([[-1.5, -1.5, 1.5, 1.5]]).expand(2, 4),
        ...                  "x0": torch.zeros(2, 2)}, [2])
        >>> with set_exploration_type(ExplorationType.DETERMINISTIC):
        ...     out = refined(td)
        >>> out["plan"].shape, out["plan_refined"].dtype
        (torch.Size([2, 21, 2]), torch.bool)
    """

    def __init__(self, deployed, task, steps: int = 30, lr: float = 0.05, margin: float = 0.03,
                 temperature: float = 100.0, segment_points: int = 0):
        super().__init__()
        if int(segment_points) != segment_points or segment_points < 0:
            raise ValueError(f"segment_points must be an integer >= 0, got {segment_points!r}")
        if int(steps) != steps or steps < 1:
            raise ValueError(f"steps must be an integer >= 1, got {steps!r}")
        if not lr > 0:
            raise ValueError(f"lr must be > 0, got {lr!r}")
        planner = getattr(deployed, "planner", deployed)
        if not isinstance(planner, PlanningPolicy):
            raise TypeError(f"deployed must be a PlanningPolicy or wrap one as .planner, got {type(deployed).__name__}")
        self.deployed, self.planner, self.task = deployed, planner, task
        self.steps, self.lr, self.margin, self.temperature = int(steps), float(lr), float(margin), float(temperature)
        self.segment_points = int(segment_points)
        self.in_keys = list(deployed.in_keys)
        self.out_keys = list(deployed.out_keys) + ["plan_refined"]

    def _phi_and_score(self, plan: torch.Tensor, field) -> tuple[torch.Tensor, torch.Tensor]:
        """Exact phi ``[R]`` and the score a refined plan must raise: phi, or with segment points
        its minimum with the clearance beyond the robot radius inside the segments."""
        phi = self.task.robustness(plan, field, semantics="exact")
        if not self.segment_points:
            return phi, phi
        inside = segment_clearance(self.task, plan, field, self.segment_points)
        return phi, torch.where(phi > 0, torch.minimum(phi, inside), phi)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        tensordict = self.deployed(tensordict)
        if interaction_type() not in _DETERMINISTIC:
            return tensordict
        from dscrl.maps import SignedDistanceField

        planner = self.planner
        mask, extent, x0, _, sdf = planner._read(tensordict)
        b = x0.shape[0]
        sdf = self._row_sdf(mask, extent, sdf, b)
        pre = tensordict.get("plan_pretanh").detach()
        with torch.no_grad():
            phi, score = self._phi_and_score(planner.plan_from_pretanh(x0, pre),
                                             SignedDistanceField.from_field(sdf, extent))
        rows = (score < self.margin).nonzero().squeeze(-1)
        refined = torch.zeros(b, dtype=torch.bool, device=x0.device)
        if rows.numel():
            if torch.is_inference_mode_enabled():
                raise RuntimeError("RefinedPlans takes gradient steps on phi: call it under torch.no_grad(), "
                                   "not torch.inference_mode()")
            field = SignedDistanceField.from_field(sdf[rows], extent[rows])
            avoid = self.task.avoid_predicate(field)
            start, kept = x0[rows], pre[rows].clone().requires_grad_(True)
            satisfied = (phi[rows] > 0).unsqueeze(-1)  # only these also refine their segments
            optimizer = torch.optim.Adam([kept], lr=self.lr)
            with torch.enable_grad():
                for _ in range(self.steps):
                    plan = planner.plan_from_pretanh(start, kept)
                    rho = self.task.robustness(plan, field, semantics="sound", temperature=self.temperature)
                    loss = torch.relu(self.margin - rho).sum()
                    if self.segment_points:
                        room = torch.relu(self.margin - avoid(segment_points(plan, self.segment_points)))
                        loss = loss + (room * satisfied).sum()
                    if not bool(loss > 0):
                        break
                    optimizer.zero_grad(set_to_none=True)
                    loss.backward()
                    optimizer.step()
            with torch.no_grad():
                candidate = planner.project_deployed(start, kept.detach(), sdf[rows], extent[rows])
                phi_after, score_after = self._phi_and_score(planner.plan_from_pretanh(start, candidate), field)
                # a plan that violated phi is compared on phi alone
                score_after = torch.where(satisfied.squeeze(-1), score_after, phi_after)
                better = (torch.nan_to_num(score_after, nan=-torch.inf) > score[rows]) \
                    & (torch.nan_to_num(phi_after, nan=-torch.inf) >= torch.clamp(phi[rows], max=self.margin))
                pre = pre.index_put((rows[better],), candidate[better])
                refined[rows[better]] = True
        scale = tensordict.get("plan_scale")
        tensordict.set("plan", planner.plan_from_pretanh(x0, pre))
        tensordict.set("plan_loc", pre)
        tensordict.set("plan_noise", torch.zeros_like(pre))
        tensordict.set("plan_pretanh", pre)
        tensordict.set("plan_log_prob", tanh_deviation_log_prob(pre, pre, scale, planner.delta_g))
        tensordict.set("plan_refined", refined)
        return tensordict
