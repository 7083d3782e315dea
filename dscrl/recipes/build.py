"""The parts of a co-learning run, built from its :class:`~dscrl.recipes.config.Config`: the
planning policy, the goal-conditioned controller, the batched robot env, and a trained pair ready
for evaluation on held-out maps."""

from __future__ import annotations

import functools
from pathlib import Path

import torch
from torchrl.envs import TransformedEnv

from dscrl.checkpoint import CheckpointError, load_file, state_dict_from
from dscrl.maps import LayoutGenerator, MapPool, SignedDistanceField
from dscrl.planner import MapEncoder, PlanningPolicy, exact_phi_score, make_control_modules
from dscrl.recipes.config import Config, resolve_device
from dscrl.tasks import make_task


def make_planner(cfg: Config, task, architecture: dict | None = None) -> PlanningPolicy:
    """The planning policy of eq. 6 for ``task``, on the cached pre-trained frozen encoder, with
    ``cfg``'s decoder sizes and ``cfg.planner_hypotheses`` plans per start (more than one: the one
    with the highest exact phi is kept, :func:`~dscrl.planner.exact_phi_score`), or the decoder
    ``architecture`` (:meth:`PlanningPolicy.architecture` of saved weights). Its deterministic plans
    keep ``robot radius + cfg.plan_clearance`` of SDF at every subgoal and ``cfg.plan_segments``
    points inside every segment, and ``robot radius + cfg.plan_preferred_clearance`` where the map
    allows it (``plan_clearance < 0``: the plan as the decoder gives it, the paper's)."""
    clearance = task.robot_radius + cfg.plan_clearance if cfg.plan_clearance >= 0 else None
    preferred = (task.robot_radius + cfg.plan_preferred_clearance
                 if clearance is not None and cfg.plan_preferred_clearance > cfg.plan_clearance else None)
    decoder = {"num_layers": cfg.planner_layers, "max_queries": cfg.planner_max_queries, "d_model": cfg.planner_d_model,
               "dim_feedforward": cfg.planner_dim_feedforward, "hypotheses": cfg.planner_hypotheses,
               "hypothesis_split": cfg.planner_hypothesis_split, "refine_passes": cfg.planner_refine_passes,
               **(architecture or {})}
    if decoder["hypotheses"] > 1:
        decoder["hypothesis_score"] = exact_phi_score(task)
    return PlanningPolicy(horizon=task.horizon, delta_g=cfg.delta_g, encoder=MapEncoder.pretrained(),
                          init_scale=0.1, min_clearance=clearance, clear_segments=cfg.plan_segments,
                          preferred_clearance=preferred, **decoder)


def load_planner(cfg: Config, task, state_dict: dict) -> PlanningPolicy:
    """:func:`make_planner` for ``cfg``'s deployment options and the decoder of ``state_dict``
    (whatever its sizes, layers and hypotheses), with those weights loaded."""
    try:
        planner = make_planner(cfg, task, PlanningPolicy.architecture(state_dict))
        planner.load_state_dict(state_dict)
    except (KeyError, RuntimeError, ValueError) as wrong:
        raise CheckpointError(f"the planner weights do not fit a PlanningPolicy for {cfg.task} "
                              f"(T = {task.horizon}): {str(wrong).splitlines()[0]}") from None
    return planner


def phi_trained_planner(cfg: Config) -> tuple[Config, dict | None, dict | None]:
    """``(cfg, weights, architecture)`` of ``cfg.planner_checkpoint`` (a planner trained on phi
    alone): its decoder's shape is written into the returned config, so the run records it. Without
    a checkpoint, ``(cfg, None, None)``."""
    import dataclasses

    if not cfg.planner_checkpoint:
        return cfg, None, None
    weights = load_file(cfg.planner_checkpoint, "--planner-checkpoint")
    decoder = PlanningPolicy.architecture(weights)
    split = decoder["hypothesis_split"] if decoder["hypotheses"] > 1 else cfg.planner_hypothesis_split
    cfg = dataclasses.replace(cfg, planner_layers=decoder["num_layers"], planner_hypotheses=decoder["hypotheses"],
                              planner_d_model=decoder["d_model"], planner_dim_feedforward=decoder["dim_feedforward"],
                              planner_hypothesis_split=split, planner_refine_passes=decoder.get("refine_passes", 1))
    return cfg, weights, decoder


