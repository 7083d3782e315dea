"""The MILP comparison of the paper's section 5-E: stlpy's mixed-integer encoding of the Loop task,
solved by the free HiGHS solver, against the planning policy.

For every held-out map the Loop formula of :func:`dscrl.tasks.make_task` (``G[0, T - T//M](F[0,
T//M] A & F[0, T//M] B & F[0, T//M] C) & G avoid``) is written as an stlpy formula over linear
predicates, the only kind a MILP takes (the paper's first limitation):

- a region (a disc) becomes its inscribed square, so a MILP path inside the square is inside the
  disc;
- an obstacle becomes the convex polygon around it grown by the robot radius (a circle: the
  circumscribed octagon; a rectangle or polygon: its convex hull, every side pushed out by the
  radius), and "outside it" the disjunction of its sides' half planes; the arena wall bounds the
  positions. Both are conservative: a MILP path that satisfies them keeps the robot clear of the
  obstacle as drawn.

The path is a single integrator ``y_{t+1} = y_t + u_t``, ``|u_t| <= delta_g`` per coordinate (the
planner's step bound), from the robot's start. The formula is encoded as stlpy's
``GurobiMICPSolver`` does (Belta et al. 2019: one binary per predicate and time, big-M rows,
``z <= z_i`` for "and", ``z <= sum z_i`` for "or", robustness ``rho >= 0`` maximised), with one
difference that only helps the MILP: a subformula that recurs at the same time (the windows of
``G(F ...)`` overlap) gets one variable, not one per occurrence. HiGHS solves it (``highspy``).

Reported, per horizon T (``--horizons``): the MILP's build and solve times over ``--sweep-maps``
maps (time limit ``--time-limit`` s, a timeout counts as such) beside the planner's latency at the
same T (an untrained planner of that horizon: latency does not depend on the weights). At
``--horizon`` (the paper's 100) over ``--maps`` maps (the paper's 20): the exact phi of each MILP
path on the map's signed distance field (:meth:`dscrl.tasks.Task.robustness`, the same check as
the planner's plans), and with ``--run`` (a trained run folder, as ``dscrl eval`` takes) the SR of
the MILP paths tracked by the run's controller beside the SR of the run's own planner on the same
maps and starts (the paper: MILP paths 13/20, planner 98.2% on the TurtleBot3).

    pip install -e ".[milp]"
    python examples/milp_comparison.py --horizons 10 20 30 --horizon 30 --maps 5       # no controller
    python examples/milp_comparison.py --run runs/table1/turtlebot3/loop                # the full comparison

Thread counts: torch 1 thread, HiGHS ``--highs-threads`` (default 1), printed with the figures.
"""

from __future__ import annotations

import argparse
import json
import math
import statistics
import sys
import time
from pathlib import Path

import numpy as np
import torch

try:
    import highspy
    from stlpy.STL import LinearPredicate, STLTree
except ImportError as missing:  # an optional peer: pip install -e ".[milp]"
    raise SystemExit(f"milp_comparison needs stlpy and highspy (pip install -e \".[milp]\"): {missing}") from None

from tensordict import TensorDict
from tqdm.auto import tqdm

from dscrl.maps import Circle, LayoutGenerator, MapPool, Polygon, RotatedRectangle
from dscrl.planner import plan_score
from dscrl.tasks import make_task

BIG_M = 10.0  # metres: above any |a.y - b| in a 2.42 m arena (unit normals, offsets under 3 m)


# ---------------------------------------------------------------------- the formula
def _convex_hull(points: np.ndarray) -> np.ndarray:
    """Counter-clockwise convex hull of ``points [N, 2]`` (scipy's Qhull; 2-D vertices come in
    counter-clockwise order)."""
    from scipy.spatial import ConvexHull

    points = np.asarray(points, dtype=np.float64)
    return points[ConvexHull(points).vertices]


