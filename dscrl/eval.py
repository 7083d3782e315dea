"""Evaluation of a planning + control pair: success rate and time to reach (paper section 5-B-1).

A plan **succeeds** when its exact robustness phi(tau) > 0 *and* the control policy follows it to
the last subgoal g_T without a collision, inside the per-subgoal step budget. **Time to reach**
(TtR) is the robot time, in seconds, from the start to g_T, over successful episodes only. Both
are measured over ``num_episodes`` episodes (default 1,000, as in the paper), one per robot of a
batched env whose maps come from a held-out :class:`~dscrl.maps.MapPool`.

:func:`format_table` writes the paper's Table I layout (task rows; SR and TtR without and with
alignment) as Markdown; where the records carry it, also phi of the plan against phi of the
**executed trajectory** and the share of episodes whose plan satisfied phi but whose execution did not.

The executed trajectory is read at the plan's clock: state ``t`` is where the robot was when it
reached subgoal ``g_t`` (``g_0``: the start), and for the subgoals it never reached (a collision, a
stuck subgoal) the position where its episode ended. phi, with the same exact robustness as the
plan's (``robustness_fn``), then asks whether the robot itself visited what the plan promised and
kept clear of obstacles at those states; a collision ends the trajectory inside the robot radius
of an obstacle, so ``G avoid`` fails.

phi reads the subgoals only, while the robot drives the straight segments between them. Where the
records carry each plan's least clearance along its segments (``"segment_clearance"``, metres beyond
the robot radius, :data:`SEGMENT_POINTS` points a segment; ``dscrl eval`` fills it in),
:func:`summarize` also gives the share of plans with a segment inside the robot radius of an
obstacle and the collision rate on those episodes and on the others: how much of a deployment's
failure the plans' segments explain.
"""

from __future__ import annotations

import math
from contextlib import nullcontext
from dataclasses import asdict, dataclass, field

import torch
from tensordict import TensorDict
from torchrl.envs import TransformedEnv
from torchrl.envs.utils import ExplorationType, set_exploration_type, step_mdp
from tqdm.auto import tqdm

from dscrl.collectors.plan_follow import PlanFollowTransform


#: Points inside every plan segment at which ``"segment_clearance"`` reads the map (module doc).
SEGMENT_POINTS = 8


@dataclass
class EvalResult:
    """Metrics of one evaluation (fractions in [0, 1], times in seconds)."""

    episodes: int
    success_rate: float
    time_to_reach: float
    mean_robustness: float
    plan_satisfaction: float
    follow_rate: float
    collision_rate: float
    extra: dict = field(default_factory=dict)
    # phi of the executed trajectory (module doc); nan where the records do not carry it
    mean_executed_robustness: float = math.nan
    execution_satisfaction: float = math.nan  # share of episodes whose executed trajectory satisfies phi
    plan_kept_execution_violated: float = math.nan  # share whose plan satisfies phi and execution does not
    # the straight segments between subgoals (records' "segment_clearance", module doc); nan without it
    plan_segments_blocked: float = math.nan  # share of plans with a segment point inside the robot radius of an obstacle
    collision_rate_blocked: float = math.nan  # collisions among those episodes
    collision_rate_clear: float = math.nan  # collisions among the others

    def as_dict(self) -> dict:
        return asdict(self)


def summarize(records: TensorDict, control_period: float) -> EvalResult:
    """Success rate, TtR and friends from plan-level records (one row per episode).

    ``records`` needs ``"robustness"`` (exact phi(tau)), ``"success"`` (reached g_T without
    collision), ``"collision"`` and ``"steps"``; with ``"executed_robustness"`` (phi of the executed
    trajectory, :func:`run_episodes`) the execution's satisfaction and the share of episodes whose
    plan satisfied phi but whose execution did not are filled in too; with ``"segment_clearance"``
    (:func:`dscrl.planner.select.segment_clearance` of each plan, metres beyond the robot radius) the
    share of plans whose straight segments pass inside the robot radius of an obstacle, and the
    collision rate with and without such a segment.
    """
    if records.batch_size[0] == 0:
        raise ValueError("no episodes to summarize: records is empty")
    satisfied, followed, success = success_flags(records)
    steps = records["steps"].to(torch.float64)
    ttr = (steps[success] * control_period).mean().item() if success.any() else math.nan
    measured = {}
    if "segment_clearance" in records.keys():
        blocked = records["segment_clearance"] < 0
        collision = records["collision"].bool()
        measured = {"plan_segments_blocked": blocked.double().mean().item(),
                     "collision_rate_blocked": collision[blocked].double().mean().item() if blocked.any() else math.nan,
                     "collision_rate_clear": collision[~blocked].double().mean().item() if (~blocked).any() else math.nan}
    if "executed_robustness" in records.keys():
        executed = records["executed_robustness"].double()
        measured |= {"mean_executed_robustness": executed.mean().item(),
                     "execution_satisfaction": (executed > 0).double().mean().item(),
                     "plan_kept_execution_violated": (satisfied & ~(executed > 0)).double().mean().item()}
    return EvalResult(
        episodes=records.batch_size[0],
        success_rate=success.double().mean().item(),
        time_to_reach=ttr,
        mean_robustness=records["robustness"].double().mean().item(),
        plan_satisfaction=satisfied.double().mean().item(),
        follow_rate=followed.double().mean().item(),
        collision_rate=records["collision"].double().mean().item(),
        **measured,  # the segment and execution fields the records carry
    )