def make_losses(cfg: Config, task, planner: PlanningPolicy, actor, critic) -> dict:
    """The objectives and optimisers of a run: ``ppo`` (torchrl ``ClipPPOLoss``), ``gae``,
    ``control_optim``, ``planner_loss`` (``cfg.loss``: eq. 4, eq. 5 or the reward machine, with its
    PID Lagrangian) and ``planner_optim`` (the decoder's weights; the encoder is frozen)."""
    from torchrl.objectives import ClipPPOLoss
    from torchrl.objectives.value import GAE

    from dscrl.losses import PIDLagrangian, RewardMachineLoss, RewardShapingLoss, STLConstrainedPGLoss

    losses = {"stl": STLConstrainedPGLoss, "rs": RewardShapingLoss, "rm": RewardMachineLoss}
    ppo = ClipPPOLoss(actor, critic, clip_epsilon=cfg.clip_epsilon, entropy_coeff=cfg.entropy_coeff,
                      normalize_advantage=True)
    lagrangian = PIDLagrangian(kp=cfg.pid_kp, ki=cfg.pid_ki, kd=cfg.pid_kd, initial_value=cfg.lambda_init)
    planner_loss = losses[cfg.loss](planner, task, lagrangian=lagrangian, semantics=cfg.semantics,
                                    temperature=cfg.temperature,
                                    baseline="group" if cfg.planner_group_size > 1 else "mean",
                                    estimator=cfg.planner_estimator)
    planner_loss.to(next(planner.parameters()).device)
    return {"ppo": ppo, "gae": GAE(gamma=cfg.gamma, lmbda=cfg.gae_lambda, value_network=critic, average_gae=False),
            "control_optim": torch.optim.Adam(ppo.parameters(), lr=cfg.lr_control), "planner_loss": planner_loss,
            "planner_optim": torch.optim.Adam(planner.decoder_parameters(), lr=cfg.lr_planner)}


def make_controller(cfg: Config, env):
    """The goal-conditioned actor and critic (section 4-B) for ``env``, with the inputs ``cfg`` asks for;
    with ``cfg.doggo_gait`` the Doggo's gait-command actor and critic (:func:`~dscrl.planner.gait.make_gait_modules`)."""
    if cfg.doggo_gait:
        from dscrl.planner.gait import make_gait_modules

        base = env.base_env if isinstance(env, TransformedEnv) else env
        actor, critic, _ = make_gait_modules(env.observation_spec["observation"].shape[-1],
                                             env.action_spec.shape[-1], lidar=base.lidar_block)
        return actor, critic
    return make_control_modules(env.observation_spec["observation"].shape[-1], env.action_spec,
                                next_goal_key="next_goal_obs" if cfg.control_lookahead else None,
                                time_key="subgoal_time" if cfg.control_subgoal_time else None,
                                lidar=getattr(env, "lidar_block", None), near_range=cfg.control_near_range)