def obstacle_sides(obstacle, margin: float, octagon: int = 8) -> list[tuple[np.ndarray, float]]:
    """The half planes ``n . y >= c`` whose union is the outside of ``obstacle`` grown by ``margin``
    (a convex polygon around it: a circle's circumscribed ``octagon``-gon, else the convex hull)."""
    if isinstance(obstacle, Circle):
        centre = np.asarray(obstacle.center, dtype=np.float64)
        angles = 2 * math.pi * np.arange(octagon) / octagon
        normals = np.stack([np.cos(angles), np.sin(angles)], -1)
        return [(n, float(n @ centre + obstacle.radius + margin)) for n in normals]
    if isinstance(obstacle, RotatedRectangle):
        vertices = obstacle.vertices()
    elif isinstance(obstacle, Polygon):
        vertices = np.asarray(obstacle.vertices, dtype=np.float64)
    else:
        raise TypeError(f"no linear outline for an obstacle of type {type(obstacle).__name__}")
    hull = _convex_hull(vertices)
    sides = []
    for a, b in zip(hull, np.roll(hull, -1, axis=0)):
        edge = b - a
        normal = np.array([edge[1], -edge[0]]) / np.linalg.norm(edge)  # outward for a counter-clockwise hull
        sides.append((normal, float(normal @ a + margin)))
    return sides


def inside_square(center, radius: float):
    """The disc's inscribed square as an stlpy conjunction of four half planes."""
    half = radius / math.sqrt(2.0)
    cx, cy = center
    return (LinearPredicate([1, 0], cx - half) & LinearPredicate([-1, 0], -cx - half)
            & LinearPredicate([0, 1], cy - half) & LinearPredicate([0, -1], -cy - half))


def loop_formula(task, layout, margin: float = 0.0):
    """The stlpy formula of ``task`` (Loop, M loops) on ``layout``: the windows of the task's own
    template and ``G[1, T]`` outside every obstacle grown by the robot radius plus ``margin``
    metres (the start, y_0, is the robot's, free by construction)."""
    T = task.horizon
    window = T // (len(task.ordered_regions) // len(task.regions) - 1)  # T // M
    visits = None
    for region in task.regions:
        reach = inside_square(region.center, region.radius).eventually(0, window)
        visits = reach if visits is None else visits & reach
    spec = visits.always(0, T - window)
    for obstacle in layout.obstacles:
        outside = None
        for normal, offset in obstacle_sides(obstacle, task.robot_radius + margin):
            side = LinearPredicate(normal, offset)
            outside = side if outside is None else outside | side
        spec = spec & outside.always(1, T)
    return spec


