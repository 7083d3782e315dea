"""How many refinement steps a failing plan needs, and what a step costs (issue 6).

``RefinedPlans`` repairs deployed plans that violate phi by Adam steps on ``relu(margin - phi_sound)``.
This benchmark takes a trained planner's deterministic plans on the held-out test maps of
``examples/train_planner_stl.py`` (1,000 maps, seed 2,000,003; read from its pool cache when there,
generated otherwise), runs ``--steps`` Adam steps on the ones whose exact phi <= 0, and prints how
many are repaired (exact phi > 0) within 10, 20, 50, 100 and 200 steps and the wall time of one step
(for those plans together, and for one plan). No peer is installed, so no ratio is printed.

    python benchmarks/bench_refine_steps.py --checkpoint runs/s7/planner_branch/planner_best.pt --task branch [--lr 0.05]
"""

from __future__ import annotations

import argparse
import hashlib
import time
from pathlib import Path

import torch
from tensordict import TensorDict
from torchrl.envs.utils import ExplorationType, set_exploration_type

from dscrl.maps import LayoutGenerator, MapPool, SignedDistanceField
from dscrl.planner import MapEncoder, PlanningPolicy
from dscrl.tasks import make_task


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--checkpoint", required=True, help="a PlanningPolicy state_dict (planner_best.pt)")
    parser.add_argument("--task", required=True)
    parser.add_argument("--lr", type=float, default=0.05, help="Adam's step size (RefinedPlans' default 0.05)")
    parser.add_argument("--steps", type=int, default=200)
    parser.add_argument("--margin", type=float, default=0.03)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--pool-cache", default="runs/map_pools")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    task = make_task(args.task)
    key = hashlib.sha1(repr(("turtlebot3", task.keep_free, 1000, 2_000_003)).encode()).hexdigest()[:10]
    cached = Path(args.pool_cache) / f"pool_turtlebot3_{key}.pt"
    pool = MapPool.load(cached) if cached.exists() else MapPool.generate(
        LayoutGenerator.from_preset("turtlebot3", keep_free=task.keep_free), 1000, seed=2_000_003)
    planner = PlanningPolicy(horizon=task.horizon, encoder=MapEncoder.pretrained(),
                             min_clearance=task.robot_radius + 0.015, clear_segments=3).eval()
    planner.load_state_dict(torch.load(args.checkpoint, weights_only=True))
    td = TensorDict({("map", "mask"): pool.mask, ("map", "extent"): pool.extent.float(), ("map", "sdf"): pool.sdf,
                     "x0": pool.starts.float()}, [len(pool.mask)])
    with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
        out = torch.cat([planner(td[i:i + 250]) for i in range(0, len(pool.mask), 250)])
    field = SignedDistanceField.from_field(pool.sdf.float(), pool.extent.float())
    phi = task.robustness(out["plan"], field, semantics="exact")
    rows = (phi <= 0).nonzero().squeeze(-1)
    print(f"{args.task}: {len(rows)} of {len(phi)} deterministic plans violate phi; Adam lr {args.lr}, "
          f"{torch.get_num_threads()} thread(s)")
    if rows.numel() == 0:
        return
    sub = SignedDistanceField.from_field(pool.sdf[rows].float(), pool.extent[rows].float())
    start = pool.starts[rows].float()
    pre = out["plan_pretanh"][rows].clone().requires_grad_(True)
    optimizer = torch.optim.Adam([pre], lr=args.lr)
    repaired_at = torch.full((len(rows),), -1)
    spent = 0.0
    for step in range(args.steps):
        t = time.perf_counter()
        plan = planner.plan_from_pretanh(start, pre)
        rho = task.robustness(plan, sub, semantics="sound", temperature=100.0)
        loss = torch.relu(args.margin - rho).sum()
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
        spent += time.perf_counter() - t
        with torch.no_grad():  # the check of the plan before this step is not part of a step's cost
            ok = task.robustness(plan.detach(), sub, semantics="exact") > 0
        repaired_at[(repaired_at < 0) & ok] = step
    for within in (10, 20, 50, 100, 200):
        if within <= args.steps:
            print(f"  exact phi > 0 within {within:3d} steps: {int(((repaired_at >= 0) & (repaired_at < within)).sum())}"
                  f" / {len(rows)}")
    one = pre[:1].detach().clone().requires_grad_(True)
    one_opt, one_field = torch.optim.Adam([one], lr=args.lr), SignedDistanceField.from_field(
        pool.sdf[rows[:1]].float(), pool.extent[rows[:1]].float())
    t = time.perf_counter()
    for _ in range(50):
        rho = task.robustness(planner.plan_from_pretanh(start[:1], one), one_field, semantics="sound", temperature=100.0)
        one_opt.zero_grad()
        torch.relu(args.margin - rho).sum().backward()
        one_opt.step()
    print(f"  one step: {spent / args.steps * 1e3:.2f} ms for the {len(rows)} plans together, "
          f"{(time.perf_counter() - t) / 50 * 1e3:.2f} ms for one plan")


if __name__ == "__main__":
    main()