def episode_outcomes(records: TensorDict, control_period: float) -> list[dict]:
    """One row per episode (in robot order): what :func:`summarize` averages, kept per episode so two
    evaluations on the same held-out maps can be compared episode by episode
    (:func:`paired_time_to_reach`). Keys: ``episode``, ``success`` (phi > 0 and followed to g_T),
    ``satisfied``, ``followed``, ``collision``, ``robustness``, ``steps``, ``time_s``, and where the
    records carry it ``executed_robustness`` and ``executed_satisfied`` (phi of the executed trajectory)."""
    columns = (*success_flags(records), records["collision"].bool(), records["robustness"], records["steps"])
    rows = [{"episode": k, "success": bool(ok), "satisfied": bool(sat), "followed": bool(fol),
             "collision": bool(col), "robustness": float(rho), "steps": int(steps),
             "time_s": float(steps) * control_period}
            for k, (sat, fol, ok, col, rho, steps) in enumerate(zip(*(c.tolist() for c in columns)))]
    if "executed_robustness" in records.keys():
        for row, rho in zip(rows, records["executed_robustness"].tolist()):
            row.update(executed_robustness=float(rho), executed_satisfied=rho > 0)
    return rows


def success_flags(records: TensorDict) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """``(satisfied, followed, success)`` per episode of plan-level ``records``: exact phi > 0,
    followed to g_T without a collision, and both (the paper's success; defined here only)."""
    satisfied = records["robustness"] > 0
    followed = records["success"].bool()
    return satisfied, followed, satisfied & followed


def write_episode_outcomes(path, rows: list[dict]) -> None:
    """:func:`episode_outcomes` rows as a CSV file, one line per episode (``dscrl eval --episodes-out``)."""
    import csv

    with open(path, "w", newline="") as out:
        writer = csv.DictWriter(out, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)


def read_episode_outcomes(path) -> list[dict]:
    """The rows :func:`write_episode_outcomes` wrote, with ``success`` a bool and ``time_s`` a float,
    as :func:`paired_time_to_reach` takes them."""
    import csv

    with open(path, newline="") as f:
        rows = list(csv.DictReader(f))
    missing = {"success", "time_s"} - set(rows[0] if rows else {})
    if not rows or missing:
        raise ValueError(f"{path} is not a `dscrl eval --episodes-out` file: "
                         + ("it has no episodes" if not rows else f"no column {', '.join(sorted(missing))}"))
    return [{**row, "success": row["success"] == "True", "time_s": float(row["time_s"])} for row in rows]


def paired_time_to_reach(first: list[dict], second: list[dict]) -> tuple[float, float, int]:
    """TtR of two evaluations over the episodes *both* succeed on: ``(ttr_first, ttr_second, n)``.

    Why: TtR averages over successful episodes only, so a pair that succeeds more often also
    averages in the harder, longer episodes the other one fails; on common successes the two
    columns time the same maps and starts. ``first`` and ``second`` are :func:`episode_outcomes`
    rows of the same held-out maps (same seed and episode count).
    """
    if len(first) != len(second):
        raise ValueError(f"the evaluations have {len(first)} and {len(second)} episodes: pair the same held-out "
                         "maps (same --seed and --episodes)")
    both = [(a["time_s"], b["time_s"]) for a, b in zip(first, second) if a["success"] and b["success"]]
    if not both:
        return math.nan, math.nan, 0
    return sum(a for a, _ in both) / len(both), sum(b for _, b in both) / len(both), len(both)