# ---------------------------------------------------------------------- the MILP
class HighsMICP:
    """stlpy's MICP encoding of ``spec`` for a single integrator over ``T + 1`` positions from
    ``x0``, solved by HiGHS. ``solve()`` returns ``(path [T + 1, 2] or None, rho, status)``;
    ``build_s`` and ``solve_s`` are the wall times of building and of solving."""

    def __init__(self, spec, x0, T: int, extent, robot_radius: float, delta_g: float, robustness: bool = True,
                 time_limit: float = 60.0, threads: int = 1):
        tick = time.perf_counter()
        self.T = T
        self.lower, self.upper, self.integer, self.cost = [], [], [], []
        self.rows: list[tuple[float, float, list[int], list[float]]] = []
        xmin, ymin, xmax, ymax = extent
        x0 = [float(v) for v in x0]
        self.y = []
        for t in range(T + 1):
            if t == 0:
                self.y.append([self._var(x0[0], x0[0]), self._var(x0[1], x0[1])])
            else:
                self.y.append([self._var(xmin + robot_radius, xmax - robot_radius),
                               self._var(ymin + robot_radius, ymax - robot_radius)])
        for t in range(T):  # |y_{t+1} - y_t| <= delta_g per coordinate
            for k in range(2):
                self.rows.append((-delta_g, delta_g, [self.y[t + 1][k], self.y[t][k]], [1.0, -1.0]))
        self.rho = self._var(0.0, BIG_M, cost=1.0 if robustness else 0.0)
        self._memo: dict = {}
        top = self._formula(spec, 0)
        self.rows.append((1.0, 1.0, [top], [1.0]))
        self.highs = highspy.Highs()
        for name, value in (("output_flag", False), ("time_limit", float(time_limit)), ("threads", int(threads))):
            self.highs.setOptionValue(name, value)
        self._pass_model()
        self.binaries = sum(self.integer)
        self.build_s = time.perf_counter() - tick
        self.solve_s = math.nan

    def _var(self, low: float, high: float, integer: bool = False, cost: float = 0.0) -> int:
        self.lower.append(low)
        self.upper.append(high)
        self.integer.append(integer)
        self.cost.append(cost)
        return len(self.lower) - 1

    def _formula(self, formula, t: int) -> int:
        """The variable z that is 1 only if ``formula`` holds at ``t`` (recursively, as stlpy)."""
        key = (id(formula), t)
        if key in self._memo:
            return self._memo[key]
        if isinstance(formula, LinearPredicate):
            # a . y_t - b + (1 - z) M >= rho  ->  a . y_t - M z - rho >= b - M
            z = self._var(0.0, 1.0, integer=True)
            a = formula.a.reshape(-1)
            self.rows.append((float(formula.b[0]) - BIG_M, math.inf, [self.y[t][0], self.y[t][1], z, self.rho],
                              [float(a[0]), float(a[1]), -BIG_M, -1.0]))
        elif isinstance(formula, STLTree):
            z = self._var(0.0, 1.0)
            subs = [self._formula(sub, t + dt) for sub, dt in zip(formula.subformula_list, formula.timesteps)]
            if formula.combination_type == "and":
                for sub in subs:  # z <= z_i
                    self.rows.append((0.0, math.inf, [sub, z], [1.0, -1.0]))
            else:  # z <= sum z_i
                self.rows.append((0.0, math.inf, subs + [z], [1.0] * len(subs) + [-1.0]))
        else:
            raise TypeError(f"a MILP takes linear predicates only, got {type(formula).__name__}")
        self._memo[key] = z
        return z

    def _pass_model(self) -> None:
        lp = highspy.HighsLp()
        lp.num_col_, lp.num_row_ = len(self.lower), len(self.rows)
        lp.col_lower_, lp.col_upper_ = np.array(self.lower), np.array(self.upper)
        lp.col_cost_ = np.array(self.cost)
        lp.sense_ = highspy.ObjSense.kMaximize
        lp.row_lower_ = np.array([r[0] for r in self.rows])
        lp.row_upper_ = np.array([r[1] for r in self.rows])
        lp.a_matrix_.format_ = highspy.MatrixFormat.kRowwise
        lp.a_matrix_.num_col_, lp.a_matrix_.num_row_ = lp.num_col_, lp.num_row_
        lp.a_matrix_.start_ = np.cumsum([0] + [len(r[2]) for r in self.rows]).astype(np.int32)
        lp.a_matrix_.index_ = np.array([i for r in self.rows for i in r[2]], dtype=np.int32)
        lp.a_matrix_.value_ = np.array([v for r in self.rows for v in r[3]])
        lp.integrality_ = [highspy.HighsVarType.kInteger if i else highspy.HighsVarType.kContinuous
                           for i in self.integer]
        self.highs.passModel(lp)

    def solve(self):
        tick = time.perf_counter()
        self.highs.run()
        self.solve_s = time.perf_counter() - tick
        status = self.highs.modelStatusToString(self.highs.getModelStatus())
        values = np.asarray(self.highs.getSolution().col_value)
        if values.size != len(self.lower) or self.highs.getInfo().primal_solution_status != 2:  # no feasible point
            return None, -math.inf, status
        path = np.array([[values[i], values[j]] for i, j in self.y])
        return path, float(values[self.rho]), status


