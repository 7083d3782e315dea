"""The reward-shaping baseline, eq. (5): phi folded into the reward of the policy gradient.

Owns :class:`RewardShapingLoss`, the formulation of prior RL-with-STL work the paper compares
against (section 4-A-1, and section 5 "Comparison with Reward Shaping", after Li et al. 2017).
"""

from __future__ import annotations

import torch

from dscrl.losses.common import PlanBatch, PlannerLoss

__all__ = ["RewardShapingLoss"]


class RewardShapingLoss(PlannerLoss):
    """Eq. (5): ``L_RS = -E[ log P(tau) (r_h + lambda * phi(tau) - b) ]``.

    phi(tau) (training ``semantics``, on the stored plan) is **detached**: it enters only as part
    of the reward, so nothing but the policy gradient reaches the planner. b is the baseline of
    the shaped reward (its batch mean by default). lambda is fixed or PID-driven exactly as in
    :class:`~dscrl.losses.STLConstrainedPGLoss`, whose constructor, keys and logged entries this
    loss shares; it writes ``loss_pg`` only (plus ``loss_baseline`` with a learned baseline).

    Example:
        >>> from dscrl.losses import RewardShapingLoss
        >>> from dscrl.losses.toy import toy_setup
        >>> planner, task, plan_batch = toy_setup(batch=8)
        >>> loss = RewardShapingLoss(planner, task, lagrangian=1.0)   # fixed lambda
        >>> out = loss(plan_batch)
        >>> sorted(k for k in out.keys() if k.startswith("loss_"))
        ['loss_pg']
        >>> out["loss_pg"].backward()
    """

    def plan_reward(self, batch: PlanBatch, lam: torch.Tensor) -> tuple[torch.Tensor, dict]:
        with torch.no_grad():
            phi = self.robustness(batch.plan, batch)
        return batch.reward_h + lam * phi, {"robustness_train": phi.mean()}