@torch.no_grad()
def run_episodes(
    env,
    planner,
    actor,
    subgoal_budget: int = 40,
    robustness_fn=None,
    max_steps: int | None = None,
    trajectories: int = 0,
    progress: bool = False,
    sample_actions: bool = False,
    seed: int = 0,
    sample_plans: bool = False,
    on_step=None,
) -> tuple[TensorDict, torch.Tensor | None]:
    """Runs exactly one plan-following episode per robot of ``env``.

    The planner is deterministic (the deployed plan), unless ``sample_plans``: then each plan is
    a draw from the planning policy (torch's generator; what a policy gradient on r_h needs). The
    control policy is deterministic too, unless
    ``sample_actions``: then its actions are drawn from its distribution (the PPO policy itself),
    from torch's generator seeded with ``seed`` inside :func:`torch.random.fork_rng` (the caller's
    random state is left as it was). Why sampling: a deterministic controller held still by the
    collision monitor sees the same input every step, so it repeats the action that is held.

    Returns the plan-level records (one row per robot, in robot order, with ``"executed"``
    ``[T+1, 2]``, the executed trajectory at the plan's clock (module doc), and with a
    ``robustness_fn`` its phi, ``"executed_robustness"``) and, when
    ``trajectories > 0``, the executed positions of the first ``trajectories`` robots as a
    ``[steps + 1, trajectories, 2]`` tensor (rows after an episode's end repeat its last position).
    ``on_step(base_env, done)``, when given, is called after every env step with the robots whose
    episode ended before it (e.g. to render a robot while its episode runs).
    """
    base = env.base_env if isinstance(env, TransformedEnv) else env  # behind a collision monitor
    transform = PlanFollowTransform(planner, subgoal_budget, robustness_fn, map_pool=getattr(base, "map_pool", None))
    tenv = TransformedEnv(env, transform)
    num_envs = env.batch_size[0]
    done = torch.zeros(num_envs, dtype=torch.bool)
    first: list[TensorDict] = []
    control_mode = ExplorationType.RANDOM if sample_actions else ExplorationType.DETERMINISTIC
    # only a sampling controller draws from torch's generator: give it its own seeded stream
    own_stream = torch.random.fork_rng(devices=[]) if sample_actions else nullcontext()
    with own_stream, set_exploration_type(ExplorationType.DETERMINISTIC):
        if sample_actions:
            torch.manual_seed(seed)
        with set_exploration_type(ExplorationType.RANDOM) if sample_plans else nullcontext():
            td = tenv.reset()
        horizon = transform._state["plan"].shape[1] - 1
        limit = max_steps or (horizon + 1) * subgoal_budget + 1
        path = [td["position"][:trajectories].clone()] if trajectories else None
        # the executed trajectory at the plan's clock (module doc): every state starts at g_0
        executed = td["position"].unsqueeze(1).repeat(1, horizon + 1, 1)
        plan_steps = torch.arange(horizon + 1, device=executed.device)
        for _ in tqdm(range(limit), disable=not progress, desc="evaluating", leave=False):
            with set_exploration_type(control_mode):
                td = actor(td)
            heading_to = transform._state["subgoal_index"].clone()
            td = tenv.step(td)
            if on_step is not None:
                on_step(base, done)
            reached = transform._state["subgoal_index"] > heading_to
            if path is not None:
                position = td["next", "position"][:trajectories].clone()
                still = done[:trajectories]
                position[still] = path[-1][still]
                path.append(position)
            records = transform.pop_records()
            ended = torch.zeros_like(done)
            if records is not None:
                ended[records["env_index"]] = True
            # a subgoal reached, or the episode ended heading to it: it and the later states are here
            moved = (reached | ended) & ~done
            if moved.any():
                here = (plan_steps.view(1, -1) >= heading_to.view(-1, 1)) & moved.view(-1, 1)
                executed = torch.where(here.unsqueeze(-1), td["next", "position"].unsqueeze(1), executed)
            if records is not None:
                fresh = ~done[records["env_index"]]
                if fresh.any():
                    first.append(records[fresh])
                    done[records["env_index"][fresh]] = True
            if done.all():
                break
            td = step_mdp(td)
    if not done.all():
        raise RuntimeError(
            f"{int((~done).sum())} episodes did not end within {limit} steps: the env must "
            "truncate, or the subgoal budget must end stuck episodes"
        )
    records = torch.cat(first, 0)
    records = records[records["env_index"].argsort()]
    records["executed"] = executed[records["env_index"]]
    if robustness_fn is not None:
        records["executed_robustness"] = robustness_fn(records["executed"], records["map", "sdf"],
                                                       records["map", "extent"]).to(records["robustness"])
    return records, (torch.stack(path) if path is not None else None)