def solve_loop(task, layout, x0, delta_g: float, time_limit: float, threads: int, robustness: bool = True,
               margin: float = 0.0) -> dict:
    """One MILP of ``task`` on ``layout`` from ``x0`` (obstacles grown by the robot radius plus
    ``margin``): the path (None if none was found), its rho, HiGHS's status, the number of binaries
    and the build and solve times."""
    milp = HighsMICP(loop_formula(task, layout, margin), x0, task.horizon, layout.extent, task.robot_radius, delta_g,
                     robustness=robustness, time_limit=time_limit, threads=threads)
    path, rho, status = milp.solve()
    return {"path": path, "rho": rho, "status": status, "binaries": milp.binaries, "build_s": milp.build_s,
            "solve_s": milp.solve_s}


class SolveCache:
    """The solves done so far, one JSON line each (appended and flushed as each ends), so a run
    cut short picks up where it stopped: a solve whose key (everything it depends on) is in the
    file is read back, with the times it took when it ran. ``path=None``: no cache."""

    def __init__(self, path: Path | None):
        self.path, self.done = (Path(path) if path else None), {}
        if self.path is not None and self.path.exists():
            for number, line in enumerate(self.path.read_text().splitlines(), 1):
                try:
                    entry = json.loads(line)
                    self.done[entry["key"]] = entry["result"]
                except (ValueError, KeyError, TypeError):  # a line cut by a kill mid-write: solved again
                    print(f"{self.path}:{number}: not a complete solve record; that solve runs again")

    @staticmethod
    def key(**fields) -> str:
        return json.dumps(fields, sort_keys=True)

    def solve(self, key: str, solve) -> dict:
        if key in self.done:
            result = dict(self.done[key])
            result["path"] = None if result["path"] is None else np.asarray(result["path"], dtype=np.float64)
            return result
        result = solve()
        if self.path is not None:
            record = {**result, "path": None if result["path"] is None else np.asarray(result["path"]).tolist()}
            self.path.parent.mkdir(parents=True, exist_ok=True)
            with open(self.path, "a") as out:
                out.write(json.dumps({"key": key, "result": record}, default=float) + "\n")
                out.flush()
            self.done[key] = record
        return result


# ---------------------------------------------------------------------- tracking the MILP's paths
class MILPPlans:
    """A planner for :func:`dscrl.eval.run_episodes` that plans by the MILP: each robot's map is
    found in ``pool`` by its mask, and the path solved from the robot's start (a path not found
    stays at the start, and fails phi). ``solved`` keeps every solve's :func:`solve_loop` result."""

    def __init__(self, task, pool: MapPool, delta_g: float, time_limit: float, threads: int, margin: float = 0.0,
                 cache: SolveCache | None = None, maps_key: dict | None = None):
        self.task, self.pool, self.horizon = task, pool, task.horizon
        self.delta_g, self.time_limit, self.threads, self.margin = delta_g, time_limit, threads, margin
        self.cache, self.maps_key = cache or SolveCache(None), maps_key or {}
        self.solved: list[dict] = []
        self.score = plan_score(task)

    def __call__(self, planner_input: TensorDict) -> TensorDict:
        masks, x0 = planner_input["map", "mask"].cpu(), planner_input["x0"].cpu().float()
        pool_masks = self.pool.mask.cpu()
        plans = []
        for mask, start in zip(masks, x0):
            index = int((pool_masks == mask).flatten(1).all(1).nonzero()[0])
            key = self.cache.key(kind="track", **self.maps_key, map=index, start=[round(v, 6) for v in start.tolist()],
                                 horizon=self.horizon, task=self.task.name, delta_g=self.delta_g,
                                 time_limit=self.time_limit, threads=self.threads, margin=self.margin)
            result = self.cache.solve(key, lambda: solve_loop(self.task, self.pool.layouts[index], start.tolist(),
                                                              self.delta_g, self.time_limit, self.threads,
                                                              margin=self.margin))
            path = result["path"] if result["path"] is not None else np.repeat(start[None].numpy(), self.horizon + 1, 0)
            plans.append(torch.as_tensor(path, dtype=torch.float32))
            if result["path"] is not None:
                result["phi"] = float(self.score(plans[-1][None], self.pool.sdf[index:index + 1],
                                                 self.pool.extent[index:index + 1].float()))
            self.solved.append({**result, "map": index})
        plan = torch.stack(plans).to(planner_input["x0"].device)
        b = plan.shape[0]
        return TensorDict({"plan": plan, "plan_noise": torch.zeros(b, self.horizon, 2, device=plan.device),
                           "plan_log_prob": torch.zeros(b, device=plan.device)}, batch_size=[b])


