"""Train (or evaluate) the Doggo's goal-conditioned control policy on random subgoals with PPO.

The paper's control policy pi^l(o_t | g) (section 4-B) for the Doggo, pre-trained on random goals
as in the two-stage recipe (``dscrl/recipes/colearn.py``): torchrl ``ClipPPOLoss`` + ``GAE`` on the
control reward of eq. 10 (plus a collision and a stuck penalty), data from the project's
:class:`~dscrl.collectors.PlanFollowCollector` following :class:`~dscrl.collectors.RandomSubgoals`
(random walks of subgoals at the planner's spacing ``delta_g`` = 0.2 m per coordinate, each and
the segments to it 0.25 m clear of obstacles: the robot's 0.2 m footprint plus 0.05 m). The policy
acts through the trot gait of :mod:`dscrl.planner.gait`: a 3-D velocity command (forward, left,
turn), a learned residual over a goal-seeking prior. ``docs/doggo_controller.md`` has the design
and the figures.

Train (checkpoints every iteration, atomically, the previous one kept; ``--resume`` continues
exactly, RNG states included)::

    nohup nice -n 10 env OMP_NUM_THREADS=1 python examples/train_doggo_controller.py \\
        --out runs/doggo --frames 20000000 > runs/doggo/log.txt 2>&1 &
    # after an interruption, the same command with --resume (append to the log: >>)

Evaluate on held-out ``doggo`` maps (``MapPool.generate(..., seed=10_000 + seed)``), one random
subgoal episode per map::

    python examples/train_doggo_controller.py --eval runs/doggo/controller.pt --episodes 1000
"""

from __future__ import annotations

import argparse
import json
import math
import time
from pathlib import Path

import torch
from tensordict import TensorDict
from torchrl.envs import TransformedEnv
from torchrl.objectives import ClipPPOLoss
from torchrl.objectives.value import GAE
from torchrl.record.loggers.csv import CSVLogger
from tqdm.auto import tqdm

from dscrl.checkpoint import load_checkpoint, load_file, previous_path, save_atomic
from dscrl.collectors import PlanFollowCollector, RandomSubgoals
from dscrl.envs.doggo import DoggoEnv
from dscrl.eval import run_episodes
from dscrl.losses.ppo import ppo_update
from dscrl.maps import LayoutGenerator, MapPool
from dscrl.memory import keep_freed_memory
from dscrl.planner.gait import ResidualOverPrior, TrotGait, make_gait_modules
from dscrl.recipes.config import ConfigError
from dscrl.recipes.run_folder import lock_folder
from dscrl.tasks import TASK_PRESETS

CHECKPOINT = "checkpoint.pt"
CONTROLLER = "controller.pt"
#: Options that shape the policy and the gait: stored in every checkpoint and in the shipped weights.
#: Metres of SDF every random subgoal and its segment keep: the robot's footprint radius plus the
#: 0.05 m DoggoEnv keeps for its own starts and goals.
GOAL_CLEARANCE = TASK_PRESETS["doggo"].robot_radius + 0.05
MODEL_OPTIONS = ("num_cells", "near_range", "gait_frequency", "gait_elevation", "gait_ankle", "residual_scale",
                 "goal_prior", "prior_turn_gain", "prior_repulsion", "prior_repulsion_range", "initial_scale")