def make_env(cfg: Config, pool: MapPool, num_envs: int, seed: int, start_groups: int = 1):
    """The batched robot env for plan following: the plan-following transform ends episodes
    (last subgoal, stuck subgoal, collision), and the maps stay in the pool (read by "map_index");
    ``start_groups`` robots in a row share a map and start at each full reset."""
    if cfg.robot == "turtlebot3":
        from dscrl.envs.turtlebot import TurtleBotEnv as Env
    else:
        from dscrl.envs.doggo import DoggoEnv as Env
    wheeled = [flag for flag, on in (("--forward-only", cfg.forward_only), ("--collision-monitor", cfg.collision_monitor))
               if on]
    if wheeled and cfg.robot != "turtlebot3":
        raise ValueError(f"{' and '.join(wheeled)} act on a differential-drive robot's forward speed; {cfg.robot}'s "
                         "actions are joint commands")
    options = {"goal_radius": cfg.goal_radius} if cfg.goal_radius > 0 else {}
    if cfg.forward_only:
        options["forward_only"] = True
    if cfg.robot == "doggo":  # MuJoCo's threads as torch's (set_threads): one thread steps deterministically
        options["num_threads"] = torch.get_num_threads()
    env = Env(num_envs=num_envs, map_pool=pool, terminate_on_goal=False, max_episode_steps=None,
              include_map=False, seed=seed, device=resolve_device(cfg.device) if cfg.robot == "turtlebot3" else "cpu",
              start_groups=start_groups, **options)
    if cfg.doggo_gait:
        from dscrl.planner.gait import TrotGait

        env = TransformedEnv(env, TrotGait(control_period=env.control_period))
    if cfg.collision_monitor:
        from dscrl.envs.collision_monitor import CollisionMonitor

        env = TransformedEnv(env, CollisionMonitor(margin=cfg.collision_monitor_margin,
                                                    steer=cfg.collision_monitor_steer))
    return env


def worker_env(cfg: Config, pool: MapPool, robots: int, seed: int, index: int):
    """Worker ``index``'s robot env for a multi-process collector (picklable with ``functools.partial``):
    ``robots`` robots on ``pool``, seeded ``seed + 1000 * index`` (worker 0 is the single-process env)."""
    return make_env(cfg, pool, robots, seed=seed + 1000 * index)