def planner_latency(task, reps: int = 5, planner=None) -> float:
    """Median seconds of one deterministic plan on one map (``planner``, or an untrained planner of
    ``task``'s horizon: latency does not depend on the weights)."""
    from dscrl.recipes.build import make_planner
    from dscrl.recipes.config import Config

    planner = planner or make_planner(Config(task=task.name), task)
    pool = MapPool.generate(LayoutGenerator.from_preset(task.preset, keep_free=task.keep_free), 1, seed=1,
                            progress=False)
    x0 = torch.as_tensor(pool.starts[:1], dtype=torch.float32)
    planner.plan(pool.mask[:1], pool.extent[:1], x0)  # warm-up
    times = []
    for _ in range(reps):
        tick = time.perf_counter()
        planner.plan(pool.mask[:1], pool.extent[:1], x0)
        times.append(time.perf_counter() - tick)
    return statistics.median(times)


def _sr(records) -> float:
    from dscrl.eval import success_flags

    return float(success_flags(records)[2].float().mean())


def _outcomes(records) -> dict:
    """How the episodes ended: completed (g_T reached), collided, or neither (a subgoal's step
    budget ran out), and how many plans satisfied phi."""
    from dscrl.eval import success_flags

    satisfied, followed, _ = success_flags(records)
    collided = records["collision"].bool()
    return {"phi_satisfied": int(satisfied.sum()), "completed": int(followed.sum()),
            "collided": int(collided.sum()), "stalled": int((~followed & ~collided).sum())}


def track(run: str, maps: int, seed: int, horizon: int, loops: int, time_limit: float, threads: int,
          margin: float = 0.0, cache: SolveCache | None = None) -> dict:
    """SR over ``maps`` held-out episodes of the aligned pair of ``run`` (a run folder, or a shipped
    pair ``robot/loop``), under the paper's deployment (the plan as the planner gives it), and of the
    MILP's paths at ``horizon`` (obstacles grown by ``margin`` more) tracked by the pair's
    controller, on the same maps and starts."""
    import dataclasses

    from dscrl.deploy.export import checkpoint_state
    from dscrl.eval import run_episodes
    from dscrl.planner.deployment import deployed_planner, deployment_for
    from dscrl.recipes.build import held_out_pair, run_weights
    from dscrl.recipes.config import config_from_checkpoint

    try:  # a run folder's checkpoint (with its fallback to the previous copy), or a shipped pair's aligned weights
        state = checkpoint_state(run)
    except (FileNotFoundError, ValueError) as missing:
        raise SystemExit(f"milp_comparison: --run: {missing}") from None
    cfg = config_from_checkpoint(state)
    weights = run_weights(run, cfg, state)  # the aligned pair
    if cfg.task != "loop":
        raise SystemExit(f"milp_comparison: --run {run} trained task {cfg.task!r}; the comparison is on loop")
    cfg = dataclasses.replace(cfg, **deployment_for("paper", cfg.robot))
    task, env, planner, actor = held_out_pair(cfg, *weights, maps, seed)
    records, _ = run_episodes(env, deployed_planner(cfg, planner, task, seed), actor, cfg.subgoal_budget,
                              plan_score(task), seed=seed)
    ours = {"sr": _sr(records), "horizon": task.horizon, "latency_s": planner_latency(task, planner=planner),
            "outcomes": _outcomes(records)}
    milp_task = make_task("loop", cfg.robot, horizon=horizon, M=loops)
    _, env, _, actor = held_out_pair(cfg, *weights, maps, seed)  # the same maps and starts again
    milp = MILPPlans(milp_task, env.map_pool, cfg.delta_g, time_limit, threads, margin, cache,
                     {"robot": cfg.robot, "resolution": cfg.resolution, "seed": seed, "loops": loops})
    records, _ = run_episodes(env, milp, actor, cfg.subgoal_budget, plan_score(milp_task), seed=seed)
    milp_sr = _sr(records)
    return {"planner": ours, "milp": {"sr": milp_sr, "successes": int(round(milp_sr * maps)),
                                      "horizon": horizon, "obstacle_margin_m": margin,
                                      "solves": _summary(milp.solved),
                                      "outcomes": _outcomes(records)}}