def parse_args(argv=None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--out", default="runs/doggo", help="run folder (checkpoints, logs, controller.pt)")
    p.add_argument("--resume", action="store_true", help="continue from the run folder's checkpoint")
    p.add_argument("--eval", metavar="CKPT", default=None, help="evaluate this checkpoint or controller.pt and exit")
    p.add_argument("--episodes", type=int, default=1000, help="evaluation episodes (one held-out map each)")
    p.add_argument("--json-out", default=None, help="--eval: also write the figures to this JSON file")
    p.add_argument("--prior-only", action="store_true",
                   help="--eval: zero the learned residual, so the goal-seeking prior's command alone acts")
    p.add_argument("--eval-horizon", type=int, default=TASK_PRESETS["doggo"].horizon,
                   help="subgoals per evaluation episode (default: the doggo tasks' horizon, 80)")
    p.add_argument("--eval-seed", type=int, default=0, help="held-out maps: MapPool.generate(seed=10_000 + this)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--frames", type=int, default=20_000_000, help="total training frames (env transitions)")
    p.add_argument("--num-envs", type=int, default=256)
    p.add_argument("--steps", type=int, default=64, help="control steps per robot per iteration")
    p.add_argument("--num-maps", type=int, default=256, help="training maps (MapPool.generate(seed=seed))")
    p.add_argument("--resolution", type=int, default=224)
    p.add_argument("--horizon", type=int, default=80, help="subgoals per training episode")
    p.add_argument("--delta-g", type=float, default=0.2, help="subgoal spacing per coordinate (the planner's)")
    p.add_argument("--goal-clearance", type=float, default=GOAL_CLEARANCE,
                   help="metres of SDF every random subgoal keeps (default: the robot's footprint radius, 0.2 m, "
                        "plus 0.05 m, the clearance DoggoEnv keeps for its own starts and goals)")
    p.add_argument("--segment-checks", type=int, default=4,
                   help="points of each random segment (its end included) that keep --goal-clearance; 1: the subgoal only")
    p.add_argument("--subgoal-budget", type=int, default=40)
    p.add_argument("--collision-penalty", type=float, default=5.0)
    p.add_argument("--stuck-penalty", type=float, default=0.25)
    p.add_argument("--lr", type=float, default=3e-4)
    p.add_argument("--ppo-epochs", type=int, default=4)
    p.add_argument("--minibatch", type=int, default=2048)
    p.add_argument("--gamma", type=float, default=0.99)
    p.add_argument("--gae-lambda", type=float, default=0.95)
    p.add_argument("--clip-epsilon", type=float, default=0.2)
    p.add_argument("--entropy-coeff", type=float, default=1e-3)
    p.add_argument("--num-cells", type=int, nargs="+", default=[256, 256])
    p.add_argument("--near-range", type=float, default=0.5, help="NearRangeLidar feature range (m, 0: off)")
    p.add_argument("--gait-frequency", type=float, default=2.0)
    p.add_argument("--gait-elevation", type=float, default=0.5)
    p.add_argument("--gait-ankle", type=float, default=1.0)
    p.add_argument("--residual-scale", type=float, default=0.0, help="> 0: 12 residual joint commands of this weight")
    p.add_argument("--no-goal-prior", dest="goal_prior", action="store_false",
                   help="the actor's mean is the network alone (default: the goal-seeking command plus the network's residual)")
    p.add_argument("--prior-turn-gain", type=float, default=0.5, help="the prior's turn per radian of goal bearing")
    p.add_argument("--prior-repulsion", type=float, default=0.2, help="the prior's LiDAR potential-field weight")
    p.add_argument("--prior-repulsion-range", type=float, default=0.5, help="... and range (m)")
    p.add_argument("--initial-scale", type=float, default=0.5, help="TanhNormal scale (before tanh) at initialisation")
    p.add_argument("--reward-scale", type=float, default=10.0, help="rewards (eq. 10 + penalties) times this for PPO")
    p.add_argument("--scaler-steps", type=int, default=50, help="gait rollout steps that fit the observation scaler")
    p.add_argument("--threads", type=int, default=None, help="mujoco.rollout threads (default: the env's)")
    p.add_argument("--no-progress", action="store_true")
    p.add_argument("--gait-table", action="store_true",
                   help="print the open-loop gait's velocity for the basic commands and a random-command fall check")
    args = p.parse_args(argv)
    for name in ("episodes", "eval_horizon", "frames", "num_envs", "steps", "num_maps", "horizon", "subgoal_budget",
                 "ppo_epochs", "minibatch"):
        if getattr(args, name) < 1:
            raise SystemExit(f"--{name.replace('_', '-')} must be >= 1, got {getattr(args, name)}")
    return args


# ----------------------------------------------------------------------------- parts
def make_env(pool: MapPool, num_envs: int, seed: int, model: dict, threads=None, **env_kwargs) -> TransformedEnv:
    """The Doggo (episodes ended by the plan-following transform, maps left in the pool) behind the trot gait."""
    base = DoggoEnv(num_envs=num_envs, map_pool=pool, terminate_on_goal=False, max_episode_steps=None,
                    include_map=False, seed=seed, num_threads=threads, **env_kwargs)
    return TransformedEnv(base, make_gait(model, base.control_period))


def make_gait(model: dict, control_period: float = 0.1) -> TrotGait:
    return TrotGait(model["gait_frequency"], control_period, model["gait_elevation"], model["gait_ankle"],
                    model["residual_scale"])


def make_modules(model: dict, env: TransformedEnv | None = None):
    lidar = env.base_env.lidar_block if env is not None else (slice(58, 74), 3.0)
    return make_gait_modules(74, make_gait(model).command_dim, model["num_cells"], lidar=lidar,
                             near_range=model["near_range"], goal_prior=model.get("goal_prior", False),
                             prior_turn_gain=model.get("prior_turn_gain", 0.0),
                             prior_repulsion=model.get("prior_repulsion", 0.0),
                             prior_repulsion_range=model.get("prior_repulsion_range", 0.45),
                             initial_scale=model.get("initial_scale", 1.0))


def fit_scaler(env: TransformedEnv, scaler, steps: int, seed: int) -> None:
    """Fit the observation scaler on a rollout of uniformly random gait commands."""
    generator = torch.Generator().manual_seed(seed)
    env.set_seed(seed)
    td = env.reset()
    observations = []
    for _ in range(steps):
        command = torch.rand(env.action_spec.shape, generator=generator) * 2 - 1
        transition, td = env.step_and_maybe_reset(td.set("action", command))
        observations.append(transition["next", "observation"])
    scaler.fit(torch.stack(observations))


def load_run_checkpoint(out: Path) -> dict | None:
    """The run's latest checkpoint (its previous one where the latest is torn), or None for a new run."""
    path = out / CHECKPOINT
    if not (path.exists() or previous_path(path).exists()):
        return None
    return load_checkpoint(path)


def subgoal_stats(batch: TensorDict) -> dict:
    """Per-subgoal outcomes of a training batch: reached, collision (fall included), stuck (budget spent)."""
    reached = batch["next", "goal_reached"].reshape(-1)
    collision = batch["next", "collision"].reshape(-1)
    stuck = batch["next", "truncated"].reshape(-1) & ~collision
    reached = reached & ~collision
    counts = {"reached": int(reached.sum()), "collision": int(collision.sum()), "stuck": int(stuck.sum()),
              "fell": int(batch["next", "fell"].sum())}
    attempts = counts["reached"] + counts["collision"] + counts["stuck"]
    counts["success_rate"] = counts["reached"] / attempts if attempts else math.nan
    return counts


# ----------------------------------------------------------------------------- evaluation
def summarize_subgoal_episodes(records: TensorDict, horizon: int) -> dict:
    """Subgoal-reach rate of random subgoal episodes: subgoals reached before any fall, collision or
    spent budget, over all ``horizon`` subgoals of every episode (those after a failure count as
    missed; an episode that collides is not credited its last subgoal, which the plan-following
    transform counts when it is reached in the colliding step), and the episode completion rate (all subgoals, no fall or collision)."""
    episodes = records.batch_size[0]
    if episodes == 0:
        raise ValueError("no episodes to summarize: records is empty")
    collision = records["collision"].reshape(-1)
    reached = records["subgoals_reached"].clamp(max=horizon)
    # the transform counts a subgoal reached in the very step of a collision: not credited here
    reached = torch.where(collision, (reached - 1).clamp(min=0), reached).double()
    success = records["success"].reshape(-1) & ~collision
    return {
        "episodes": episodes,
        "subgoals": episodes * horizon,
        "subgoal_reach_rate": float(reached.sum() / (episodes * horizon)),
        "episode_success_rate": float(success.double().mean()),
        "collision_rate": float(collision.double().mean()),
        "stuck_rate": float((~success & ~collision).double().mean()),
        "mean_steps": float(records["steps"].double().mean()),
    }


def evaluate(actor, model: dict, episodes: int, horizon: int, seed: int = 0, subgoal_budget: int = 40,
             delta_g: float = 0.2, goal_clearance: float = GOAL_CLEARANCE, resolution: int = 224, progress: bool = True,
             threads=None, segment_checks: int = 4, **env_kwargs) -> dict:
    """One random subgoal episode per held-out map (``MapPool.generate(seed=10_000 + seed)``), the
    policy's deterministic actions; :func:`summarize_subgoal_episodes` of the records."""
    pool = MapPool.generate(LayoutGenerator.from_preset("doggo"), num_maps=episodes, resolution=resolution,
                            seed=10_000 + seed)
    env = make_env(pool, episodes, 10_000 + seed, model, threads=threads, **env_kwargs)
    planner = RandomSubgoals(horizon, delta_g, goal_clearance, generator=torch.Generator().manual_seed(10_000 + seed),
                             segment_checks=segment_checks)
    records, _ = run_episodes(env, planner, actor, subgoal_budget, progress=progress)
    env.close()
    return summarize_subgoal_episodes(records, horizon)


def load_actor(path) -> tuple:
    state = load_file(path, "controller weights")
    model = state["model"]
    actor, _, _ = make_modules(model)
    actor.load_state_dict({k: v.float() for k, v in state["actor"].items()})
    return actor, model, state


# ----------------------------------------------------------------------------- training
def train(args) -> dict:
    torch.set_num_threads(1)
    out = Path(args.out)
    if not args.resume and ((out / CHECKPOINT).exists() or previous_path(out / CHECKPOINT).exists()):
        raise SystemExit(f"--out {out} holds a training run's checkpoint: add --resume to continue it, or choose "
                         "another --out (a new run would overwrite it)")
    try:  # one process per run folder, as the recipe's runs (dscrl.recipes.run_folder)
        lock_folder(out, "--out")
    except ConfigError as busy:
        raise SystemExit(str(busy)) from None
    model = {key: getattr(args, key) for key in MODEL_OPTIONS}
    state = load_run_checkpoint(out) if args.resume else None
    if state is not None:
        model = state["model"]  # the policy's shape is the checkpoint's
        changed = {key: (value, vars(args).get(key)) for key, value in state["args"].items()
                   if key not in ("resume", "frames", "no_progress", "out", "eval", "threads") and vars(args).get(key) != value}
        if changed:
            print(f"resuming with options that differ from the checkpoint's (checkpoint, now): {changed}; "
                  "the run is then not the uninterrupted one", flush=True)
    torch.manual_seed(args.seed)
    pool = MapPool.generate(LayoutGenerator.from_preset("doggo"), num_maps=args.num_maps, resolution=args.resolution,
                            seed=args.seed)
    env = make_env(pool, args.num_envs, args.seed, model, threads=args.threads)
    actor, critic, scaler = make_modules(model, env)
    loss = ClipPPOLoss(actor, critic, clip_epsilon=args.clip_epsilon, entropy_coeff=args.entropy_coeff,
                       normalize_advantage=True)
    gae = GAE(gamma=args.gamma, lmbda=args.gae_lambda, value_network=critic, average_gae=False)
    optimizer = torch.optim.Adam(loss.parameters(), lr=args.lr)
    counters = {"iteration": 0, "frames": 0, "wall_clock_s": 0.0}
    if state is not None:
        actor.load_state_dict(state["actor"])
        critic.load_state_dict(state["critic"])
        optimizer.load_state_dict(state["optimizer"])
        counters.update(state["counters"])
        print(f"resumed from {out} at iteration {counters['iteration']}, {counters['frames']:,} frames", flush=True)
    else:
        fit_scaler(env, scaler, args.scaler_steps, args.seed)

    subgoal_generator = torch.Generator()
    planner = RandomSubgoals(args.horizon, args.delta_g, args.goal_clearance, generator=subgoal_generator,
                             segment_checks=args.segment_checks)
    frames_per_batch = args.num_envs * args.steps
    collector = PlanFollowCollector(env, planner, actor, frames_per_batch=frames_per_batch, total_frames=-1,
                                    subgoal_budget=args.subgoal_budget, collision_penalty=args.collision_penalty,
                                    stuck_penalty=args.stuck_penalty, reset_at_each_iter=True)
    if state is not None:
        torch.set_rng_state(state["torch_rng"])  # after building: the collector's set-up may draw
    (out / "config.json").write_text(json.dumps({**vars(args), "model": model}, indent=2))
    logger = CSVLogger(exp_name="logs", log_dir=str(out))
    iterations = math.ceil(args.frames / frames_per_batch)
    batches = iter(collector)
    progress = tqdm(range(counters["iteration"], iterations), initial=counters["iteration"], total=iterations,
                    desc="doggo PPO", disable=args.no_progress, mininterval=5.0)
    last = {}
    for iteration in progress:
        start = time.perf_counter()
        # every iteration starts from fresh resets drawn from seeds of its own: a resumed run repeats it exactly
        iteration_seed = args.seed * 1_000_003 + iteration
        env.set_seed(iteration_seed)
        subgoal_generator.manual_seed(iteration_seed)
        batch, _ = next(batches)
        collect_s = time.perf_counter() - start
        stats = subgoal_stats(batch)
        batch["next", "reward"] = batch["next", "reward"] * args.reward_scale
        losses = ppo_update(batch, loss, gae, optimizer, args.ppo_epochs, args.minibatch)
        elapsed = time.perf_counter() - start
        counters["iteration"] = iteration + 1
        counters["frames"] += batch.numel()
        counters["wall_clock_s"] += elapsed
        save_atomic({"model": model, "args": vars(args), "counters": counters, "actor": actor.state_dict(),
                         "critic": critic.state_dict(), "optimizer": optimizer.state_dict(),
                         "torch_rng": torch.get_rng_state()}, out / CHECKPOINT)
        save_atomic({"model": model, "actor": actor.state_dict(), "counters": dict(counters)}, out / CONTROLLER,
                    keep_previous=False)
        frames = counters["frames"]
        last = {"frames": frames, "wall_clock_s": counters["wall_clock_s"], "frames_per_s": batch.numel() / elapsed,
                "collect_frames_per_s": batch.numel() / collect_s, **{f"train/{k}": v for k, v in stats.items()},
                **{f"ppo/{k}": v for k, v in losses.items()}}
        for key, value in last.items():
            logger.log_scalar(key, value, step=frames)
        progress.set_postfix(sr=f"{stats['success_rate']:.3f}", fps=f"{last['frames_per_s']:.0f}", frames=frames,
                             refresh=False)
        if args.no_progress or iteration % 10 == 0:
            print(f"it {iteration + 1} frames {frames:,} sr {stats['success_rate']:.4f} coll {stats['collision']} "
                  f"stuck {stats['stuck']} reached {stats['reached']} fps {last['frames_per_s']:.0f} "
                  f"entropy {losses.get('entropy', float('nan')):.2f}", flush=True)
    collector.shutdown()
    return {"counters": counters, "last": last}


def gait_table(model: dict, seconds: float = 3.0, random_robots: int = 64, random_seconds: float = 20.0) -> dict:
    """Open-loop figures of the gait prior on an open floor (one 2 cm disc in a corner), heading 0:
    the mean velocity (m/s) and yaw rate (rad/s, unwrapped) of the basic commands over ``seconds``
    from rest, and the falls of ``random_robots`` robots whose uniformly random command is redrawn
    every second for ``random_seconds``."""
    from dscrl.maps.layout import Circle, Layout

    pool = MapPool.from_layouts([Layout((-1.5, -1.5, 1.5, 1.5), (Circle((1.4, 1.4), 0.02),), start=(-1.0, -1.0))],
                                resolution=64)
    basic = {"forward (1, 0, 0)": (1, 0, 0), "backward (-1, 0, 0)": (-1, 0, 0), "left (0, 1, 0)": (0, 1, 0),
             "right (0, -1, 0)": (0, -1, 0), "turn (0, 0, 1)": (0, 0, 1), "turn (0, 0, -1)": (0, 0, -1),
             "half forward (0.5, 0, 0)": (0.5, 0, 0), "zero (0, 0, 0)": (0, 0, 0)}

    def run(commands_at, robots: int, steps: int):
        env = make_env(pool, robots, 0, model)
        env.reset()
        env.base_env.place(list(range(robots)), [[0.0, 0.0]] * robots)
        td = env.reset(TensorDict({"_reset": torch.zeros(robots, 1, dtype=torch.bool)}, [robots]))
        fell = torch.zeros(robots, dtype=torch.bool)
        yaw, heading = torch.zeros(robots), env.base_env._heading.clone()
        for step in range(steps):
            command = torch.zeros(env.action_spec.shape)
            command[:, :3] = commands_at(step)
            td = env.step(td.set("action", command))["next"]
            fell |= td["fell"].reshape(-1)
            turn = env.base_env._heading - heading
            yaw += torch.atan2(torch.sin(turn), torch.cos(turn))  # unwrapped
            heading = env.base_env._heading.clone()
        position = td["position"].clone()
        env.close()
        return position, yaw, fell

    steps = round(seconds / 0.1)
    position, yaw, fell = run(lambda step: torch.tensor(list(basic.values()), dtype=torch.float32), len(basic), steps)
    table = {name: {"vx": float(position[k, 0] / seconds), "vy": float(position[k, 1] / seconds),
                    "yaw_rate": float(yaw[k] / seconds), "fell": bool(fell[k])} for k, name in enumerate(basic)}
    generator = torch.Generator().manual_seed(0)
    draws = torch.rand(round(random_seconds), random_robots, 3, generator=generator) * 2 - 1
    _, _, fell = run(lambda step: draws[step // 10], random_robots, round(random_seconds / 0.1))
    return {"basic commands": table, "random commands": {"robots": random_robots, "seconds": random_seconds,
                                                          "fell": int(fell.sum())}}


def main(argv=None):
    args = parse_args(argv)
    torch.set_num_threads(1)
    keep_freed_memory()  # tensors reuse freed memory instead of page-faulting (dscrl.memory)
    if args.gait_table:
        model = {key: getattr(args, key) for key in MODEL_OPTIONS}
        table = gait_table(model)
        for name, row in table["basic commands"].items():
            print(f"{name:26s} vx {row['vx']:+.3f} m/s  vy {row['vy']:+.3f} m/s  yaw {row['yaw_rate']:+.3f} rad/s  "
                  f"fell {row['fell']}")
        print(f"random commands: {table['random commands']}")
        return table
    if args.eval:
        actor, model, state = load_actor(args.eval)
        if args.prior_only:
            residuals = [m for m in actor.modules() if isinstance(m, ResidualOverPrior)]
            if not residuals:
                raise SystemExit(f"--prior-only: {args.eval} has no goal-seeking prior (trained with --no-goal-prior)")
            residuals[0].zero_residual()
        counters = state.get("counters", {})
        result = evaluate(actor, model, args.episodes, args.eval_horizon, seed=args.eval_seed,
                          subgoal_budget=args.subgoal_budget, delta_g=args.delta_g, goal_clearance=args.goal_clearance,
                          resolution=args.resolution, progress=not args.no_progress, threads=args.threads,
                          segment_checks=args.segment_checks)
        result["checkpoint"] = str(args.eval)
        result["prior_only"] = bool(args.prior_only)
        result["goal_clearance"] = args.goal_clearance
        result["trained_frames"] = counters.get("frames")
        result["training_wall_clock_s"] = counters.get("wall_clock_s")
        if args.json_out:
            Path(args.json_out).write_text(json.dumps(result, indent=2))
        print(json.dumps(result, indent=2))
        print(f"subgoal-reach rate without fall or collision: {100 * result['subgoal_reach_rate']:.2f}% of "
              f"{result['subgoals']:,} subgoals in {result['episodes']} held-out episodes "
              f"(episodes completed: {100 * result['episode_success_rate']:.1f}%)")
        return result
    return train(args)


if __name__ == "__main__":
    main()