def make_follow_collector(cfg: Config, env, pool: MapPool, plans, actor, **options):
    """The plan-then-follow collector of ``cfg.collector`` over the training robots: ``plans`` (a
    planner, or :class:`~dscrl.collectors.RandomSubgoals`) gives the subgoals, ``actor`` follows
    them; the rewards and budgets are ``cfg``'s. ``single`` collects in this process on ``env``;
    the others start ``cfg.num_workers`` workers, each with its share of the robots on ``pool``."""
    import functools

    from dscrl.collectors import PlanFollowCollector, make_plan_follow_collector

    options.update(frames_per_batch=cfg.frames_per_batch, subgoal_budget=cfg.subgoal_budget,
                   collision_penalty=cfg.collision_penalty, stuck_penalty=cfg.stuck_penalty,
                   proximity_penalty=cfg.proximity_penalty, proximity_range=cfg.proximity_range,
                   step_penalty=cfg.step_penalty)
    if cfg.collector == "single":
        return PlanFollowCollector(env, plans, actor, **options)
    env_fn = functools.partial(worker_env, cfg, pool, cfg.num_envs // cfg.num_workers, cfg.seed)
    if cfg.collector == "ray" and cfg.ray_address:
        options["ray_init_config"] = {"address": cfg.ray_address}
    return make_plan_follow_collector(cfg.collector, env_fn, plans, actor, num_workers=cfg.num_workers,
                                      map_pool=pool, **options)


def run_weights(run_dir, cfg: Config, state: dict, unaligned: bool = False) -> tuple[dict, dict]:
    """``(planner, actor)`` state dicts of a run: its final checkpoint ``state``, or with
    ``unaligned`` the pair it started alignment from (``planner_phi.pt`` and its random-goal
    controller)."""
    if not unaligned:
        return state["planner"], state["actor"]
    run_dir = Path(run_dir)
    control = run_dir / "control_random_goals.pt"
    if not control.exists() and cfg.control_checkpoint:
        control = Path(cfg.control_checkpoint)
    for needed in (run_dir / "planner_phi.pt", control):
        if not needed.exists():
            raise FileNotFoundError(f"{needed} is missing (a run writes it before alignment)")
    return (load_file(run_dir / "planner_phi.pt", "planner weights"),
            state_dict_from(control, "actor", "controller weights"))


def held_out_pool(cfg: Config, task, maps: int, seed: int) -> MapPool:
    """``maps`` held-out maps of ``cfg.robot``'s layouts for ``task``, drawn with ``seed``.

    The last pool drawn is kept and handed out again for the same arguments: the evaluations of
    one task's pairs under each deployment run on the same maps, and share the pool's LiDAR table
    (built once per pool, :func:`dscrl.envs.turtlebot.lidar_table_for`; about 80 ms a map on one core,
    on a thread per core, docs/envs.md)."""
    return _generated_pool(cfg.robot, _keep_free_key(task), int(maps), int(cfg.resolution), int(seed))


#: A run's held-out maps are drawn with its seed plus this (map i depends only on (seed, i), so they
#: share no map with its training maps, drawn with the seed itself).
HELD_OUT_SEED_OFFSET = 10_000


def training_pools(cfg: Config, task) -> tuple[MapPool, MapPool]:
    """A run's training maps (``cfg.num_maps``, drawn with ``cfg.seed``) and held-out maps
    (``cfg.eval_maps``, drawn with ``cfg.seed`` + :data:`HELD_OUT_SEED_OFFSET`) of ``cfg.robot``'s layouts for ``task``.

    The last pair drawn is kept and handed out again for the same arguments. Why: Table III trains a
    run in chunks in one process (:func:`dscrl.reproduce.train_until_converged`), and drawing the maps
    and building their LiDAR tables again took about 100 s of each 170 s chunk (1,024 + 200 maps, two
    such runs on 2 cores). The maps depend only on these arguments and nothing writes to them, so a
    kept pair is the pair a fresh draw would give."""
    return _training_pools(cfg.robot, _keep_free_key(task), int(cfg.num_maps), int(cfg.eval_maps),
                           int(cfg.resolution), int(cfg.seed))


def _keep_free_key(task) -> tuple:
    """``task.keep_free`` as nested tuples of floats: a cache key for the pools drawn for it."""
    return tuple((tuple(float(c) for c in centre), float(radius)) for centre, radius in task.keep_free)


def _draw_pool(robot: str, keep_free: tuple, maps: int, resolution: int, seed: int) -> MapPool:
    return MapPool.generate(LayoutGenerator.from_preset(robot, keep_free=list(keep_free)),
                            num_maps=maps, resolution=resolution, seed=seed)


@functools.lru_cache(maxsize=1)
def _training_pools(robot: str, keep_free: tuple, maps: int, eval_maps: int, resolution: int,
                    seed: int) -> tuple[MapPool, MapPool]:
    return (_draw_pool(robot, keep_free, maps, resolution, seed),
            _draw_pool(robot, keep_free, eval_maps, resolution, seed + HELD_OUT_SEED_OFFSET))


def forget_held_out_pools() -> None:
    """Drops the pools :func:`held_out_pool` and :func:`training_pools` keep (with their LiDAR tables,
    gigabytes for 1,000 maps at 224 pixels) once no evaluation or training of their task is left to run."""
    _generated_pool.cache_clear()
    _training_pools.cache_clear()


_generated_pool = functools.lru_cache(maxsize=1)(_draw_pool)  # held_out_pool's: the last pool drawn


def held_out_pair(cfg: Config, planner_weights: dict, actor_weights: dict, episodes: int, seed: int,
                  pool: MapPool | None = None):
    """``(task, env, planner, actor)`` for evaluating a pair: ``episodes`` robots on the held-out
    maps of ``seed`` (one map each, or ``pool``'s), and the given weights (:func:`run_weights`, or
    a shipped pair's)."""
    task = make_task(cfg.task, preset=cfg.robot, horizon=cfg.horizon or None)
    pool = pool if pool is not None else held_out_pool(cfg, task, episodes, seed)
    env = make_env(cfg, pool, episodes, seed=seed)
    actor, _ = make_controller(cfg, env)
    planner = load_planner(cfg, task, planner_weights)
    try:
        actor.load_state_dict(actor_weights)
    except RuntimeError as wrong:
        raise CheckpointError(f"the controller weights do not fit this run's controller: "
                              f"{str(wrong).splitlines()[0]}") from None
    device = resolve_device(cfg.device) if cfg.robot == "turtlebot3" else "cpu"  # where the env steps
    return task, env, planner.to(device), actor.to(device)


def evaluate_held_out(cfg: Config, planner_weights: dict, actor_weights: dict, episodes: int, seed: int,
                      trajectories: int = 0, progress: bool = True, pool: MapPool | None = None, on_step=None):
    """SR, TtR and robustness (``dscrl.eval.summarize``) of a pair on ``episodes`` held-out maps of
    ``seed`` (or ``pool``'s maps), deployed as ``cfg`` says (``on_step``: :func:`dscrl.eval.run_episodes`'s).
    Returns ``(result, records, paths, task, env)``."""
    from dscrl.eval import SEGMENT_POINTS, run_episodes, summarize
    from dscrl.planner import plan_score
    from dscrl.planner.select import segment_clearance
    from dscrl.planner.deployment import deployed_planner

    task, env, planner, actor = held_out_pair(cfg, planner_weights, actor_weights, episodes, seed, pool)
    records, paths = run_episodes(env, deployed_planner(cfg, planner, task, seed), actor, cfg.subgoal_budget,
                                  plan_score(task), trajectories=trajectories, progress=progress,
                                  sample_actions=cfg.control_actions == "sample", seed=seed, on_step=on_step)
    field = SignedDistanceField.from_field(records["map", "sdf"], records["map", "extent"])
    records["segment_clearance"] = segment_clearance(task, records["plan"], field, SEGMENT_POINTS)
    return summarize(records, env.control_period), records, paths, task, env


def reward_h_scale(cfg: Config, task) -> float:
    """r_h's worst case, ``subgoal_budget x (T + 1)`` steps: the planner loss reads r_h divided by it,
    in [-1, 0], so the policy-gradient term stays on the scale of lambda * phi (metres) whatever
    the horizon and budget."""
    return float(cfg.subgoal_budget * (task.horizon + 1))


def set_threads(threads: int) -> int:
    """Torch's CPU threads for a run: ``threads``, or with 0 the cores free now, between 1 and 2:
    the cores this process may use less the threads other processes are running
    (:func:`free_cores`). Why not torch's default (every core): on a shared machine more
    threads than free cores slow small-tensor work many times over (measured: the quick start's
    phi pre-training at 2 threads beside two busy processes on 2 cores ran 4 s per step)."""
    threads = threads or min(2, max(1, free_cores()))
    torch.set_num_threads(threads)
    return threads


def free_cores() -> int:
    """Cores this process may use, less the threads other processes are running now, at least 0.

    Now: the fewest runnable tasks other than this one in 5 reads of ``/proc/loadavg`` over
    0.2 s (busy processes are runnable in every read; a command that has just ended is in none).
    Why not the 1-minute load average alone: it still counts work that ended a minute ago (the
    ``pip install`` before ``dscrl quickstart`` held it near 1 on a quiet 2-core machine, and the
    run took one thread). Where ``/proc/loadavg`` is missing, the 1-minute load average (rounded)."""
    import os

    from dscrl.envs.lidar import usable_cores

    available = usable_cores()
    busy = runnable_elsewhere()
    if busy is None:
        try:
            busy = round(os.getloadavg()[0])
        except (AttributeError, OSError):  # no load average on this platform
            busy = 0
    return max(0, available - busy)


def runnable_elsewhere(reads: int = 5, interval_s: float = 0.05, path: str = "/proc/loadavg") -> int | None:
    """The fewest runnable tasks (threads) besides the caller over ``reads`` reads of ``path``
    (its fourth field, ``running/total``, counts the reader), or None where it cannot be read."""
    import time

    counts = []
    for read in range(reads):
        try:
            with open(path) as handle:
                running = int(handle.read().split()[3].split("/")[0])
        except (OSError, ValueError, IndexError):
            return None
        counts.append(max(0, running - 1))
        if read + 1 < reads:
            time.sleep(interval_s)
    return min(counts)