def _summary(solved: list[dict]) -> dict:
    found = [s for s in solved if s["path"] is not None]
    times = [s["solve_s"] for s in solved]
    return {"maps": len(solved), "paths_found": len(found),
            "optimal": sum(s["status"] == "Optimal" for s in solved),
            "infeasible": sum(s["status"] == "Infeasible" for s in solved),
            "timeouts": sum(s["status"] == "Time limit reached" for s in solved),
            "solve_s_median": statistics.median(times) if times else math.nan,
            "solve_s_max": max(times) if times else math.nan,
            "build_s_median": statistics.median(s["build_s"] for s in solved) if solved else math.nan,
            "binaries": solved[0]["binaries"] if solved else 0,
            "phi_satisfied": sum(s.get("phi", -1.0) > 0 for s in found)}


def sweep(horizon: int, maps: int, seed: int, loops: int, delta_g: float, time_limit: float, threads: int,
          margin: float = 0.0, cache: SolveCache | None = None) -> dict:
    """The MILP on ``maps`` held-out maps from each map's start at ``horizon``: solve times, and
    the exact phi of each path found (on the map's signed distance field)."""
    task = make_task("loop", "turtlebot3", horizon=horizon, M=loops)
    pool = MapPool.generate(LayoutGenerator.from_preset("turtlebot3", keep_free=task.keep_free), maps, seed=seed,
                            progress=False)
    score = plan_score(task)
    solved = []
    cache = cache or SolveCache(None)
    for i, layout in enumerate(pool.layouts):
        # map i of a seed is the same map whatever the count (MapPool.generate); its start names it too
        key = cache.key(kind="sweep", seed=seed, map=i, start=[round(v, 6) for v in layout.start], horizon=horizon,
                        loops=loops, delta_g=delta_g,
                        time_limit=time_limit, threads=threads, margin=margin)
        result = cache.solve(key, lambda: solve_loop(task, layout, layout.start, delta_g, time_limit, threads,
                                                     margin=margin))
        if result["path"] is not None:
            plan = torch.as_tensor(result["path"], dtype=torch.float32)[None]
            result["phi"] = float(score(plan, pool.sdf[i:i + 1], pool.extent[i:i + 1].float()))
        solved.append(result)
        print(f"  T={horizon} map {i}: {result['status']}, solve {result['solve_s']:.2f} s, "
              f"rho {result['rho']:.3f}, phi {result.get('phi', float('nan')):.3f}", flush=True)
    return {"horizon": horizon, **_summary(solved), "phi": [s.get("phi") for s in solved],
            "solve_s": [s["solve_s"] for s in solved], "planner_latency_s": planner_latency(task)}


