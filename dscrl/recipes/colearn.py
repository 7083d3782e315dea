"""Co-learning of the planning and control policies (paper section 4-C), one file, top to bottom.

Read it as the paper's pipeline:

1. build the task phi (``dscrl.tasks``), a pool of training maps and a held-out pool,
   the batched robot env, the planning policy and the goal-conditioned control policy;
2. ``--mode two-stage``: pre-train the planner on phi alone and the controller on random goals
   (this pair is the paper's *unaligned* baseline, evaluated before alignment);
   ``--mode colearn``: start both from scratch; ``--mode unaligned``: stop after the pre-training;
3. align, alternating: the control policy with PPO (torchrl ``ClipPPOLoss`` + ``GAE``) on goals
   drawn from the frozen planner, then the planner with the chosen planner loss
   (``--loss stl|rs|rm``: eq. 4, eq. 5 or the reward machine) against the frozen controller;
4. evaluate success rate and time to reach on held-out maps, write the table and the plots.

Every iteration logs through a torchrl logger (CSV by default) and writes a checkpoint with both
policies, the loss (PID state included), the optimisers and the counters; ``--resume`` continues
from it. Run ``python -m dscrl.recipes.colearn --help`` (or ``dscrl train --help``).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time
from dataclasses import dataclass
from pathlib import Path

import torch
from tensordict import TensorDict
from torchrl.objectives import ClipPPOLoss
from torchrl.objectives.value import GAE
from torchrl.record.loggers import get_logger
from tqdm.auto import tqdm

from dscrl.collectors import PlanFollowCollector, RandomSubgoals
from dscrl.collectors.plan_follow import encode_pool_maps
from dscrl.eval import format_table, run_episodes, samples_to_converge, success_flags, summarize
from dscrl.losses import ESTIMATORS, PIDLagrangian, planner_step, RewardMachineLoss, RewardShapingLoss, STLConstrainedPGLoss
from dscrl.maps import LayoutGenerator, MapPool
from dscrl.planner import (BestOfNPlans, MapEncoder, PlanningPolicy, RefinedPlans, WidePassagePlans,
                           exact_phi_score, make_control_modules, plan_score)
from dscrl.planner.phi_training import phi_hinge_step
from dscrl.plots import episode_panels, plot_training_curves, read_scalar, save_episodes
from dscrl.tasks import TASK_NAMES, make_task

PLANNER_LOSSES = {"stl": STLConstrainedPGLoss, "rs": RewardShapingLoss, "rm": RewardMachineLoss}


# ----------------------------------------------------------------------------- config
@dataclass
class Config:
    task: str = "sequence"  # one of dscrl.tasks.TASK_NAMES
    robot: str = "turtlebot3"  # turtlebot3 | doggo
    mode: str = "two-stage"  # two-stage | colearn | unaligned
    loss: str = "stl"  # stl | rs | rm: the planner loss, and nothing else changes
    seed: int = 0
    out_dir: str = "outputs/dscrl"
    resume: bool = False
    logger: str = "csv"  # csv | tensorboard
    device: str = "cpu"
    # maps and task
    num_maps: int = 256
    eval_maps: int = 1000
    resolution: int = 224
    horizon: int = 0  # 0: the task's default
    delta_g: float = 0.2
    planner_layers: int = 2  # decoder layers per pass (1 plans x1.7 faster and met 99% phi on all five tasks)
    planner_max_queries: int = 12  # learned step queries at most (6: half the decoder's tokens at T = 60)
    planner_d_model: int = 64  # decoder width ...
    planner_dim_feedforward: int = 128  # ... and its feed-forward width
    planner_hypotheses: int = 1  # > 1: K plans per start, the one with the highest exact phi kept ...
    planner_hypothesis_split: str = "heads"  # ... parting at the last head (one decoder pass) or at the queries
    plan_clearance: float = 0.015  # metres beyond the robot radius every deterministic subgoal keeps (< 0: off)
    plan_segments: int = 3  # ... and this many points inside every segment (1: the midpoint; 0: subgoals only)
    plan_preferred_clearance: float = 0.1  # the wider margin kept where the map allows it (<= plan_clearance: off)
    plan_candidates: int = 1  # > 1: deploy the most robust of this many plans (BestOfNPlans): in evaluation,
                              # and in alignment's control phase with --align-on-deployed-plans ...
    plan_candidate_segments: int = 8  # ... scored by min(exact phi, clearance at this many points per segment)
    plan_refine_steps: int = 0  # > 0: deployed plans with exact phi below 3 cm get this many Adam steps on phi (RefinedPlans) ...
    plan_refine_segments: int = 0  # ... on min(phi, clearance at this many points inside every segment) when > 0
    plan_min_room: float = 0.02  # > 0: a deployed plan passing closer than this (metres beyond the robot radius) is
                                 # replanned with that passage closed (WidePassagePlans; 0: off) ...
    plan_replan_rounds: int = 2  # ... for up to this many rounds
    # envs
    num_envs: int = 256
    goal_radius: float = 0.0  # a subgoal counts as reached within this distance (metres; 0: the env's, 0.1 TurtleBot3)
    subgoal_budget: int = 40
    collision_penalty: float = 0.0  # charged on a collision (eq. 10 alone: 0); Table I's controller used 0.5
    stuck_penalty: float = 0.0  # charged when a subgoal's budget runs out
    step_penalty: float = 0.0  # charged on every step: pays the controller for time, as r_h = -(steps) pays the planner
    proximity_penalty: float = 0.0  # charged per step, scaled by how far the robot is into ...
    proximity_range: float = 0.05  # ... this band (metres beyond its radius) around obstacles
    forward_only: bool = False  # TurtleBot3: forward speed in [0, max] (Nav2's min_vel_x: 0); off: it may reverse
    collision_monitor: bool = False  # TurtleBot3: a LiDAR safety filter cuts the forward speed that would bring ...
    collision_monitor_margin: float = 0.02  # ... a hit point within the robot radius + this (metres)
    collision_monitor_steer: bool = False  # ... and may turn the command too: the admissible one closest to the policy's
    # control policy inputs beyond the paper's (observation, current subgoal)
    control_lookahead: bool = False  # the controller also sees the subgoal after the current one
    control_near_range: float = 0.0  # > 0: a LiDAR proximity feature over this many metres (NearRangeLidar)
    control_subgoal_time: bool = False  # the controller also sees the share of the subgoal's step budget spent
    # pre-training (two-stage / unaligned)
    planner_pretrain_steps: int = 600
    planner_pretrain_batch: int = 256
    control_pretrain_frames: int = 1_500_000
    random_goal_clearance: float = 0.0  # metres of SDF the random-walk goals of control pre-training keep
                                        # (0: what deployed subgoals keep, robot radius + plan_clearance)
    control_checkpoint: str = ""  # reuse a random-goal controller (it does not depend on the task)
    planner_checkpoint: str = ""  # start from a phi-only planner (examples/train_planner_stl.py's planner_best.pt)
    # alignment
    iterations: int = 10
    control_batches: int = 4  # PPO batches per control phase (0: align the planner alone, controller frozen)
    planner_updates: int = 2  # planner updates per planner phase (0: train the controller alone, planner frozen)
    planner_batch: int = 256  # plans per planner update
    planner_group_size: int = 0  # > 1: each planner update samples planner_batch / this many (map, start)s with
                                 # this many plans each, one deterministic-control episode per plan, and weighs
                                 # r_h against the others' mean for the same start (baseline="group"); 0: the
                                 # control phase's collector records, batch-mean baseline
    align_on_deployed_plans: bool = False  # the control phase follows the planner's deterministic (deployed) plans
    planner_estimator: str = "score"  # score | pathwise: eq. 4's score-function term, or the gradient of r_h ~ c - a *
                                      # length(tau) fitted on each batch's successful plans (PlannerLoss estimator=)
    align_projected_samples: bool = False  # sampled plans are followed as deployment would make them (projected
                                           # to the plan clearance); log P(tau) stays the sample's (project_samples)
    frames_per_batch: int = 256 * 64
    # PPO
    ppo_epochs: int = 4
    minibatch_size: int = 4096
    lr_control: float = 3e-4
    gamma: float = 0.99
    gae_lambda: float = 0.95
    clip_epsilon: float = 0.2
    entropy_coeff: float = 1e-3
    # planner
    lr_planner: float = 3e-3  # phi-only pre-training
    lr_align: float = 1e-4  # planner during alignment
    semantics: str = "sound"
    temperature: float = 100.0  # sound semantics sit ~log(n)/T below exact: 0.02-0.04 m here
    pid_kp: float = 1.0
    pid_ki: float = 0.1
    pid_kd: float = 0.0
    lambda_init: float = 1.0
    phi_margin: float = 0.03  # phi-only pre-training pushes every plan to phi >= this (metres)
    # evaluation
    control_actions: str = "mean"  # mean | sample: the controller's deterministic action, or a draw from its
                                   # distribution (unsticks a robot the collision monitor holds; evaluation only)
    eval_episodes: int = 1000
    plot_episodes: int = 8


# Values of options added after a checkpoint was written: what those runs used.
_OPTIONS_BEFORE_THEY_EXISTED = {"control_lookahead": False, "control_near_range": 0.0,
                                "plan_segments": 0, "plan_preferred_clearance": 0.0, "plan_candidates": 1,
                                "collision_monitor": False, "forward_only": False,
                                "plan_refine_steps": 0, "plan_refine_segments": 0,
                                "control_subgoal_time": False, "control_actions": "mean",
                                "plan_min_room": 0.0, "plan_replan_rounds": 2,
                                "collision_monitor_steer": False, "planner_group_size": 0,
                                "step_penalty": 0.0, "align_projected_samples": False,
                                "planner_estimator": "score"}


# How the command line reads each option (examples/continue_alignment.py reads them the same way).
CONFIG_TYPES = {"int": int, "float": float, "str": str}
CONFIG_CHOICES = {"task": TASK_NAMES, "robot": ("turtlebot3", "doggo"), "mode": ("two-stage", "colearn", "unaligned"),
                  "loss": tuple(PLANNER_LOSSES), "logger": ("csv", "tensorboard"), "control_actions": ("mean", "sample"),
                  "semantics": ("sound", "logsumexp", "exact"), "planner_estimator": ESTIMATORS,
                  "planner_hypothesis_split": ("heads", "queries")}


def config_from_checkpoint(state: dict) -> Config:
    """The :class:`Config` a checkpoint was trained with (options it predates get the values it used)."""
    return Config(**{**_OPTIONS_BEFORE_THEY_EXISTED, **state["config"]})


def parse_config(argv=None) -> Config:
    parser = argparse.ArgumentParser(
        prog="dscrl train",
        description="Train a planning policy and a goal-conditioned control policy together "
        "(section 4-C of the paper), then evaluate SR and TtR on held-out maps.",
    )
    for field in dataclasses.fields(Config):
        flag = "--" + field.name.replace("_", "-")
        if field.type == "bool":
            parser.add_argument(flag, action="store_true", help=f"(default: {field.default})")
        else:
            parser.add_argument(flag, type=CONFIG_TYPES[field.type], default=field.default,
                                choices=CONFIG_CHOICES.get(field.name), help=f"(default: {field.default})")
    return Config(**vars(parser.parse_args(argv)))


# ----------------------------------------------------------------------------- the parts
def make_planner(cfg: Config, task, architecture: dict | None = None) -> PlanningPolicy:
    """The planning policy of eq. 6 for ``task``, on the cached pre-trained frozen encoder, with
    ``cfg.planner_layers`` decoder layers per pass of ``cfg.planner_d_model`` features,
    ``cfg.planner_max_queries`` step queries at most, and ``cfg.planner_hypotheses`` plans per start
    (more than one: the one with the highest exact phi is kept, :func:`~dscrl.planner.exact_phi_score`),
    or the decoder ``architecture`` (:meth:`PlanningPolicy.architecture` of saved weights); its
    deterministic plans keep ``robot radius + cfg.plan_clearance`` of SDF at every subgoal and
    ``cfg.plan_segments`` points inside every segment, and ``robot radius +
    cfg.plan_preferred_clearance`` where the map allows it."""
    clearance = task.robot_radius + cfg.plan_clearance if cfg.plan_clearance >= 0 else None
    preferred = (task.robot_radius + cfg.plan_preferred_clearance
                 if clearance is not None and cfg.plan_preferred_clearance > cfg.plan_clearance else None)
    decoder = {"num_layers": cfg.planner_layers, "max_queries": cfg.planner_max_queries, "d_model": cfg.planner_d_model,
               "dim_feedforward": cfg.planner_dim_feedforward, "hypotheses": cfg.planner_hypotheses,
               "hypothesis_split": cfg.planner_hypothesis_split, **(architecture or {})}
    if decoder["hypotheses"] > 1:
        decoder["hypothesis_score"] = exact_phi_score(task)
    return PlanningPolicy(horizon=task.horizon, delta_g=cfg.delta_g, encoder=MapEncoder.pretrained(),
                          init_scale=0.1, min_clearance=clearance, clear_segments=cfg.plan_segments,
                          preferred_clearance=preferred, **decoder)


def load_planner(cfg: Config, task, state_dict: dict) -> PlanningPolicy:
    """:func:`make_planner` for ``cfg``'s deployment options and the decoder of ``state_dict``
    (whatever its sizes, layers and hypotheses), with those weights loaded."""
    planner = make_planner(cfg, task, PlanningPolicy.architecture(state_dict))
    planner.load_state_dict(state_dict)
    return planner


def deployed_planner(cfg: Config, planner: PlanningPolicy, task, seed: int = 0):
    """What is deployed: the planner itself, or with ``cfg.plan_candidates > 1`` the best of that
    many of its plans by :func:`~dscrl.planner.plan_score` (a kept plan with a positive score
    satisfies phi: a verified plan); with ``cfg.plan_refine_steps > 0`` the plans that fall short of
    phi's margin are then refined by gradient ascent on phi (:class:`~dscrl.planner.RefinedPlans`);
    with ``cfg.plan_min_room > 0`` a plan that passes closer than that to an obstacle is planned
    again with the passage closed (:class:`~dscrl.planner.WidePassagePlans`)."""
    deployed = planner
    if cfg.plan_candidates > 1:
        deployed = BestOfNPlans(planner, plan_score(task, cfg.plan_candidate_segments), cfg.plan_candidates,
                                generator=torch.Generator().manual_seed(seed))
    if cfg.plan_refine_steps > 0:
        deployed = RefinedPlans(deployed, task, steps=cfg.plan_refine_steps, margin=cfg.phi_margin,
                                segment_points=cfg.plan_refine_segments)
    if cfg.plan_min_room > 0:
        deployed = WidePassagePlans(deployed, task, min_room=cfg.plan_min_room, rounds=cfg.plan_replan_rounds)
    return deployed


def make_controller(cfg: Config, env):
    """The goal-conditioned actor and critic (section 4-B) for ``env``, with the inputs ``cfg`` asks for."""
    return make_control_modules(env.observation_spec["observation"].shape[-1], env.action_spec,
                                next_goal_key="next_goal_obs" if cfg.control_lookahead else None,
                                time_key="subgoal_time" if cfg.control_subgoal_time else None,
                                lidar=env.lidar_block, near_range=cfg.control_near_range)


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
    env = Env(num_envs=num_envs, map_pool=pool, terminate_on_goal=False, max_episode_steps=None,
              include_map=False, seed=seed, device=cfg.device, start_groups=start_groups, **options)
    if cfg.collision_monitor:
        from torchrl.envs import TransformedEnv

        from dscrl.envs.collision_monitor import CollisionMonitor

        env = TransformedEnv(env, CollisionMonitor(margin=cfg.collision_monitor_margin,
                                                    steer=cfg.collision_monitor_steer))
    return env


def held_out_pair(run_dir, cfg: Config, state: dict, episodes: int, seed: int, unaligned: bool = False):
    """``(task, env, planner, actor)`` for evaluating a run: ``episodes`` robots, one per held-out
    map of ``seed``, and the run's weights: its final checkpoint ``state``, or with ``unaligned``
    the pair it started alignment from (``planner_phi.pt`` and its random-goal controller)."""
    run_dir = Path(run_dir)
    task = make_task(cfg.task, preset=cfg.robot, horizon=cfg.horizon or None)
    pool = MapPool.generate(LayoutGenerator.from_preset(cfg.robot, keep_free=task.keep_free),
                            num_maps=episodes, resolution=cfg.resolution, seed=seed)
    env = make_env(cfg, pool, episodes, seed=seed)
    actor, _ = make_controller(cfg, env)
    if unaligned:
        control = Path(cfg.control_checkpoint) if cfg.control_checkpoint else run_dir / "control_random_goals.pt"
        for needed in (run_dir / "planner_phi.pt", control):
            if not needed.exists():
                raise FileNotFoundError(f"{needed} is missing (a run writes it before alignment)")
        planner = load_planner(cfg, task, torch.load(run_dir / "planner_phi.pt", weights_only=False))
        actor.load_state_dict(torch.load(control, weights_only=False)["actor"])
    else:
        planner = load_planner(cfg, task, state["planner"])
        actor.load_state_dict(state["actor"])
    return task, env, planner, actor


def reward_h_scale(cfg: Config, task) -> float:
    """r_h's worst case, ``subgoal_budget x (T + 1)`` steps: the planner loss reads r_h divided by it,
    in [-1, 0], so the policy-gradient term stays on the scale of lambda * phi (metres) whatever
    the horizon and budget."""
    return float(cfg.subgoal_budget * (task.horizon + 1))


def ppo_update(batch: TensorDict, ppo: ClipPPOLoss, gae: GAE, optimizer, cfg: Config) -> dict:
    """One PPO phase on a control batch: GAE, then epochs of clipped-surrogate minibatch steps."""
    with torch.no_grad():
        gae(batch)
    flat = batch.reshape(-1)
    stats = []
    for _ in range(cfg.ppo_epochs):
        for index in torch.randperm(flat.numel()).split(cfg.minibatch_size):
            out = ppo(flat[index])
            loss = out["loss_objective"] + out["loss_critic"] + out["loss_entropy"]
            optimizer.zero_grad()
            loss.backward()
            torch.nn.utils.clip_grad_norm_(ppo.parameters(), 1.0)
            optimizer.step()
            stats.append(out.select("loss_objective", "loss_critic", "loss_entropy").detach())
    stats = torch.stack(stats).mean()
    return {key: value.item() for key, value in stats.items()}


# ----------------------------------------------------------------------------- the recipe
def main(cfg: Config) -> dict:
    grouped = cfg.planner_group_size > 1
    if cfg.planner_group_size < 0 or cfg.planner_group_size == 1 or (grouped and cfg.planner_batch % cfg.planner_group_size):
        raise ValueError(f"planner_group_size must be 0 (off) or an integer > 1 dividing planner_batch="
                         f"{cfg.planner_batch}, got {cfg.planner_group_size}")
    if cfg.control_batches < 0 or cfg.planner_updates < 0 or cfg.control_batches + cfg.planner_updates == 0:
        raise ValueError(f"control_batches and planner_updates must be >= 0 and not both 0 (an iteration that trains "
                         f"nothing), got {cfg.control_batches} and {cfg.planner_updates}")
    if cfg.align_projected_samples and cfg.plan_clearance < 0:
        raise ValueError(f"align_projected_samples follows samples through the deployed plan's clearance projection, "
                         f"which plan_clearance={cfg.plan_clearance} (< 0) turns off")
    out_dir = Path(cfg.out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    torch.manual_seed(cfg.seed)
    generator = torch.Generator().manual_seed(cfg.seed)
    start_time = time.time()

    task = make_task(cfg.task, preset=cfg.robot, horizon=cfg.horizon or None)
    layouts = LayoutGenerator.from_preset(cfg.robot, keep_free=task.keep_free)
    train_pool = MapPool.generate(layouts, num_maps=cfg.num_maps, resolution=cfg.resolution, seed=cfg.seed)
    eval_pool = MapPool.generate(layouts, num_maps=cfg.eval_maps, resolution=cfg.resolution, seed=10_000 + cfg.seed)
    clearance = task.robot_radius + 0.02

    robustness_fn = plan_score(task)  # exact phi(tau), written to every plan record

    env = make_env(cfg, train_pool, cfg.num_envs, seed=cfg.seed)
    decoder = phi_trained = None
    if cfg.planner_checkpoint:
        # the phi-trained planner brings its own decoder; the run's config records its sizes and K
        phi_trained = torch.load(cfg.planner_checkpoint, weights_only=False)
        decoder = PlanningPolicy.architecture(phi_trained)
        recorded = {"planner_layers": decoder["num_layers"], "planner_hypotheses": decoder["hypotheses"],
                    "planner_d_model": decoder["d_model"], "planner_dim_feedforward": decoder["dim_feedforward"],
                    "planner_hypothesis_split": decoder["hypothesis_split"] if decoder["hypotheses"] > 1
                    else cfg.planner_hypothesis_split}
        if any(getattr(cfg, key) != value for key, value in recorded.items()):
            print(f"the planner's decoder is {cfg.planner_checkpoint}'s: {decoder}")
        cfg = dataclasses.replace(cfg, **recorded)
    planner = make_planner(cfg, task, decoder)
    actor, critic = make_controller(cfg, env)

    ppo = ClipPPOLoss(actor, critic, clip_epsilon=cfg.clip_epsilon, entropy_coeff=cfg.entropy_coeff,
                      normalize_advantage=True)
    gae = GAE(gamma=cfg.gamma, lmbda=cfg.gae_lambda, value_network=critic, average_gae=False)
    control_optim = torch.optim.Adam(ppo.parameters(), lr=cfg.lr_control)
    lagrangian = PIDLagrangian(kp=cfg.pid_kp, ki=cfg.pid_ki, kd=cfg.pid_kd, initial_value=cfg.lambda_init)
    planner_loss = PLANNER_LOSSES[cfg.loss](planner, task, lagrangian=lagrangian, semantics=cfg.semantics,
                                            temperature=cfg.temperature, baseline="group" if grouped else "mean",
                                            estimator=cfg.planner_estimator)
    planner_optim = torch.optim.Adam(planner.decoder_parameters(), lr=cfg.lr_planner)

    logger = get_logger(cfg.logger, logger_name=str(out_dir), experiment_name="logs")
    log_dir = out_dir / "logs"
    checkpoint_path = out_dir / "checkpoint.pt"
    counters = {"iteration": 0, "frames": 0, "stage": "pretrain"}
    resumed = None
    results: dict = {}

    def save_checkpoint():
        torch.save({
            "config": dataclasses.asdict(cfg), "counters": counters, "results": results,
            "planner": planner.state_dict(), "actor": actor.state_dict(), "critic": critic.state_dict(),
            "planner_loss": planner_loss.state_dict(), "planner_optim": planner_optim.state_dict(),
            "control_optim": control_optim.state_dict(), "generator": generator.get_state(),
            "torch_rng": torch.get_rng_state(),
        }, checkpoint_path)

    if cfg.resume and checkpoint_path.exists():
        state = torch.load(checkpoint_path, weights_only=False)
        planner.load_state_dict(state["planner"])
        actor.load_state_dict(state["actor"])
        critic.load_state_dict(state["critic"])
        planner_loss.load_state_dict(state["planner_loss"])
        planner_optim.load_state_dict(state["planner_optim"])
        control_optim.load_state_dict(state["control_optim"])
        generator.set_state(state["generator"])
        torch.set_rng_state(state["torch_rng"])
        counters.update(state["counters"])
        results.update(state["results"])
        if counters["stage"] == "done" and counters["iteration"] < cfg.iterations:
            counters["stage"] = "align"  # a finished run resumed with more iterations trains on
        resumed = {"iteration": counters["iteration"], "stage": counters["stage"],
                   "lagrangian": {k: v.tolist() for k, v in planner_loss.lagrangian.state_dict().items()}}
        print(f"resumed from {checkpoint_path} at iteration {counters['iteration']} ({counters['stage']})")

    def evaluate_pair(label: str) -> dict:
        eval_env = make_env(cfg, eval_pool, cfg.eval_episodes, seed=10_000 + cfg.seed)
        records, paths = run_episodes(eval_env, deployed_planner(cfg, planner, task, cfg.seed), actor,
                                      cfg.subgoal_budget, robustness_fn,
                                      trajectories=cfg.plot_episodes, progress=True,
                                      sample_actions=cfg.control_actions == "sample", seed=10_000 + cfg.seed)
        summary = summarize(records, eval_env.control_period)
        save_episodes(out_dir / f"episodes_{label}.png", episode_panels(records, paths, task.regions, cfg.plot_episodes),
                      suptitle=f"{cfg.task} ({label})")
        return summary.as_dict()

    # ---- stage 1: pre-training (the unaligned pair) --------------------------------------
    if cfg.mode in ("two-stage", "unaligned") and counters["stage"] == "pretrain":
        embeddings = encode_pool_maps(planner, train_pool.mask)
        if phi_trained is not None:
            planner.load_state_dict(phi_trained)
        starts_per_map = 8
        for step in tqdm(range(0 if cfg.planner_checkpoint else cfg.planner_pretrain_steps), desc="planner on phi"):
            maps = torch.randint(len(train_pool), (max(1, cfg.planner_pretrain_batch // starts_per_map),), generator=generator)
            x0 = torch.as_tensor(train_pool.sample_free_points(maps.repeat_interleave(starts_per_map), clearance, generator),
                                 dtype=torch.float32)
            _, rho = phi_hinge_step(planner, planner_optim, task, train_pool, embeddings, maps, x0,
                                    cfg.temperature, cfg.phi_margin)
            if step % 50 == 0:
                logger.log_scalar("pretrain/planner_satisfaction", (rho > 0).float().mean().item(), step=step)
        torch.save(planner.state_dict(), out_dir / "planner_phi.pt")
        if cfg.control_checkpoint:
            state = torch.load(cfg.control_checkpoint, weights_only=False)
            actor.load_state_dict(state["actor"])
            critic.load_state_dict(state["critic"])
        else:
            # Random goals at the spacing of a plan: random walks of subgoals from each start.
            # Why as tight as the deployed plans: a controller trained on goals 4.5 cm clear of
            # obstacles (0.15 m) collided on 14% of deployed Sequence plans, one trained at 1.5 cm on 7%.
            goal_clearance = cfg.random_goal_clearance or task.robot_radius + max(cfg.plan_clearance, 0.0)
            collector = PlanFollowCollector(env, RandomSubgoals(task.horizon, cfg.delta_g, goal_clearance), actor,
                                            frames_per_batch=cfg.frames_per_batch,
                                            total_frames=cfg.control_pretrain_frames, subgoal_budget=cfg.subgoal_budget,
                                            collision_penalty=cfg.collision_penalty, stuck_penalty=cfg.stuck_penalty,
                                            proximity_penalty=cfg.proximity_penalty,
                                            proximity_range=cfg.proximity_range, step_penalty=cfg.step_penalty)
            for batch, records in tqdm(collector, desc="control on random goals",
                                       total=cfg.control_pretrain_frames // cfg.frames_per_batch):
                stats = ppo_update(batch, ppo, gae, control_optim, cfg)
                counters["frames"] += batch.numel()
                logger.log_scalar("pretrain/control_loss_objective", stats["loss_objective"], step=counters["frames"])
                if records is not None:
                    logger.log_scalar("pretrain/control_follow_rate", records["success"].float().mean().item(),
                                      step=counters["frames"])
            collector.shutdown()
            torch.save({"actor": actor.state_dict(), "critic": critic.state_dict()}, out_dir / "control_random_goals.pt")
        results["unaligned"] = evaluate_pair("unaligned")
        counters["stage"] = "align"
        save_checkpoint()
    elif counters["stage"] == "pretrain":
        counters["stage"] = "align"

    # ---- stage 2: alignment -------------------------------------------------------------
    if cfg.mode != "unaligned" and counters["stage"] == "align":
        if cfg.mode == "two-stage":  # fine-tuning a pre-trained planner: smaller steps
            for group in planner_optim.param_groups:
                group["lr"] = cfg.lr_align
        planner.project_samples = cfg.align_projected_samples
        # the deployed planner: best-of-N plans (cfg.plan_candidates) in the control phase on deployed
        # plans, the planner's own samples in the planner phase (BestOfNPlans passes them through)
        collector = PlanFollowCollector(env, deployed_planner(cfg, planner, task, cfg.seed), actor,
                                        frames_per_batch=cfg.frames_per_batch,
                                        subgoal_budget=cfg.subgoal_budget, robustness_fn=robustness_fn,
                                        collision_penalty=cfg.collision_penalty, stuck_penalty=cfg.stuck_penalty,
                                        proximity_penalty=cfg.proximity_penalty, proximity_range=cfg.proximity_range,
                                        step_penalty=cfg.step_penalty)
        batches = iter(collector)
        # with groups, the planner phase's own robots: planner_group_size in a row share a map and start
        group_env = make_env(cfg, train_pool, cfg.planner_batch, seed=cfg.seed + 1,
                             start_groups=cfg.planner_group_size) if grouped else None
        reward_scale = reward_h_scale(cfg, task)
        progress = tqdm(range(counters["iteration"], cfg.iterations), desc=f"aligning ({cfg.loss})")
        for iteration in progress:
            # control phase: the planner is frozen, PPO on goals drawn from its plans
            planner.eval()
            collector.transform.deployed_plans = cfg.align_on_deployed_plans
            plan_stats, control_stats = [], None
            for _ in range(cfg.control_batches):  # 0: the controller stays frozen (planner-only alignment)
                control, records = next(batches)
                counters["frames"] += control.numel()
                control_stats = ppo_update(control, ppo, gae, control_optim, cfg)
                if records is not None:
                    plan_stats.append(records.select("success", "robustness", "reward_h"))
            # planner phase: the controller is frozen, the planner loss on the plans it follows
            planner.train()
            collector.transform.deployed_plans = False  # policy gradients need sampled plans
            loss_stats = {}  # planner_updates=0: a control-only iteration, the planner stays frozen
            for _ in range(cfg.planner_updates):
                if grouped:  # one episode per sampled plan, planner_group_size plans per (map, start)
                    records, _ = run_episodes(group_env, planner, actor, cfg.subgoal_budget, robustness_fn,
                                              sample_plans=True)
                    records["plan_group"] = records["env_index"] // cfg.planner_group_size
                    counters["frames"] += int(records["steps"].sum())
                else:
                    pending = []
                    while sum(r.batch_size[0] for r in pending) < cfg.planner_batch:
                        control, records = next(batches)
                        counters["frames"] += control.numel()
                        if records is not None and records["plan_sampled"].any():
                            pending.append(records[records["plan_sampled"]])
                    records = torch.cat(pending, 0)
                plan_stats.append(records.select("success", "robustness", "reward_h"))
                records["reward_h"] = records["reward_h"] / reward_scale
                loss_stats = {k: float(v.mean()) for k, v in planner_step(planner_loss, planner_optim, records, max_grad_norm=1.0).items()}
            frames = counters["frames"]
            success = float("nan")  # a control-only iteration may end no episode
            # a control-only iteration's episodes follow deployed plans with sampled actions: logged apart, so
            # that train/success_rate (the score samples_to_converge reads) keeps one meaning along the run
            prefix = "train/" if cfg.planner_updates else "train/control_"
            if plan_stats:
                seen = torch.cat(plan_stats, 0)
                success = success_flags(seen)[2].float().mean().item()
                logger.log_scalar(f"{prefix}success_rate", success, step=frames)
                logger.log_scalar(f"{prefix}reward_h", seen["reward_h"].mean().item(), step=frames)
            for key in ("lambda", "robustness", "satisfaction", "violation", "reward_slope", "reward_r2"):
                if key in loss_stats:  # the reward model's fit: with planner_estimator="pathwise" only
                    logger.log_scalar(f"train/{key}", loss_stats[key], step=frames)
            if control_stats is not None:
                logger.log_scalar("train/ppo_loss_objective", control_stats["loss_objective"], step=frames)
            progress.set_postfix(sr=f"{success:.3f}", lam=f"{float(planner_loss.lagrangian()):.2f}", frames=frames)
            counters["iteration"] = iteration + 1
            save_checkpoint()
        collector.shutdown()
        results["aligned"] = evaluate_pair("aligned")
        counters["stage"] = "done"
        save_checkpoint()

    # ---- report -------------------------------------------------------------------------
    from dscrl.eval import EvalResult

    table = format_table({cfg.task: {k: EvalResult(**v) for k, v in results.items() if k in ("unaligned", "aligned")}})
    report = {"config": dataclasses.asdict(cfg), "results": results, "frames": counters["frames"],
              "iteration": counters["iteration"], "resumed": resumed, "wall_clock_s": time.time() - start_time}
    (out_dir / "results.json").write_text(json.dumps(report, indent=2, default=float))
    (out_dir / "table.md").write_text(table + "\n")
    if (log_dir / "scalars" / "train" / "success_rate.csv").exists():
        samples, scores = read_scalar(log_dir, "train/success_rate")
        report["samples_to_converge"] = samples_to_converge(samples, scores)
        bounds = {}
        if "unaligned" in results and "aligned" in results:
            low, high = results["unaligned"]["success_rate"], results["aligned"]["success_rate"]
            bounds = {"low": low, "high": high} if high != low else {}
        plot_training_curves({cfg.loss: log_dir}, "train/success_rate", out_dir / "training_curve.png", **bounds)
    (out_dir / "results.json").write_text(json.dumps(report, indent=2, default=float))
    print(table)
    print(f"frames: {counters['frames']:,}  wall clock: {report['wall_clock_s']:.0f} s  outputs: {out_dir}")
    return report


if __name__ == "__main__":
    main(parse_config())
