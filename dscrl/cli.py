"""The ``dscrl`` command: ``dscrl train``, ``dscrl eval``, ``dscrl plot``, ``dscrl quickstart``.

``dscrl <command> --help`` explains every option. ``train`` runs the co-learning recipe
(``dscrl/recipes/colearn.py``) from flags or a config file (``--config configs/...yaml``);
``eval`` re-evaluates a run's checkpoint on held-out maps; ``plot`` redraws runs' training curves;
``quickstart`` is a small TurtleBot3 run, trained and evaluated end to end on 2 CPU cores.

Bad input ends the command with one line naming the problem (exit status 2), never a traceback.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

from dscrl.memory import keep_freed_memory

QUICKSTART_CONFIG = Path(__file__).resolve().parents[1] / "configs" / "quickstart.yaml"


def _resume_defaults(argv, prog: str):
    """With ``--resume``, the run's own resolved config (its ``config.yaml``) is the base the given
    flags override, so ``dscrl train --resume --out-dir RUN`` needs nothing else."""
    from dscrl.recipes.config import Config, ConfigError, config_from_file

    if "--resume" not in argv:
        return None
    probe = argparse.ArgumentParser(add_help=False)
    probe.add_argument("--out-dir", default=Config().out_dir)
    probe.add_argument("--config", default=None)
    known, _ = probe.parse_known_args(argv)
    saved = Path(known.out_dir) / "config.yaml"
    if known.config or not saved.exists():
        return None
    try:
        return config_from_file(saved)
    except (ConfigError, TypeError) as problem:
        raise SystemExit(f"{prog}: --resume: {saved} is not a usable config ({problem})") from None


def _train(argv, prog="dscrl train", defaults=None):
    """The recipe on ``argv`` over ``defaults`` (the dataclass's when None); a resume's base is the run's own."""
    from dscrl.recipes.colearn import main
    from dscrl.recipes.config import parse_config

    argv = list(argv)
    return main(parse_config(argv, defaults=_resume_defaults(argv, prog) or defaults, prog=prog))


def _quickstart(argv):
    """``dscrl train`` with the settings of ``configs/quickstart.yaml`` as its defaults, then the
    pairs shipped with dscrl evaluated on every task (:func:`_evaluate_shipped`)."""
    from dscrl.recipes.config import config_from_file

    if not QUICKSTART_CONFIG.exists():
        raise SystemExit(f"dscrl quickstart: {QUICKSTART_CONFIG} is missing (run it from a clone: pip install -e .)")
    probe = argparse.ArgumentParser(add_help=False)
    probe.add_argument("--shipped-episodes", type=int, default=100)
    probe.add_argument("--shipped-robots", nargs="+", default=["turtlebot3"])
    known, argv = probe.parse_known_args(argv)
    if "-h" in argv or "--help" in argv:
        print("dscrl quickstart [--shipped-episodes N (default 100; 0: skip)] [--shipped-robots ROBOT ... (default "
              "turtlebot3; the Doggo's MuJoCo episodes take minutes each batch)] [dscrl train options over "
              f"{QUICKSTART_CONFIG.name}]\n")
    elif known.shipped_episodes < 0:
        raise SystemExit(f"dscrl quickstart: --shipped-episodes must be >= 0, got {known.shipped_episodes}")
    from dscrl.eval import ROBOT_NAMES

    unknown = sorted(set(known.shipped_robots) - set(ROBOT_NAMES))
    if unknown:
        raise SystemExit(f"dscrl quickstart: --shipped-robots: unknown robot {unknown[0]!r} (robots: "
                         f"{', '.join(ROBOT_NAMES)})")
    defaults = config_from_file(QUICKSTART_CONFIG)
    print("dscrl quickstart, part 1 of 2: a small TurtleBot3 Sequence pair trained end to end (the planner on phi, "
          f"the controller on random goals, then alignment) and evaluated on {defaults.eval_episodes} held-out maps")
    report = _train(argv, "dscrl quickstart", defaults)
    if known.shipped_episodes:
        report["shipped"] = _evaluate_shipped(known.shipped_episodes, Path(report["config"]["out_dir"]),
                                              robots=known.shipped_robots)
    return report


def _evaluate_shipped(episodes: int, out: Path, seed: int = 10_000, robots=("turtlebot3",)) -> dict:
    """Both pairs of every task shipped with dscrl (``dscrl.pretrained``) for ``robots``, on
    ``episodes`` held-out maps of ``seed`` under the paper's deployment; the table goes to
    ``out/shipped_pairs.md``."""
    from dscrl.eval import ROBOT_NAMES, format_table
    from dscrl.pretrained import available, evaluate, load_pair

    names = [name for name in available() if name.split("/")[0] in robots]
    if not names:
        print("dscrl quickstart, part 2 of 2: skipped (no trained pairs are shipped with this copy of dscrl)")
        return {}
    print(f"dscrl quickstart, part 2 of 2: the trained pairs shipped with dscrl ({', '.join(names)}), each without "
          f"and with alignment, on {episodes} held-out maps per task, the plan as the planner gives it")
    from tqdm.auto import tqdm

    tables: dict = {}
    progress = tqdm(total=2 * len(names), desc="shipped pairs", unit="pair")
    for name in names:
        pair = load_pair(name)
        robot = pair.config["robot"]
        for column in ("unaligned", "aligned"):
            progress.set_postfix_str(f"{name} {column}")
            result = evaluate(pair.config, *pair.state_dicts(column), episodes, seed, "paper", progress=False)
            tables.setdefault(robot, {}).setdefault(pair.config["task"], {})[column] = result
            progress.update()
    progress.close()
    text = []
    for robot, results in tables.items():
        title = ROBOT_NAMES[robot]
        text += [f"Shipped {title} pairs, {episodes} held-out maps per task (seed {seed}), the paper's deployment:",
                 format_table(results, robot=title), ""]
    print("\n".join(text))
    (out / "shipped_pairs.md").write_text("\n".join(text))
    return {robot: {task: {c: r.as_dict() for c, r in pair.items()} for task, pair in results.items()}
            for robot, results in tables.items()}


def _eval_parser() -> argparse.ArgumentParser:
    from dscrl.planner.deployment import ADDITIONS
    from dscrl.recipes.config import DEPLOYMENT_OPTIONS, FIELDS, flag

    parser = argparse.ArgumentParser(prog="dscrl eval", description="Evaluate a run's checkpoint: SR, TtR and "
                                     "mean robustness over one episode per held-out map (paper section 5-B).")
    parser.add_argument("run", nargs="?", default=None, help="the run folder (its checkpoint.pt is loaded)")
    parser.add_argument("--pretrained", default=None, metavar="ROBOT/TASK",
                        help="evaluate a pair shipped with dscrl instead of a run folder (e.g. turtlebot3/loop; "
                        "dscrl eval --list-pretrained lists them)")
    parser.add_argument("--list-pretrained", action="store_true", help="list the shipped pairs and exit")
    parser.add_argument("--episodes", type=int, default=1000, help="number of episodes (default: 1000)")
    parser.add_argument("--seed", type=int, default=20_000, help="seed of the held-out maps (default: 20000; "
                        "a run's own evaluation used 10000 + its --seed)")
    parser.add_argument("--unaligned", action="store_true",
                        help="evaluate the run's pair before alignment (its planner_phi.pt and the random-goal "
                        "controller it started from) instead of its final checkpoint")
    parser.add_argument("--control-checkpoint", default=None,
                        help="evaluate with this controller instead (a file with an 'actor' state_dict, such as a "
                        "run's control_random_goals.pt or checkpoint.pt; same control inputs as the run's)")
    parser.add_argument("--planner-checkpoint", default=None,
                        help="evaluate with this planner instead (a PlanningPolicy state_dict, such as "
                        "train_planner_stl.py's planner_best.pt or a run's planner_phi.pt)")
    # the run's deployment options, each overridable here (they change how plans are deployed and the
    # robot driven, not the weights)
    for name in DEPLOYMENT_OPTIONS:
        spec = FIELDS[name]
        text = f"{spec.metadata['help']} (default: the run's)"
        if spec.type == "bool":
            parser.add_argument(flag(name), choices=("on", "off"), default=None, help=text)
        else:
            parser.add_argument(flag(name), type={"int": int, "float": float, "str": str}[spec.type], default=None,
                                choices=spec.metadata["choices"], help=text)
    parser.add_argument("--deployment", choices=("run", "paper", "full"), default="run",
                        help="run: the run's own deployment options; paper: the plan as the planner gives it (no "
                        "clearance projection, candidates, refinement, replanning or collision monitor); full: all of "
                        "them (this project's Table I deployment). Single options given here apply on top")
    parser.add_argument("--add", action="append", default=[], metavar="ADDITION",
                        choices=tuple(ADDITIONS),
                        help="switch on one of this project's deployment additions on top of --deployment (repeat "
                        "for several): clearance (projection of subgoals away from obstacles), candidates (best of 8 "
                        "plans), refine (200 steps on phi), replan (round tight passages), monitor (steering LiDAR "
                        "collision monitor, TurtleBot3 only)")
    parser.add_argument("--threads", type=int, default=0,
                        help="torch CPU threads (default 0: the cores free now, 1 or 2, as dscrl train chooses; "
                        "more threads than free cores slow an evaluation many times over)")
    parser.add_argument("--json-out", default=None, help="also write the metrics to this JSON file")
    parser.add_argument("--episodes-out", default=None, help="also write one CSV row per episode (success, "
                        "collision, robustness, steps, seconds), for comparing two evaluations episode by episode")
    parser.add_argument("--plot-out", default=None, help="also draw the first 8 episodes (map, regions, plan, "
                        "executed trajectory) to this image")
    parser.add_argument("--clip-out", default=None, help="also write one episode as a top-down clip (.mp4 or .gif): "
                        "the robot walking its plan")
    parser.add_argument("--clip-episode", type=int, default=0, help="the episode --clip-out draws (0: the first)")
    parser.add_argument("--clip-view", choices=("auto", "topdown", "mujoco"), default="auto",
                        help="--clip-out's view: the top-down map, or MuJoCo's 3-D tracking camera (the Doggo; needs "
                        "MUJOCO_GL=egl or osmesa); auto: MuJoCo's where it renders, else top-down")
    return parser


def _eval(argv):
    args = _eval_parser().parse_args(argv)

    import dataclasses

    from dscrl.checkpoint import load_checkpoint, state_dict_from
    from dscrl.eval import ROBOT_NAMES, EvalResult, episode_outcomes, format_table, write_episode_outcomes
    from dscrl.planner.deployment import ADDITIONS, WHEELED_ONLY, deployment_for
    from dscrl.recipes.build import evaluate_held_out, run_weights, set_threads
    from dscrl.recipes.config import DEPLOYMENT_OPTIONS, FIELDS, ConfigError, check_option, config_from_checkpoint

    if args.list_pretrained:
        from dscrl.pretrained import read_index

        for name, entry in read_index().items():
            check = entry.get("check", {})
            sr = ", ".join(f"{column} SR {100 * check[column]['sr_shipped']:.1f}%" for column in ("unaligned", "aligned")
                           if column in check)
            print(f"{name:20s} {entry['bytes']:>9,} bytes  {sr} ({check.get('episodes')} episodes, seed "
                  f"{check.get('seed')}, {check.get('deployment')} deployment)")
        return None
    if args.episodes < 1:
        raise SystemExit(f"dscrl eval: --episodes must be >= 1, got {args.episodes}")
    if args.threads < 0:
        raise SystemExit(f"dscrl eval: --threads must be >= 0 (0: the cores free now), got {args.threads}")
    if args.clip_out and not 0 <= args.clip_episode < args.episodes:
        raise SystemExit(f"dscrl eval: --clip-episode must be in 0..{args.episodes - 1}, got {args.clip_episode}")
    if args.clip_out:
        from dscrl.plots import clip_path

        try:
            clip_path(args.clip_out)
        except ValueError as bad:
            raise SystemExit(f"dscrl eval --clip-out: {bad}") from None
    if (args.run is None) == (args.pretrained is None):
        raise SystemExit("dscrl eval: give a run folder or --pretrained ROBOT/TASK (one of them)")
    column = "unaligned" if args.unaligned else "aligned"
    if args.pretrained:
        from dscrl.pretrained import load_pair

        pair = load_pair(args.pretrained)
        cfg = config_from_checkpoint({"config": pair.config})
        weights = pair.state_dicts(column)
    else:
        run = Path(args.run)
        if not run.is_dir():
            raise SystemExit(f"dscrl eval: {run} is not a run folder" + ("" if run.exists() else " (it does not exist)"))
        state = load_checkpoint(run / "checkpoint.pt")
        cfg = config_from_checkpoint(state)
        try:
            weights = run_weights(run, cfg, state, args.unaligned)
        except FileNotFoundError as missing:
            raise SystemExit(f"dscrl eval --unaligned: {missing}") from None
    if args.deployment != "run":
        cfg = dataclasses.replace(cfg, **deployment_for(args.deployment, cfg.robot))
    for addition in args.add:
        if addition in WHEELED_ONLY and cfg.robot != "turtlebot3":
            raise SystemExit(f"dscrl eval --add {addition}: the {cfg.robot} has no {addition} (a wheeled robot's)")
        cfg = dataclasses.replace(cfg, **ADDITIONS[addition][0])
    for name in DEPLOYMENT_OPTIONS:
        value = getattr(args, name)
        if value is None:
            continue
        setattr(cfg, name, value == "on" if FIELDS[name].type == "bool" else value)
        try:
            check_option(cfg, name)
        except ConfigError as problem:
            raise SystemExit(f"dscrl eval: {problem}") from None
    planner_weights, actor_weights = weights
    if args.planner_checkpoint:
        planner_weights = state_dict_from(args.planner_checkpoint, "planner", "--planner-checkpoint")
    if args.control_checkpoint:
        actor_weights = state_dict_from(args.control_checkpoint, "actor", "--control-checkpoint")
    panels = min(8 if args.plot_out else 0, args.episodes)
    traced = max(panels, args.clip_episode + 1 if args.clip_out else 0)
    if args.clip_out and args.clip_view == "mujoco" and cfg.robot != "doggo":
        raise SystemExit(f"dscrl eval --clip-view mujoco: the {cfg.robot} is not a MuJoCo robot (use topdown)")
    frames = [] if args.clip_out and args.clip_view != "topdown" and cfg.robot == "doggo" else None

    def render_clip_episode(base, done):  # MuJoCo's view of the clip's robot while its episode runs
        nonlocal frames
        if frames is None or bool(done[args.clip_episode]):
            return
        try:
            frames.append(base.render_frame(args.clip_episode))
        except RuntimeError as unavailable:
            if args.clip_view == "mujoco":
                raise SystemExit(f"dscrl eval --clip-view mujoco: {unavailable}") from None
            print(f"MuJoCo cannot render here ({unavailable}); the clip is top-down")
            frames = None

    set_threads(args.threads)
    result, records, paths, task, env = evaluate_held_out(cfg, planner_weights, actor_weights, args.episodes,
                                                          args.seed, trajectories=traced,
                                                          on_step=render_clip_episode if frames is not None else None)
    print(json.dumps(result.as_dict(), indent=2))
    if args.json_out:  # with the code's commit: a table built later from this file names where each cell came from
        from dscrl.provenance import git_commit

        Path(args.json_out).write_text(json.dumps({**result.as_dict(), "commit": git_commit()}, indent=2))
    if args.episodes_out:
        write_episode_outcomes(args.episodes_out, episode_outcomes(records, env.control_period))
    if args.plot_out:
        from dscrl.plots import episode_panels, save_episodes

        save_episodes(args.plot_out, episode_panels(records, paths, task.regions, panels),
                      suptitle=f"{cfg.task} ({column}, {args.episodes} episodes, seed {args.seed})")
    if args.clip_out:
        from dscrl.eval import success_flags
        from dscrl.plots import save_episode_clip

        k = args.clip_episode
        outcome = "success" if bool(success_flags(records)[2][k]) else "failure"
        title = f"{ROBOT_NAMES[cfg.robot]} {cfg.task}, {column} pair: {outcome}"
        steps = int(records["steps"][k])
        clip = save_episode_clip(args.clip_out, records["map", "mask"][k], records["map", "extent"][k],
                                 task.regions, records["plan"][k], paths[: steps + 1, k], title=title,
                                 control_period=env.control_period, robot_radius=task.robot_radius,
                                 max_frames=steps + 1, fps=round(1 / env.control_period),
                                 beside=frames[:steps] if frames else None)
        print(f"clip of episode {k} written to {clip}")
    robot = ROBOT_NAMES[cfg.robot]
    source = f"shipped pair {args.pretrained}" if args.pretrained else f"{column} pair"
    deployment = " + ".join([args.deployment, *args.add])
    print(f"{source}, {deployment} deployment, {args.episodes} held-out episodes (seed {args.seed}):")
    print(format_table({cfg.task: {column: EvalResult(**result.as_dict())}}, robot=robot))
    if not math.isnan(result.plan_segments_blocked):  # phi reads the subgoals; the robot drives the segments
        def share(value):
            return "-" if math.isnan(value) else f"{100 * value:.1f}%"

        print(f"plans with a segment inside the robot radius of an obstacle: {share(result.plan_segments_blocked)} "
              f"(collisions on them {share(result.collision_rate_blocked)}, on the others "
              f"{share(result.collision_rate_clear)})")
    return result


def _plot(argv):
    parser = argparse.ArgumentParser(prog="dscrl plot", description="Plot training curves (score against "
                                     "samples) of one or more runs from their CSV logs.")
    parser.add_argument("runs", nargs="+", help="run folders (each with a logs/ folder)")
    parser.add_argument("--scalar", default="train/success_rate", help="logged scalar (default: train/success_rate)")
    parser.add_argument("--out", default=None, help="output image (default: training_curves.png in the first run's "
                        "folder)")
    parser.add_argument("--title", default=None, help="the figure's title (default: the scalar against env samples)")
    parser.add_argument("--labels", nargs="+", default=None, help="one legend label per run, in order (default: "
                        "the fewest trailing parts of each run's path that tell the runs apart)")
    args = parser.parse_args(argv)
    if len({Path(r).resolve() for r in args.runs}) < len(args.runs):  # run_labels needs distinct folders
        raise SystemExit("dscrl plot: a run folder is given twice")
    if args.labels is not None and (len(args.labels) != len(args.runs) or len(set(args.labels)) < len(args.labels)):
        raise SystemExit(f"dscrl plot: --labels needs one distinct label per run ({len(args.runs)} runs, "
                         f"{len(args.labels)} labels, {len(set(args.labels))} distinct)")

    from dscrl.plots import plot_training_curves, run_labels

    for run in args.runs:
        scalars = Path(run) / "logs" / "scalars"
        if not Path(run).is_dir():
            raise SystemExit(f"dscrl plot: {run} is not a run folder (it does not exist)")
        if not (scalars / f"{args.scalar}.csv").exists():
            logged = sorted(str(f.relative_to(scalars).with_suffix("")) for f in scalars.rglob("*.csv"))
            hint = f"; it logs {', '.join(logged)}" if logged else "; it has no CSV logs"
            raise SystemExit(f"dscrl plot: {run} has no logged {args.scalar!r} (looked in {scalars}){hint}")
    out = args.out or Path(args.runs[0]) / "training_curves.png"
    labels = args.labels or run_labels(args.runs)
    path = plot_training_curves({label: Path(r) / "logs" for label, r in zip(labels, args.runs)}, args.scalar, out,
                                title=args.title)
    print(f"wrote {path}")
    return path


def _publish(argv):
    parser = argparse.ArgumentParser(prog="dscrl publish", description="Ship a finished two-stage run's unaligned "
                                     "and aligned pairs inside the package (dscrl/data/pretrained/, quantised; "
                                     "dscrl.pretrained), checked by evaluating both before and after quantisation.")
    parser.add_argument("run", help="the finished run folder (checkpoint.pt, planner_phi.pt, its random-goal controller)")
    parser.add_argument("--name", required=True, metavar="ROBOT/TASK", help="the shipped name, e.g. turtlebot3/loop")
    parser.add_argument("--episodes", type=int, default=200, help="held-out episodes of the check (default: 200)")
    parser.add_argument("--seed", type=int, default=10_000, help="held-out maps of the check (default: 10000)")
    parser.add_argument("--deployment", choices=("run", "paper", "full"), default="paper",
                        help="deployment of the check (default: paper, the plan as the planner gives it)")
    parser.add_argument("--no-check", dest="check", action="store_false", help="skip the check evaluations")
    args = parser.parse_args(argv)
    if args.episodes < 1:
        raise SystemExit(f"dscrl publish: --episodes must be >= 1, got {args.episodes}")

    from dscrl.pretrained import publish

    entry = publish(args.run, args.name, episodes=args.episodes, seed=args.seed, deployment=args.deployment,
                    check=args.check)
    print(json.dumps({args.name: entry}, indent=1))
    return entry


def _export(argv):
    from dscrl.deploy.cli import export_main

    return export_main(argv)


def _reproduce(argv):
    from dscrl.reproduce import reproduce_main

    return reproduce_main(argv)


COMMANDS = {
    "train": (_train, "train a planner and a controller together and evaluate them"),
    "eval": (_eval, "evaluate a trained run on held-out maps (SR, TtR)"),
    "plot": (_plot, "plot training curves from runs' logs"),
    "reproduce": (_reproduce, "run every step of a published table from its configs (resumable) and write it"),
    "publish": (_publish, "ship a finished run's pairs inside the package (quantised, checked)"),
    "export": (_export, "export a trained pair to ONNX (or torch.export) for a robot-side runtime"),
    "quickstart": (_quickstart, "small TurtleBot3 train + evaluate run (about 5 minutes on 2 quiet CPU cores)"),
}


def _one_line_errors(command, argv, name: str):
    """Runs ``command``; a problem with the user's input ends it with one line naming it."""
    from dscrl.checkpoint import CheckpointError
    from dscrl.recipes.config import ConfigError

    try:
        return command(argv)
    except (ConfigError, CheckpointError, FileNotFoundError) as problem:
        print(f"dscrl {name}: {problem}", file=sys.stderr)
        raise SystemExit(2) from None


def main(argv=None):
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] in ("-h", "--help") or argv[0] not in COMMANDS:
        lines = ["usage: dscrl <command> [options]   (dscrl <command> --help for its options)", "", "commands:"]
        lines += [f"  {name:<11} {text}" for name, (_, text) in COMMANDS.items()]
        print("\n".join(lines))
        if argv and argv[0] not in ("-h", "--help"):
            print(f"\ndscrl: unknown command {argv[0]!r}", file=sys.stderr)
            raise SystemExit(2)
        return 0
    command, _ = COMMANDS[argv[0]]
    keep_freed_memory()  # torch's CPU tensors reuse freed memory instead of page-faulting (dscrl.memory)
    _one_line_errors(command, argv[1:], argv[0])
    return 0  # the console script exits with main()'s value


if __name__ == "__main__":
    main()