def evaluate(
    env,
    planner,
    actor,
    subgoal_budget: int = 40,
    robustness_fn=None,
    control_period: float | None = None,
    progress: bool = False,
) -> EvalResult:
    """SR, TtR and mean robustness over one episode per robot of ``env`` (see module doc).

    For the paper's 1,000 episodes, build ``env`` with ``num_envs=1000`` on a held-out map pool.
    """
    records, _ = run_episodes(env, planner, actor, subgoal_budget, robustness_fn, progress=progress)
    period = control_period if control_period is not None else float(env.control_period)
    return summarize(records, period)


def samples_to_converge(samples, scores, tolerance: float = 0.05, final_window: int = 3) -> float:
    """Samples until a training curve converges (the paper's Table III criterion).

    The final score is the mean of the last ``final_window`` points; the curve has converged at the
    first sample count from which every later score stays within ``tolerance`` (relative) of it.
    Returns ``nan`` for an empty curve.
    """
    samples = torch.as_tensor(samples, dtype=torch.float64)
    scores = torch.as_tensor(scores, dtype=torch.float64)
    if samples.shape != scores.shape:
        raise ValueError(f"samples and scores must have the same shape, got {tuple(samples.shape)} and {tuple(scores.shape)}")
    if scores.numel() == 0:
        return math.nan
    final = scores[-final_window:].mean()
    within = (scores - final).abs() <= tolerance * final.abs().clamp_min(1e-12)
    # index of the first point after the last point outside the band
    outside = (~within).nonzero()
    first = 0 if outside.numel() == 0 else int(outside[-1]) + 1
    return float(samples[min(first, samples.numel() - 1)])


#: Each robot preset's name as tables print it.
ROBOT_NAMES = {"turtlebot3": "TurtleBot3", "doggo": "Doggo"}


def format_table(results: dict[str, dict[str, EvalResult]], robot: str = "TurtleBot3") -> str:
    """The paper's Table I layout as Markdown.

    ``results[task]["unaligned"]`` and ``results[task]["aligned"]`` are :class:`EvalResult`s
    (either may be missing and prints as a dash). Where a column's results carry phi of the executed
    trajectory, two more columns follow per such column: the share of plans and of executed
    trajectories that satisfy phi, and the share of episodes whose plan satisfied phi and whose
    execution did not.
    """

    def sr(result):
        return "-" if result is None else f"{100 * result.success_rate:.1f}%"

    def ttr(result):
        return "-" if result is None or math.isnan(result.time_to_reach) else f"{result.time_to_reach:.1f}"

    def phi(result):
        if result is None or math.isnan(result.execution_satisfaction):
            return "-"
        return f"{100 * result.plan_satisfaction:.1f}% / {100 * result.execution_satisfaction:.1f}%"

    def broken(result):
        return "-" if result is None or math.isnan(result.plan_kept_execution_violated) else \
            f"{100 * result.plan_kept_execution_violated:.1f}%"

    every = [r for pair in results.values() for r in pair.values() if r is not None]
    execution = any(not math.isnan(r.execution_satisfaction) for r in every)
    header = f"| {robot} | SR without alignment | SR with alignment | TtR without (s) | TtR with (s) | episodes |"
    if execution:  # phi of the plan beside phi of the executed trajectory, for the columns that have it
        columns = [c for c in ("unaligned", "aligned") if any(not math.isnan(getattr(p.get(c), "execution_satisfaction",
                                                                                      math.nan)) for p in results.values())]
        for column in columns:
            suffix = "without alignment" if column == "unaligned" else "with alignment"
            header += f" phi>0 plan / executed {suffix} | plan met, execution not {suffix} |"
    else:
        columns = []
    lines = [header, "|" + "---|" * (header.count("|") - 1)]
    for task, pair in results.items():
        unaligned, aligned = pair.get("unaligned"), pair.get("aligned")
        episodes = max((r.episodes for r in (unaligned, aligned) if r is not None), default=0)
        line = f"| {task} | {sr(unaligned)} | {sr(aligned)} | {ttr(unaligned)} | {ttr(aligned)} | {episodes} |"
        for column in columns:
            line += f" {phi(pair.get(column))} | {broken(pair.get(column))} |"
        lines.append(line)
    return "\n".join(lines)
