"""The co-learning recipe's options: one flat :class:`Config`, grouped by what each option belongs to.

Every option is a dataclass field whose metadata gives its group, its help text (what it does,
with its unit) and its lowest allowed value. The command line (``dscrl train --help``) shows the
groups; a YAML config file (``dscrl train --config FILE``) holds the same options in the same
groups, and command-line flags override the file::

    task:                       # task and maps
      task: loop
      num_maps: 256
    controller:
      control_pretrain_frames: 1500000

Why YAML and argparse, not hydra: the options are one flat namespace that a run's checkpoint
records as a plain dict, a config is a file a user reads and diffs, and the resolved config the run
saves (``config.yaml`` in the run folder) can be passed back with ``--config`` unchanged; hydra's
composition and output-folder management would add a dependency and a second notion of run folder.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
from dataclasses import dataclass, field
from pathlib import Path

import torch
import yaml

from dscrl.losses import ESTIMATORS
from dscrl.tasks import TASK_NAMES

GROUPS = {
    "run": "the run: what is trained, where it goes",
    "task": "task and maps",
    "planner": "the planning policy",
    "controller": "the control policy, its env and its pre-training on random goals",
    "alignment": "alignment: the planner and controller trained in alternation",
    "deployment": "deployment: how plans are deployed and the robot driven (in evaluation, and in alignment "
                  "with --align-on-deployed-plans)",
    "evaluation": "evaluation on held-out maps",
}


def option(default, group: str, help: str, low=None, choices=None):
    """A :class:`Config` field: its ``group`` (a key of :data:`GROUPS`), ``help`` text (what it does
    and its unit), lowest allowed value ``low`` and allowed ``choices``."""
    return field(default=default, metadata={"group": group, "help": help, "low": low, "choices": choices})


@dataclass
class Config:
    # the run
    task: str = option("sequence", "task", "the STL task (paper section 5-A)", choices=TASK_NAMES)
    robot: str = option("turtlebot3", "task", "the robot", choices=("turtlebot3", "doggo"))
    mode: str = option("two-stage", "run", "two-stage: pre-train both policies apart (the unaligned pair), then "
                       "align; colearn: align from scratch; unaligned: stop after pre-training",
                       choices=("two-stage", "colearn", "unaligned"))
    loss: str = option("stl", "run", "the planner loss, and nothing else changes: stl (eq. 4), rs (reward "
                       "shaping, eq. 5) or rm (reward machine)", choices=("stl", "rs", "rm"))
    seed: int = option(0, "run", "seed of the training maps, the policies' initial weights and every sample; the "
                       "held-out maps use 10000 + seed", low=0)
    out_dir: str = option("outputs/dscrl", "run", "the run folder: checkpoints, logs, plots, results")
    resume: bool = option(False, "run", "continue the run in --out-dir from its checkpoint (an error if there is "
                          "none, or if the run's task, robot or sizes differ)")
    overwrite: bool = option(False, "run", "start afresh in an --out-dir that already holds a run, deleting it")
    logger: str = option("csv", "run", "where scalars are logged (CSV is always written; tensorboard and wandb "
                         "besides, from the extras)", choices=("csv", "tensorboard", "wandb"))
    device: str = option("auto", "run", "torch device of the policies, losses and the TurtleBot3 env (auto: cuda "
                         "when present, else cpu; cpu, cuda, cuda:1, ...); the Doggo's MuJoCo always steps on the CPU")
    collector: str = option("single", "run", "torchrl engine that collects the robots' steps: single (this "
                            "process), parallel (ParallelEnv workers, the planner here), multisync "
                            "(MultiSyncCollector processes) or ray (torchrl's RayCollector; the ray extra)",
                            choices=("single", "parallel", "multisync", "ray"))
    num_workers: int = option(1, "run", "worker processes of --collector (1 for single); --num-envs robots are "
                              "split evenly between them", low=1)
    ray_address: str = option("", "run", "with --collector ray: the Ray cluster to join (e.g. auto, or "
                              "ray://head:10001); empty: a local cluster of --num-workers CPUs")
    threads: int = option(0, "run", "torch CPU threads (0: the cores free at the start, 1 or 2: the cores "
                          "available less the threads other processes are running)", low=0)
    # task and maps
    num_maps: int = option(256, "task", "training maps in the pool", low=1)
    eval_maps: int = option(1000, "task", "held-out maps, one episode each in the run's final evaluation", low=1)
    resolution: int = option(224, "task", "map image size (pixels per side)", low=16)
    horizon: int = option(0, "task", "plan steps T (0: the task's default)", low=0)
    delta_g: float = option(0.2, "task", "largest step between consecutive subgoals (metres)", low=0.0)
    # the planning policy
    planner_layers: int = option(2, "planner", "decoder layers per pass (1 plans x1.7 faster)", low=1)
    planner_max_queries: int = option(12, "planner", "learned step queries at most", low=1)
    planner_d_model: int = option(64, "planner", "decoder width (features)", low=8)
    planner_dim_feedforward: int = option(128, "planner", "decoder feed-forward width (features)", low=8)
    planner_refine_passes: int = option(1, "planner", "passes of the decoder's refinement, each probing the map at "
                                        "the plan the last one left (same weights; each pass costs about one more "
                                        "decoder pass)", low=1)
    planner_hypotheses: int = option(1, "planner", "plans per start; > 1: the one with the highest exact phi is "
                                     "kept", low=1)
    planner_hypothesis_split: str = option("heads", "planner", "where the K plans part: at the decoder's last head "
                                           "(one pass) or at the queries", choices=("heads", "queries"))
    planner_pretrain_steps: int = option(600, "planner", "steps of phi-only pre-training (two-stage, unaligned)",
                                         low=0)
    planner_pretrain_batch: int = option(256, "planner", "plans per pre-training step", low=1)
    planner_checkpoint: str = option("", "planner", "start from this phi-only planner (a PlanningPolicy state_dict, "
                                     "e.g. examples/train_planner_stl.py's planner_best.pt) instead of pre-training")
    lr_planner: float = option(3e-3, "planner", "Adam step size of phi-only pre-training (and of colearn)", low=0.0)
    semantics: str = option("sound", "planner", "STL semantics the planner is trained on",
                            choices=("sound", "logsumexp", "exact"))
    temperature: float = option(100.0, "planner", "smooth min/max temperature (1/metres): sound semantics sit "
                                "about log(n)/T below exact", low=0.0)
    phi_margin: float = option(0.03, "planner", "pre-training pushes every plan to phi >= this (metres)", low=0.0)
    planner_avoid_weight: float = option(3.0, "planner", "pre-training: weight of the obstacle hinge on every "
                                         "subgoal beside phi's (dscrl.planner.phi_training; 0: phi alone)", low=0.0)
    planner_avoid_margin: float = option(0.07, "planner", "pre-training: the clearance the obstacle hinge asks of "
                                         "every subgoal, beyond the robot radius (metres)", low=0.0)
    planner_avoid_segments: int = option(3, "planner", "pre-training: the obstacle hinge also at this many points "
                                         "inside every segment (0: at the subgoals only)", low=0)
    planner_lr_end: float = option(3e-4, "planner", "pre-training's step size at its last step, decayed "
                                   "geometrically from --lr-planner (0: constant)", low=0.0)
    planner_temperature_end: float = option(400.0, "planner", "pre-training's temperature at its last step, "
                                            "raised geometrically from --temperature (1/metres; 0: constant)",
                                            low=0.0)
    planner_ema: float = option(0.995, "planner", "pre-training hands on an exponential moving average of the "
                                "weights with this decay per step (0: the weights themselves)", low=0.0)
    # the control policy and its env
    num_envs: int = option(256, "controller", "robots simulated in parallel", low=1)
    frames_per_batch: int = option(256 * 64, "controller", "env steps per PPO batch", low=1)
    goal_radius: float = option(0.0, "controller", "a subgoal counts as reached within this distance (metres; 0: "
                                "the robot's default, 0.1 TurtleBot3)", low=0.0)
    subgoal_budget: int = option(40, "controller", "env steps allowed per subgoal before the episode ends as stuck",
                                 low=1)
    collision_penalty: float = option(0.0, "controller", "reward charged on a collision (eq. 10 alone: 0)", low=0.0)
    stuck_penalty: float = option(0.0, "controller", "reward charged when a subgoal's step budget runs out", low=0.0)
    step_penalty: float = option(0.0, "controller", "reward charged on every step", low=0.0)
    proximity_penalty: float = option(0.0, "controller", "reward charged per step, scaled by how far the robot is "
                                      "into the --proximity-range band", low=0.0)
    proximity_range: float = option(0.05, "controller", "band around obstacles, beyond the robot radius (metres)",
                                    low=0.0)
    control_lookahead: bool = option(False, "controller", "the controller also sees the subgoal after the current "
                                     "one (not in the paper)")
    control_near_range: float = option(0.0, "controller", "> 0: the controller also sees a LiDAR proximity feature "
                                       "over this range (metres; not in the paper)", low=0.0)
    control_subgoal_time: bool = option(False, "controller", "the controller also sees the share of the subgoal's "
                                        "step budget spent (not in the paper)")
    doggo_gait: bool = option(False, "controller", "Doggo: the controller commands a trot gait prior (forward, left, "
                              "turn; dscrl.planner.gait.TrotGait) over a goal-seeking prior, instead of the 12 joints")
    control_pretrain_frames: int = option(1_500_000, "controller", "env steps of PPO on random goals (two-stage, "
                                          "unaligned)", low=0)
    random_goal_clearance: float = option(0.0, "controller", "SDF the random goals of pre-training keep (metres; 0: "
                                          "what deployed subgoals keep, robot radius + --plan-clearance)", low=0.0)
    control_checkpoint: str = option("", "controller", "reuse this random-goal controller (a file with 'actor' and "
                                     "'critic' state_dicts, e.g. a run's control_random_goals.pt)")
    ppo_epochs: int = option(4, "controller", "PPO epochs per batch", low=1)
    minibatch_size: int = option(4096, "controller", "PPO minibatch (transitions)", low=1)
    lr_control: float = option(3e-4, "controller", "Adam step size of PPO", low=0.0)
    gamma: float = option(0.99, "controller", "discount per env step", low=0.0)
    gae_lambda: float = option(0.95, "controller", "GAE lambda", low=0.0)
    clip_epsilon: float = option(0.2, "controller", "PPO clip range", low=0.0)
    entropy_coeff: float = option(1e-3, "controller", "PPO entropy bonus", low=0.0)
    # alignment
    iterations: int = option(10, "alignment", "alignment iterations (one control phase + one planner phase each)",
                             low=0)
    control_batches: int = option(4, "alignment", "PPO batches per control phase (0: the controller stays frozen)",
                                  low=0)
    planner_updates: int = option(2, "alignment", "planner updates per planner phase (0: the planner stays frozen)",
                                  low=0)
    planner_batch: int = option(256, "alignment", "plans per planner update", low=1)
    planner_group_size: int = option(0, "alignment", "> 1: each planner update draws planner_batch / this many "
                                     "(map, start)s with this many plans each and weighs r_h against the group's "
                                     "mean; 0: the control phase's episodes, batch-mean baseline", low=0)
    align_on_deployed_plans: bool = option(False, "alignment", "the control phase follows the deployed plans "
                                           "instead of the planner's samples")
    planner_estimator: str = option("score", "alignment", "score: eq. 4's score-function term as written; "
                                    "pathwise: the gradient of r_h ~ c - a * length(tau) fitted on each batch "
                                    "(an estimator change, not the paper's)", choices=ESTIMATORS)
    align_projected_samples: bool = option(False, "alignment", "sampled plans are followed as deployment makes them "
                                           "(projected to the plan clearance)")
    align_keep_best: bool = option(False, "alignment", "keep the pair of the alignment iteration with the highest SR "
                                   "on validation maps (eval_maps of them, drawn apart from the held-out maps, every "
                                   "eval_every iterations) instead of the last one: early stopping on a validation set")
    lr_align: float = option(1e-4, "alignment", "Adam step size of the planner during two-stage alignment", low=0.0)
    planner_phi_steps: int = option(0, "alignment", "after each planner phase, this many steps of the pre-training "
                                    "loss (phi's hinge + the obstacle hinge) on --planner-pretrain-batch random starts "
                                    "of the training maps: no env samples (not in eq. 4; 0: off)", low=0)
    pid_kp: float = option(1.0, "alignment", "PID Lagrangian: proportional gain on phi's violation", low=0.0)
    pid_ki: float = option(0.1, "alignment", "PID Lagrangian: integral gain", low=0.0)
    pid_kd: float = option(0.0, "alignment", "PID Lagrangian: derivative gain", low=0.0)
    lambda_init: float = option(1.0, "alignment", "initial lambda", low=0.0)
    # deployment
    plan_clearance: float = option(0.015, "deployment", "SDF every deterministic subgoal keeps beyond the robot "
                                   "radius (metres; < 0: off)")
    plan_segments: int = option(3, "deployment", "points inside every segment kept clear too (0: subgoals only)",
                                low=0)
    plan_preferred_clearance: float = option(0.1, "deployment", "the wider clearance kept where the map allows it "
                                             "(metres beyond the robot radius; <= --plan-clearance: off)")
    plan_candidates: int = option(1, "deployment", "deploy the best of this many plans by min(exact phi, segment "
                                  "clearance) (BestOfNPlans; 1: the planner's plan; not in the paper)", low=1)
    plan_candidate_segments: int = option(8, "deployment", "points per segment the candidates' score reads (0: "
                                          "exact phi alone)", low=0)
    plan_refine_steps: int = option(0, "deployment", "Adam steps on phi for deployed plans below phi's margin "
                                    "(RefinedPlans; 0: off; not in the paper)", low=0)
    plan_refine_segments: int = option(0, "deployment", "> 0: refine min(phi, clearance at this many points per "
                                       "segment) instead of phi alone", low=0)
    plan_min_room: float = option(0.02, "deployment", "replan a plan passing closer than this to an obstacle "
                                  "(metres beyond the robot radius) with that passage closed (WidePassagePlans; "
                                  "0: off; not in the paper)", low=0.0)
    plan_replan_rounds: int = option(2, "deployment", "passages closed one after the other per plan", low=1)
    forward_only: bool = option(False, "deployment", "TurtleBot3: forward speed in [0, max] (Nav2's min_vel_x 0)")
    collision_monitor: bool = option(False, "deployment", "TurtleBot3: a LiDAR safety filter slows commands that "
                                     "would bring a hit point within the robot radius + margin (not in the paper)")
    collision_monitor_margin: float = option(0.02, "deployment", "the monitor's margin beyond the robot radius "
                                             "(metres)", low=0.0)
    collision_monitor_steer: bool = option(False, "deployment", "the monitor may turn the command too: the "
                                           "admissible command closest to the controller's")
    control_actions: str = option("mean", "deployment", "drive with the controller's mean action or a sample from "
                                  "its distribution (evaluation only)", choices=("mean", "sample"))
    # evaluation
    eval_episodes: int = option(1000, "evaluation", "episodes of the run's final evaluation (one per held-out map)",
                                low=1)
    plot_episodes: int = option(8, "evaluation", "episodes drawn in episodes_*.png", low=0)
    eval_every: int = option(0, "evaluation", "during alignment, every this many iterations the pair as it is "
                             "on the held-out maps (eval_episodes of them, deployed as the run's evaluation): "
                             "eval/success_rate against env samples, for held-out learning curves (0: off)", low=0)


# Values of options added after a checkpoint was written: what those runs used.
OPTIONS_BEFORE_THEY_EXISTED = {"control_lookahead": False, "control_near_range": 0.0,
                               "plan_segments": 0, "plan_preferred_clearance": 0.0, "plan_candidates": 1,
                               "collision_monitor": False, "forward_only": False,
                               "plan_refine_steps": 0, "plan_refine_segments": 0,
                               "control_subgoal_time": False, "control_actions": "mean",
                               "plan_min_room": 0.0, "plan_replan_rounds": 2,
                               "collision_monitor_steer": False, "planner_group_size": 0,
                               "step_penalty": 0.0, "align_projected_samples": False,
                               "planner_estimator": "score", "overwrite": False, "threads": 0,
                               "collector": "single", "num_workers": 1, "device": "cpu", "ray_address": "",
                               "doggo_gait": False, "planner_avoid_weight": 0.0, "planner_avoid_segments": 0,
                               "planner_lr_end": 0.0, "planner_temperature_end": 0.0, "planner_ema": 0.0,
                               "eval_every": 0, "planner_phi_steps": 0, "align_keep_best": False,
                               "planner_refine_passes": 1}

FIELDS = {f.name: f for f in dataclasses.fields(Config)}
DEPLOYMENT_OPTIONS = [name for name, f in FIELDS.items() if f.metadata["group"] == "deployment"]
# Options a resumed run may change: they decide how long it trains, where it logs and how it is
# evaluated, not what was trained so far.
RESUMABLE = {"resume", "overwrite", "iterations", "logger", "device", "threads", "eval_episodes", "plot_episodes",
             "eval_every",
             "out_dir", "collector", "num_workers", "ray_address", *DEPLOYMENT_OPTIONS}
_CASTS = {"int": int, "float": float, "str": str, "bool": bool}


class ConfigError(ValueError):
    """An option, a config file or a resume that cannot be used; the message names it."""


def flag(name: str) -> str:
    return "--" + name.replace("_", "-")


def config_from_checkpoint(state: dict) -> Config:
    """The :class:`Config` a checkpoint was trained with (options it predates get the values it used)."""
    known = {k: v for k, v in state["config"].items() if k in FIELDS}
    return Config(**{**OPTIONS_BEFORE_THEY_EXISTED, **known})


def check_option(cfg: Config, name: str) -> None:
    """A :class:`ConfigError` naming option ``name`` of ``cfg`` if it has the wrong type, is not finite,
    is below its lowest value or is not one of its choices (an int given for a float is made one)."""
    spec = FIELDS[name]
    value, low, choices = getattr(cfg, name), spec.metadata["low"], spec.metadata["choices"]
    kind = _CASTS[spec.type]
    if kind is float and isinstance(value, int) and not isinstance(value, bool):
        value = float(value)
        setattr(cfg, name, value)
    if not isinstance(value, kind) or (kind is int and isinstance(value, bool)):
        raise ConfigError(f"{flag(name)} must be {spec.type}, got {value!r}")
    if kind is float and not math.isfinite(value):
        raise ConfigError(f"{flag(name)} must be a finite number, got {value}")
    if low is not None and value < low:
        raise ConfigError(f"{flag(name)} must be >= {low}, got {value}")
    if choices is not None and value not in choices:
        raise ConfigError(f"{flag(name)} must be one of {', '.join(choices)}, got {value!r}")


def validate(cfg: Config) -> Config:
    """``cfg``, or a :class:`ConfigError` naming the first option out of range or not allowed."""
    for name in FIELDS:
        check_option(cfg, name)
    if cfg.planner_group_size == 1 or (cfg.planner_group_size > 1 and cfg.planner_batch % cfg.planner_group_size):
        raise ConfigError(f"--planner-group-size must be 0 (off) or an integer > 1 dividing --planner-batch="
                          f"{cfg.planner_batch}, got {cfg.planner_group_size}")
    if cfg.control_batches + cfg.planner_updates + cfg.planner_phi_steps == 0 and cfg.mode != "unaligned":
        raise ConfigError("--control-batches, --planner-updates and --planner-phi-steps are all 0: an alignment "
                          "iteration would train nothing")
    if cfg.align_projected_samples and cfg.plan_clearance < 0:
        raise ConfigError(f"--align-projected-samples follows samples through the deployed plan's clearance "
                          f"projection, which --plan-clearance {cfg.plan_clearance} (< 0) turns off")
    if cfg.mode != "unaligned" and cfg.iterations == 0 and not cfg.resume:
        raise ConfigError("--iterations 0 aligns nothing: use --mode unaligned to stop after pre-training")
    if cfg.align_keep_best and (cfg.eval_every == 0 or cfg.mode == "unaligned"):
        raise ConfigError("--align-keep-best picks among the pairs evaluated every --eval-every iterations of "
                          f"alignment; it needs --eval-every > 0 and an alignment (got --eval-every {cfg.eval_every}, "
                          f"--mode {cfg.mode})")
    if cfg.planner_ema >= 1.0:
        raise ConfigError(f"--planner-ema must be below 1 (1 would never move the average), got {cfg.planner_ema}")
    if cfg.doggo_gait and cfg.robot != "doggo":
        raise ConfigError(f"--doggo-gait drives the Doggo's legs; --robot is {cfg.robot}")
    if cfg.robot != "turtlebot3":
        wheeled = [flag(n) for n in ("forward_only", "collision_monitor") if getattr(cfg, n)]
        if wheeled:
            raise ConfigError(f"{' and '.join(wheeled)} act on a differential-drive robot's forward speed; "
                              f"{cfg.robot}'s actions are joint commands")
    if (cfg.collector == "single") != (cfg.num_workers == 1):
        raise ConfigError(f"--collector single runs one worker and the others more than one, got --collector "
                          f"{cfg.collector} with --num-workers {cfg.num_workers}")
    if cfg.num_envs % cfg.num_workers or cfg.frames_per_batch % cfg.num_envs:
        raise ConfigError(f"--num-envs {cfg.num_envs} must split evenly over --num-workers {cfg.num_workers}, and "
                          f"--frames-per-batch {cfg.frames_per_batch} must be a multiple of --num-envs")
    try:
        torch.device(resolve_device(cfg.device))
    except (RuntimeError, ValueError):
        raise ConfigError(f"--device {cfg.device!r} is not a torch device (auto, cpu, cuda, cuda:1, ...)") from None
    if cfg.resume and cfg.overwrite:
        raise ConfigError("--resume and --overwrite contradict each other: continue the run or replace it")
    return cfg


def resolve_device(device: str) -> str:
    """``device``, with ``auto`` read as ``cuda`` when a CUDA device is present and ``cpu`` otherwise."""
    if device == "auto":
        return "cuda" if torch.cuda.is_available() else "cpu"
    return device


def yaml_problem(bad: yaml.YAMLError) -> str:
    """Where and what a YAML parse error is, for a one-line message: `` (line L, column C): problem``
    (the position only where the parser gives one)."""
    where = getattr(bad, "problem_mark", None)
    at = f" (line {where.line + 1}, column {where.column + 1})" if where is not None else ""
    return f"{at}: {getattr(bad, 'problem', None) or bad}"


def read_config_file(path, _chain: tuple = ()) -> dict:
    """A YAML config file's options, flattened from its groups, with one clear error per problem.

    A top-level ``base: OTHER.yaml`` (a path relative to this file's folder) reads that file's
    options first and puts this file's over them, so a variant names only what it changes
    (``configs/table3/turtlebot3/stl_phi_cover.yaml``); bases may have bases of their own."""
    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"config file {path} does not exist" if not path.exists() else f"{path} is not a file")
    if path.resolve() in _chain:
        cycle = " -> ".join(str(p) for p in (*_chain, path.resolve()))
        raise ConfigError(f"config file {path}: its bases form a cycle ({cycle})")
    try:
        data = yaml.safe_load(path.read_text())
    except yaml.YAMLError as bad:
        raise ConfigError(f"config file {path} is not valid YAML{yaml_problem(bad)}") from None
    if data is None:
        return {}
    if not isinstance(data, dict):
        raise ConfigError(f"config file {path} must map groups to options, got a {type(data).__name__}")
    options = {}
    if "base" in data:
        base = data.pop("base")
        if not isinstance(base, str) or not base:
            raise ConfigError(f"config file {path}: base must name a config file, got {base!r}")
        base_path = path.parent / base
        if not base_path.exists():
            raise ConfigError(f"config file {path}: its base {base_path} does not exist")
        options.update(read_config_file(base_path, (*_chain, path.resolve())))
    for group, entries in data.items():
        if group not in GROUPS:
            raise ConfigError(f"config file {path}: unknown group {group!r} (groups: base, {', '.join(GROUPS)})")
        if not isinstance(entries, dict):
            raise ConfigError(f"config file {path}: group {group!r} must map options to values")
        for name, value in entries.items():
            if name not in FIELDS:
                raise ConfigError(f"config file {path}: unknown option {group}.{name}")
            if FIELDS[name].metadata["group"] != group:
                raise ConfigError(f"config file {path}: {name} belongs to group {FIELDS[name].metadata['group']!r}, "
                                  f"not {group!r}")
            options[name] = value
    return options


def config_from_file(path) -> Config:
    """A :class:`Config` of the dataclass's defaults with a YAML config file's options over them."""
    return Config(**{**dataclasses.asdict(Config()), **read_config_file(path)})


def config_yaml(cfg: Config) -> str:
    """``cfg`` as a grouped YAML config file (what ``--config`` reads back)."""
    grouped: dict = {group: {} for group in GROUPS}
    for name, spec in FIELDS.items():
        grouped[spec.metadata["group"]][name] = getattr(cfg, name)
    return yaml.safe_dump({g: v for g, v in grouped.items() if v}, sort_keys=False)


def parser(prog: str = "dscrl train", description: str | None = None, defaults: Config | None = None):
    """The command line of :class:`Config`: one argument group per :data:`GROUPS` entry, every option
    with its help text; ``--config FILE`` reads a YAML config that the flags override."""
    defaults = defaults or Config()
    parse = argparse.ArgumentParser(
        prog=prog, usage=f"{prog} [--config FILE] [options]   ({prog} --help lists them)",
        description=description or "Train a planning policy and a goal-conditioned control policy together (paper "
        "section 4-C), then evaluate SR and TtR on held-out maps.")
    parse.add_argument("--config", default=None, help="a YAML config file (configs/...); flags given here override it")
    sections = {group: parse.add_argument_group(group, text) for group, text in GROUPS.items()}
    for name, spec in FIELDS.items():
        section, text = sections[spec.metadata["group"]], spec.metadata["help"]
        if spec.type == "bool":
            section.add_argument(flag(name), action=argparse.BooleanOptionalAction, default=argparse.SUPPRESS,
                                 help=f"{text} (default: {getattr(defaults, name)})")
        else:
            section.add_argument(flag(name), type=_CASTS[spec.type], default=argparse.SUPPRESS,
                                 choices=spec.metadata["choices"], metavar=name.upper() if not spec.metadata["choices"]
                                 else None, help=f"{text} (default: {getattr(defaults, name)})")
    return parse


def parse_config(argv=None, defaults: Config | None = None, prog: str = "dscrl train") -> Config:
    """A :class:`Config` from ``argv``: ``defaults`` (or the dataclass's), then ``--config FILE``, then
    the flags. Bad values exit with one line naming the option (argparse's ``error``)."""
    parse = parser(prog, defaults=defaults)
    args = vars(parse.parse_args(argv))
    config_file = args.pop("config")
    try:
        base = dataclasses.asdict(defaults or Config())
        if config_file:
            base.update(read_config_file(config_file))
        base.update(args)
        return validate(Config(**base))
    except ConfigError as problem:
        parse.error(str(problem))


def resume_differences(saved: dict, cfg: Config) -> list[str]:
    """The options in which ``cfg`` differs from a run's ``saved`` config, beyond :data:`RESUMABLE`."""
    before = dataclasses.asdict(config_from_checkpoint({"config": saved}))
    now = dataclasses.asdict(cfg)
    return [f"{flag(k)}: the run has {before[k]!r}, given {now[k]!r}" for k in FIELDS
            if k not in RESUMABLE and before[k] != now[k]]
