"""The paper's planner objective, eq. (4): policy gradient on r^h plus lambda * phi backpropagated.

Owns :class:`STLConstrainedPGLoss`. Section 4-A-1: the STL robustness phi(tau) is kept **out** of
the reward; the policy gradient sees only the control feedback r^h, and phi, computed on the
reparameterised plan, sends its gradient straight into the planner, weighted by a Lagrange
multiplier lambda (a :class:`~dscrl.losses.PIDLagrangian`).
"""

from __future__ import annotations

import torch

from dscrl.losses.common import PlanBatch, PlannerLoss

__all__ = ["STLConstrainedPGLoss"]


class STLConstrainedPGLoss(PlannerLoss):
    """Eq. (4): ``L = -E[ log P(tau) (r_h - b) + lambda * phi(tau) ]``.

    Two terms, returned separately:

    - ``loss_pg = -mean(log P(tau) * (r_h - b))``, the score-function estimator on the control
      feedback alone (``r_h - b`` detached; b the batch mean, the leave-one-out mean of the
      plans sampled for the same (map, start), or a learned b(map, x0));
    - ``loss_stl = -mean(lambda * phi(tau))``, phi with the training ``semantics`` on the plan the
      planner rebuilds from the stored noise under the current weights, so its gradient reaches
      the planner; lambda is detached (it moves only through ``loss.lagrangian.update``).

    Also returned, for logging: ``lambda``, ``robustness`` (mean exact phi), ``satisfaction``
    (share of plans with exact phi > 0), ``violation`` (``mean(relu(eps - exact phi))``, the
    default constraint cost of the PID), ``robustness_train`` (mean phi with the training
    semantics), ``reward_h`` and, with the score-function estimator, ``advantage_std``.

    Constructor arguments and keys are those of :class:`~dscrl.losses.common.PlannerLoss`, shared
    with :class:`~dscrl.losses.RewardShapingLoss` and :class:`~dscrl.losses.RewardMachineLoss`.

    Example:
        >>> import torch
        >>> from dscrl.losses import STLConstrainedPGLoss, PIDLagrangian
        >>> from dscrl.losses.toy import toy_setup
        >>> planner, task, plan_batch = toy_setup(batch=8)
        >>> loss = STLConstrainedPGLoss(planner, task, lagrangian=PIDLagrangian(kp=1.0, ki=0.1))
        >>> out = loss(plan_batch)
        >>> sorted(k for k in out.keys() if k.startswith("loss_"))
        ['loss_pg', 'loss_stl']
        >>> (out["loss_pg"] + out["loss_stl"]).backward()
        >>> new_lambda = loss.lagrangian.update(out["violation"])   # once per planner update
    """

    out_keys = PlannerLoss.out_keys + ["loss_stl"]

    def plan_reward(self, batch: PlanBatch, lam: torch.Tensor) -> tuple[torch.Tensor, dict]:
        return batch.reward_h, {}

    def constraint_losses(self, batch: PlanBatch, lam: torch.Tensor) -> dict:
        phi = self.robustness(batch.plan_reparam, batch)
        return {
            "loss_stl": -self._reduce(lam.detach() * phi),
            "robustness_train": phi.detach().mean(),
        }
