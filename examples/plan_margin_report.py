"""Where a run's failures come from: the deployed plan's tightest point against the outcome.

phi reads the subgoals only, so a plan can satisfy it while a straight segment between two
subgoals passes a corner with no room for the robot. This script evaluates a run's pair (the
unaligned one by default, as `dscrl eval --unaligned`) on held-out episodes and splits the episodes
by the plan's smallest clearance beyond the robot radius, at the subgoals and at points inside
every segment; it also prints where the failed episodes ended.

    python examples/plan_margin_report.py runs/s7/sequence --episodes 1000
    python examples/plan_margin_report.py RUN --planner-checkpoint runs/x/planner_best.pt --aligned
"""

import argparse
from pathlib import Path

import cv2
import numpy as np
import torch

from dscrl.checkpoint import load_checkpoint, load_file  # noqa: F401
from dscrl.eval import run_episodes, success_flags, summarize
from dscrl.planner import plan_score
from dscrl.planner.policy import segment_points
from dscrl.recipes.build import held_out_pair, load_planner, run_weights
from dscrl.recipes.colearn import config_from_checkpoint, deployed_planner

# ----------------------------------------------------------------------------- config
parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
parser.add_argument("run", help="a run folder of `dscrl train` (checkpoint.pt, planner_phi.pt)")
parser.add_argument("--episodes", type=int, default=1000)
parser.add_argument("--seed", type=int, default=10_000, help="held-out maps (10000: the run's own evaluation)")
parser.add_argument("--aligned", action="store_true", help="the final checkpoint instead of the unaligned pair")
parser.add_argument("--planner-checkpoint", default=None, help="another planner's state_dict")
parser.add_argument("--segment-points", type=int, default=8, help="points inside every segment that are checked")
parser.add_argument("--bands", default="0.02,0.04,0.06", help="clearance thresholds (metres beyond the radius)")
parser.add_argument("--route-room", type=float, default=0.04,
                    help="also count the failed maps where free space with this much room beyond the robot radius "
                    "joins the start and every region (a route the plan could have taken; 0: skip)")
args = parser.parse_args()

run = Path(args.run)
state = load_checkpoint(run / "checkpoint.pt")
cfg = config_from_checkpoint(state)
task, env, planner, actor = held_out_pair(cfg, *run_weights(run, cfg, state, unaligned=not args.aligned), args.episodes,
                                          args.seed)
robot = getattr(env, "base_env", env)  # behind the collision monitor when the run used it
if args.planner_checkpoint:
    planner = load_planner(cfg, task, load_file(args.planner_checkpoint, "--planner-checkpoint"))

# ----------------------------------------------------------------------------- episodes
records, paths = run_episodes(env, deployed_planner(cfg, planner, task, args.seed), actor, cfg.subgoal_budget,
                              plan_score(task), trajectories=args.episodes, progress=True)
print(summarize(records, robot.control_period))

n, plan = args.episodes, records["plan"]
map_index = robot.maps.map_index.clone()  # one episode per robot: the maps they ran on
points = torch.cat([plan[:, 1:], segment_points(plan, args.segment_points)], dim=1)
clearance = robot.clearance(points.reshape(-1, 2), map_index.repeat_interleave(points.shape[1]))
tightest = (clearance.reshape(n, -1) - robot.robot_radius).amin(1)
_, _, success = success_flags(records)
last = paths[records["steps"].long().clamp(max=paths.shape[0] - 1), torch.arange(n)]
ended = robot.clearance(last, map_index) - robot.robot_radius

# ----------------------------------------------------------------------------- report
quantiles = torch.tensor([0.1, 0.5, 0.9])
print(f"\n{int((~success).sum())} failures of {n}; the plan's tightest point = min clearance beyond the robot radius "
      f"at the subgoals and {args.segment_points} points inside every segment")
print("| plans whose tightest point is | plans | failed | failures among the other plans |")
print("|---|---|---|---|")
for band in (float(b) for b in args.bands.split(",")):
    tight = tightest < band
    print(f"| < {100 * band:.0f} cm | {int(tight.sum())} | {int((tight & ~success).sum())} | {int((~tight & ~success).sum())} |")
for label, rows in (("failed", ~success), ("succeeded", success)):
    if rows.any():
        print(f"episodes that {label}: tightest plan point {[round(v, 3) for v in tightest[rows].quantile(quantiles).tolist()]} m, "
              f"last position {[round(v, 3) for v in ended[rows].quantile(quantiles).tolist()]} m beyond the radius "
              "(10/50/90 %)")


# ----------------------------------------------------------------------------- could the plan have had room?
def route_with_room(k: int, room: float) -> bool:
    """Free space with sdf >= radius + room (8-connected) holds the start and a cell of every region."""
    sdf = records["map", "sdf"][k].numpy()
    labels = cv2.connectedComponents((sdf >= robot.robot_radius + room).astype(np.uint8), connectivity=8)[1]
    h, w = labels.shape
    xmin, ymin, xmax, ymax = records["map", "extent"][k].tolist()
    cols = xmin + (np.arange(w) + 0.5) * (xmax - xmin) / w
    rows_y = ymax - (np.arange(h) + 0.5) * (ymax - ymin) / h
    xx, yy = np.meshgrid(cols, rows_y)
    x0, y0 = records["x0"][k].tolist()
    near_start = np.hypot(xx - x0, yy - y0) <= 0.03  # the start's cell and its neighbours
    component = set(labels[near_start & (labels > 0)].tolist())
    for region in task.regions:
        inside = np.hypot(xx - region.center[0], yy - region.center[1]) <= region.radius
        component &= set(labels[inside & (labels > 0)].tolist())
    return bool(component)


if args.route_room > 0 and (~success).any():
    failed = (~success).nonzero().squeeze(-1).tolist()
    roomy = sum(route_with_room(k, args.route_room) for k in failed)
    print(f"failed maps where a route with {100 * args.route_room:.0f} cm of room joins the start and every region: "
          f"{roomy} of {len(failed)}")