def markdown(report: dict) -> str:
    """The sweep's and the tracking comparison's tables (the layout of ``docs/results.md``)."""
    limit, margin = report["time_limit_s"], report["obstacle_margin_m"]
    lines = [f"**Loop: MILP solve time against T, HiGHS {report['highs_version']}, {limit:g} s limit, obstacles "
             f"grown by the robot radius + {margin:g} m; planner latency beside it (1 thread each)**", "",
             "| T | binaries | MILP solve, median (s) | max (s) | optimal within the limit | proven infeasible | "
             "paths with phi > 0 | planner (s) | MILP / planner |", "|---|---|---|---|---|---|---|---|---|"]
    for r in report["sweep"]:
        ratio = f"{r['solve_s_median'] / r['planner_latency_s']:,.0f}x" if r["paths_found"] else "- (no path)"
        lines.append(f"| {r['horizon']} | {r['binaries']:,} | {r['solve_s_median']:.1f} | {r['solve_s_max']:.1f} | "
                     f"{r['optimal']}/{r['maps']} | {r.get('infeasible', 0)}/{r['maps']} | "
                     f"{r['phi_satisfied']}/{r['maps']} | {r['planner_latency_s']:.3f} | {ratio} |")
    t = report.get("tracking")
    if t:
        maps, milp, ours = report["maps"], t["milp"], t["planner"]
        solves = milp["solves"]
        lines += ["", f"**Loop, {maps} held-out maps (seed {report['seed']}): paths tracked by `{report['run']}`'s "
                  "controller, the planner under the paper's deployment**", "",
                  "| plans | T | found | plans with phi > 0 | episodes completed / collided / stalled | SR |",
                  "|---|---|---|---|---|---|",
                  f"| stlpy MILP, HiGHS, {limit:g} s limit, margin {margin:g} m | {milp['horizon']} | "
                  f"{solves['paths_found']} / {maps} ({solves['optimal']} proven optimal) | "
                  f"{milp['outcomes']['phi_satisfied']} / {maps} | {milp['outcomes']['completed']} / "
                  f"{milp['outcomes']['collided']} / {milp['outcomes']['stalled']} | "
                  f"**{milp['successes']} / {maps} ({100 * milp['sr']:.0f}%)** |",
                  f"| the planner | {ours['horizon']} | {maps} / {maps} ({1e3 * ours['latency_s']:.1f} ms) | "
                  f"{ours['outcomes']['phi_satisfied']} / {maps} | {ours['outcomes']['completed']} / "
                  f"{ours['outcomes']['collided']} / {ours['outcomes']['stalled']} | "
                  f"**{round(ours['sr'] * maps)} / {maps} ({100 * ours['sr']:.0f}%)** |"]
    return "\n".join(lines) + "\n"


def _repository_path(path):
    """``path`` relative to the repository when it is inside it (so published JSON names no machine)."""
    if path is None:
        return None
    try:
        return str(Path(path).resolve().relative_to(Path(__file__).resolve().parents[1]))
    except ValueError:
        return str(path)


def parser_with_config(argv):
    """The options, with ``--config FILE`` (YAML, ``options:`` mapping option names to values, as
    ``configs/milp/``) as defaults that flags override."""
    from dscrl.reproduce import script_option_values

    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--config", default=None, help="YAML file whose 'options' mapping sets the defaults of the "
                        "options below (flags override it), e.g. configs/milp/turtlebot3/radius.yaml")
    parser.add_argument("--run", default=None, help="a trained Loop run folder or a shipped pair (turtlebot3/loop): "
                        "its aligned controller tracks the MILP paths and its planner is compared (without one: "
                        "solve times and phi of the MILP paths only)")
    parser.add_argument("--horizons", type=int, nargs="+", default=[10, 20, 40, 60, 80, 100],
                        help="horizons T of the solve-time sweep")
    parser.add_argument("--sweep-maps", type=int, default=5, help="maps per horizon of the sweep")
    parser.add_argument("--horizon", type=int, default=100, help="T of the MILP paths tracked (the paper's 100)")
    parser.add_argument("--maps", type=int, default=20, help="held-out maps of the tracking comparison")
    parser.add_argument("--seed", type=int, default=10_000, help="seed of the held-out maps")
    parser.add_argument("--loops", type=int, default=2, help="M, the loops of the Loop task")
    parser.add_argument("--delta-g", type=float, default=0.2, help="largest step per coordinate (metres)")
    parser.add_argument("--time-limit", type=float, default=60.0, help="HiGHS time limit per MILP (seconds)")
    parser.add_argument("--highs-threads", type=int, default=1, help="HiGHS threads")
    parser.add_argument("--obstacle-margin", type=float, default=0.0,
                        help="metres the MILP grows every obstacle by beyond the robot radius: room for the "
                             "controller's tracking error (0: the robot radius alone)")
    parser.add_argument("--out", default="outputs/milp_comparison.json",
                        help="the figures as JSON; beside it the tables (.md), the plot (.png) and the solves so far "
                             "(.solves.jsonl, read back by a rerun: an interrupted run resumes)")
    parser.add_argument("--no-cache", action="store_true", help="solve everything again, ignoring and not writing "
                        "the .solves.jsonl file")
    known, _ = parser.parse_known_args(argv)
    if known.config:
        path = Path(known.config)
        if not path.is_file():
            parser.error(f"--config {path} does not exist")
        try:
            options = script_option_values(path, required=True)
        except ValueError as problem:
            parser.error(f"--config {problem}")
        dests = {action.dest for action in parser._actions} - {"help", "config"}
        unknown = sorted(str(k) for k in options if str(k).replace("-", "_") not in dests)
        if unknown:
            parser.error(f"--config {path}: unknown options {unknown} (known: {sorted(dests)})")
        parser.set_defaults(**{str(k).replace("-", "_"): v for k, v in options.items()})
    return parser


