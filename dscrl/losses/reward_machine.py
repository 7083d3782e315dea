"""The reward-machine baseline: reward shaped by progress along a given order of regions.

Owns :class:`RewardMachineLoss`, the second baseline of the paper's section 5 (after Icarte et
al. 2022): "given a planned path A, B, C, if the planning policy did not reach A, the reward is
shaped to encourage the planning policy to reach A; if [it] reached A but did not reach B, the
reward is shaped to encourage [it] to reach B, and so on". It needs the order of the regions from
outside (a solver, or the user), "a stronger requirement than ours".
"""

from __future__ import annotations

from collections.abc import Sequence

import torch

from dscrl.losses.common import PlanBatch, PlannerLoss

__all__ = ["RewardMachineLoss"]


class RewardMachineLoss(PlannerLoss):
    """Policy gradient on ``r_h + lambda * m(tau)``, m the reward of a machine over ordered regions.

    The machine has one state per region of ``region_order`` reached so far, in order, plus a
    failure sink. Walking the plan tau = (g0..gT): in state k it moves to k+1 at the first step
    inside region ``region_order[k]`` (``|g_t - centre| <= radius``, strictly after the step
    that reached region k-1), and into the sink at the first step whose exact AvoidObstacles
    robustness is negative; steps after the sink count for nothing. With K regions, n of them
    reached and d the least distance from the plan (between the last region reached and the sink)
    to the edge of the next region, the reward is

    .. code-block:: text

        m(tau) = (n + 1 - min(1, d / diagonal)) / K      if n < K        # shaped towards the next region
               = 1                                        if n == K
               - collision_penalty                        if the sink was entered

    so m rises continuously as a plan approaches the next region and jumps by nothing when it
    enters it. Only the policy gradient reaches the planner (m is not differentiated).

    **Extra requirement over** :class:`~dscrl.losses.STLConstrainedPGLoss`: the visiting order of
    the regions, ``region_order`` (default ``task.ordered_regions``, a satisfying order the task
    states), which for a general STL formula needs a solver.

    Arguments, keys and logged entries are those of :class:`~dscrl.losses.common.PlannerLoss`, plus:

    Args:
        region_order: names of ``task.regions`` in visiting order (repeats allowed, as in Loop).
        collision_penalty: machine reward lost by entering the failure sink (>= 0).
        avoid_margin: clearance in metres for the sink's obstacle test; default the task's
            AvoidObstacles margin (``task.avoid_margin``).

    Example:
        >>> from dscrl.losses import RewardMachineLoss
        >>> from dscrl.losses.toy import toy_setup
        >>> planner, task, plan_batch = toy_setup(batch=8)
        >>> loss = RewardMachineLoss(planner, task, lagrangian=1.0)
        >>> out = loss(plan_batch)
        >>> sorted(k for k in out.keys() if k.startswith("loss_"))
        ['loss_pg']
        >>> 0 <= float(out["rm_progress"]) <= len(loss.region_order)
        True
    """

    def __init__(
        self,
        planner,
        task,
        *,
        region_order: Sequence[str] | None = None,
        collision_penalty: float = 1.0,
        avoid_margin: float | None = None,
        **kwargs,
    ) -> None:
        super().__init__(planner, task, **kwargs)
        regions = {region.name: region for region in getattr(task, "regions", [])}
        if region_order is None:
            region_order = getattr(task, "ordered_regions", None)
            if region_order is None:
                raise ValueError(
                    f"RewardMachineLoss needs region_order: task {getattr(task, 'name', task)!r} "
                    f"has no ordered_regions"
                )
        region_order = list(region_order)
        if not region_order:
            raise ValueError("region_order is empty: the machine needs at least one region")
        unknown = [name for name in region_order if name not in regions]
        if unknown:
            raise ValueError(
                f"region_order names {unknown} not among the task's regions {sorted(regions)}"
            )
        self.region_order = region_order
        centers = torch.tensor([list(regions[n].center) for n in region_order], dtype=torch.float32)
        radii = torch.tensor([float(regions[n].radius) for n in region_order], dtype=torch.float32)
        self.register_buffer("region_centers", centers)
        self.register_buffer("region_radii", radii)
        collision_penalty = float(collision_penalty)
        if not collision_penalty >= 0:
            raise ValueError(f"collision_penalty must be >= 0, got {collision_penalty!r}")
        self.collision_penalty = collision_penalty
        if avoid_margin is None:
            avoid_margin = getattr(task, "avoid_margin", None)
            if avoid_margin is None:
                raise ValueError(
                    "avoid_margin not given and the task has no avoid_margin attribute"
                )
        self.avoid_margin = float(avoid_margin)

    @torch.no_grad()
    def machine(self, plan: torch.Tensor, sdf, extent: torch.Tensor) -> dict:
        """Run the machine on plans ``[B, T+1, d]``: ``progress`` [B] (regions reached in order),
        ``collided`` [B] bool and ``reward`` [B] (m(tau) above)."""
        pos = plan[..., :2]
        batch, length = pos.shape[:2]
        steps = torch.arange(length, device=pos.device)
        clearance = sdf(pos) - self.avoid_margin  # [B, T+1]
        blocked = clearance < 0
        collided = blocked.any(dim=1)
        first_block = torch.where(collided, blocked.to(torch.int8).argmax(dim=1), length)
        alive = steps[None, :] < first_block[:, None]
        diagonal = (extent[:, 2:] - extent[:, :2]).norm(dim=-1).to(pos)
        earliest = torch.zeros(batch, dtype=torch.long, device=pos.device)
        progress = torch.zeros(batch, dtype=torch.long, device=pos.device)
        running = torch.ones(batch, dtype=torch.bool, device=pos.device)
        shaping = torch.zeros(batch, dtype=pos.dtype, device=pos.device)
        centers = self.region_centers.to(pos)
        radii = self.region_radii.to(pos)
        for k in range(len(self.region_order)):
            distance = (pos - centers[k]).norm(dim=-1) - radii[k]  # [B, T+1], <= 0 inside
            window = alive & (steps[None, :] >= earliest[:, None])
            inside = (distance <= 0) & window
            hit = inside.any(dim=1) & running
            stuck_here = running & ~hit
            nearest = torch.where(window, distance.clamp_min(0), torch.inf).amin(dim=1)
            closeness = 1.0 - (nearest / diagonal).clamp(max=1.0)
            shaping = torch.where(stuck_here, torch.nan_to_num(closeness, nan=0.0), shaping)
            earliest = torch.where(hit, inside.to(torch.int8).argmax(dim=1) + 1, earliest)
            progress = progress + hit.long()
            running = hit
        num_regions = len(self.region_order)
        complete = progress == num_regions
        reward = torch.where(
            complete,
            torch.ones_like(shaping),
            (progress.to(pos.dtype) + shaping) / num_regions,
        )
        reward = reward - self.collision_penalty * collided.to(pos.dtype)
        return {"progress": progress, "collided": collided, "reward": reward}

    def plan_reward(self, batch: PlanBatch, lam: torch.Tensor) -> tuple[torch.Tensor, dict]:
        run = self.machine(batch.plan, batch.sdf, batch.extent)
        return batch.reward_h + lam * run["reward"], {
            "rm_progress": run["progress"].to(batch.plan.dtype).mean(),
            "rm_reward": run["reward"].mean(),
        }