def main(argv=None):
    parser = parser_with_config(argv)
    args = parser.parse_args(argv)
    for name in ("sweep_maps", "maps", "highs_threads"):
        if getattr(args, name) < 1:
            parser.error(f"--{name.replace('_', '-')} must be >= 1, got {getattr(args, name)}")
    if min(args.horizons + [args.horizon]) < 3 or args.time_limit <= 0:
        parser.error("horizons must be >= 3 and --time-limit > 0")
    if not 0.0 <= args.obstacle_margin < 0.5:
        parser.error(f"--obstacle-margin must be in [0, 0.5) metres, got {args.obstacle_margin}")
    torch.set_num_threads(1)
    out = Path(args.out)
    cache = SolveCache(None if args.no_cache else out.with_suffix(".solves.jsonl"))
    if cache.done:
        print(f"{len(cache.done)} solves read back from {cache.path}")
    version = highspy.Highs().version()
    print(f"threads: torch 1, HiGHS {args.highs_threads}; HiGHS {version}; time limit "
          f"{args.time_limit:g} s per MILP; obstacles grown by the robot radius + {args.obstacle_margin:g} m")
    report = {"threads": {"torch": 1, "highs": args.highs_threads}, "highs_version": version,
              "time_limit_s": args.time_limit, "obstacle_margin_m": args.obstacle_margin, "seed": args.seed,
              "maps": args.maps, "run": args.run, "config": _repository_path(args.config),
              "sweep": [sweep(T, args.sweep_maps, args.seed, args.loops, args.delta_g, args.time_limit,
                              args.highs_threads, args.obstacle_margin, cache)
                        for T in tqdm(args.horizons, desc="MILP sweep", unit="T")]}
    if args.run:
        report["tracking"] = track(args.run, args.maps, args.seed, args.horizon, args.loops, args.time_limit,
                                   args.highs_threads, args.obstacle_margin, cache)
    from dscrl.plots import plot_solve_times
    from dscrl.provenance import git_commit

    report["commit"] = git_commit()
    table = markdown(report)
    print("\n" + table)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(report, indent=1, default=lambda v: v.tolist() if hasattr(v, "tolist") else str(v)))
    out.with_suffix(".md").write_text(table)
    plot_solve_times({f"obstacles + {args.obstacle_margin:g} m": report["sweep"]}, out.with_suffix(".png"), args.time_limit)
    print(f"wrote {out}, {out.with_suffix('.md')} and {out.with_suffix('.png')}")
    return report


if __name__ == "__main__":
    main(sys.argv[1:])
