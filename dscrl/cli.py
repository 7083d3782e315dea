"""The ``dscrl`` command: ``dscrl train``, ``dscrl eval``, ``dscrl plot``, ``dscrl quickstart``.

``dscrl <command> --help`` explains every option. ``train`` runs the co-learning recipe
(``dscrl/recipes/colearn.py``); ``eval`` re-evaluates a run's checkpoint on held-out maps;
``plot`` redraws a run's training curves; ``quickstart`` is a small TurtleBot3 run, train and
evaluate end to end on 2 CPU cores, that prints the SR/TtR table and writes plots.
"""

from __future__ import annotations

import argparse
import csv
import json
import sys
from pathlib import Path

QUICKSTART_ARGS = [
    "--task", "sequence", "--robot", "turtlebot3", "--mode", "two-stage", "--loss", "stl",
    "--num-maps", "64", "--eval-maps", "200", "--eval-episodes", "200", "--num-envs", "256",
    "--planner-pretrain-steps", "1000", "--control-pretrain-frames", "1000000",
    "--iterations", "4", "--control-batches", "2", "--planner-updates", "1",
    "--out-dir", "outputs/quickstart",
]


def _train(argv):
    from dscrl.recipes.colearn import main, parse_config

    return main(parse_config(argv))


def _quickstart(argv):
    from dscrl.recipes.colearn import main, parse_config

    return main(parse_config(QUICKSTART_ARGS + list(argv)))


def _state_dict_from(path: str, key: str) -> dict:
    """The ``key`` entry of a saved checkpoint, or the file itself when it is a bare state_dict."""
    import torch

    if not Path(path).exists():
        raise SystemExit(f"dscrl eval: {path} does not exist")
    state = torch.load(path, weights_only=False)
    if isinstance(state, dict) and key in state:
        return state[key]
    if key == "planner" and isinstance(state, dict) and "actor" not in state:
        return state  # a bare PlanningPolicy state_dict (planner_best.pt, planner_phi.pt)
    found = f"keys: {sorted(state)[:6]}" if isinstance(state, dict) else f"a {type(state).__name__}"
    raise SystemExit(f"dscrl eval: {path} holds no {key!r} weights ({found})")


# `dscrl eval`'s deployment options, each the run's Config field of that name: (type or choices, lowest
# allowed value or None, help). They change how plans are deployed and the robot is driven, not the weights.
_DEPLOYMENT_OPTIONS = {
    "plan_clearance": (float, None, "metres beyond the robot radius every deployed subgoal keeps (default: the run's)"),
    "plan_segments": (int, None, "points inside every segment the deployed plan keeps clear (default: the run's)"),
    "plan_preferred_clearance": (float, None, "metres beyond the robot radius the deployed plan keeps where the map "
                                 "allows (default: the run's; see PlanningPolicy's preferred_clearance)"),
    "plan_candidates": (int, 1, "deploy the best of this many plans (the deterministic plan and samples, each "
                        "projected: BestOfNPlans) by min(exact phi, segment clearance); default: the run's, "
                        "1 = the planner alone"),
    "plan_candidate_segments": (int, None, "points inside every segment whose clearance the candidates' score reads "
                                "(default: the run's, 8; 0 = exact phi alone)"),
    "collision_monitor": (("on", "off"), None, "run the TurtleBot3 with or without the LiDAR collision monitor "
                          "(default: as trained)"),
    "collision_monitor_margin": (float, None, "metres beyond the robot radius the monitor keeps LiDAR hit points "
                                 "(default: the run's)"),
    "collision_monitor_steer": (("on", "off"), None, "let the monitor turn the command too, not only slow it: the "
                                "admissible command closest to the controller's (default: the run's)"),
    "forward_only": (("on", "off"), None, "bound the TurtleBot3's forward speed to [0, max] (default: as trained; a "
                     "controller is best evaluated as it was trained)"),
    "plan_refine_steps": (int, 0, "refine deployed plans whose exact phi is below the margin by this many Adam steps "
                          "on phi (RefinedPlans; 0: off; default: the run's)"),
    "plan_refine_segments": (int, 0, "refine min(phi, clearance at this many points inside every segment) instead of "
                             "phi alone (0: phi alone; default: the run's)"),
    "plan_min_room": (float, 0, "replan a deployed plan that passes closer than this to an obstacle (metres beyond "
                      "the robot radius) on the map with that passage closed (WidePassagePlans; 0: off; default: "
                      "the run's)"),
    "plan_replan_rounds": (int, 1, "passages closed one after the other per plan (default: the run's, 2)"),
    "control_actions": (("mean", "sample"), None, "drive the robot with the controller's mean action or a sample "
                        "from its distribution (a sampling controller is not held in place by the collision "
                        "monitor; default: the run's)"),
}


def _eval_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="dscrl eval", description="Evaluate a run's checkpoint: SR, TtR and "
                                     "mean robustness over one episode per held-out map (paper section 5-B).")
    parser.add_argument("run", help="the run folder (its checkpoint.pt is loaded)")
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
    for name, (kind, _, text) in _DEPLOYMENT_OPTIONS.items():
        flag = "--" + name.replace("_", "-")
        if isinstance(kind, tuple):
            parser.add_argument(flag, choices=kind, default=None, help=text)
        else:
            parser.add_argument(flag, type=kind, default=None, help=text)
    parser.add_argument("--json-out", default=None, help="also write the metrics to this JSON file")
    parser.add_argument("--episodes-out", default=None, help="also write one CSV row per episode (success, "
                        "collision, robustness, steps, seconds), for comparing two evaluations episode by episode")
    parser.add_argument("--plot-out", default=None, help="also draw the first 8 episodes (map, regions, plan, "
                        "executed trajectory) to this image")
    return parser


def _eval(argv):
    args = _eval_parser().parse_args(argv)

    import torch

    from dscrl.eval import EvalResult, episode_outcomes, format_table, run_episodes, summarize
    from dscrl.planner import plan_score
    from dscrl.recipes.colearn import config_from_checkpoint, deployed_planner, held_out_pair, load_planner

    state = torch.load(Path(args.run) / "checkpoint.pt", weights_only=False)
    cfg = config_from_checkpoint(state)
    for name, (kind, lowest, _) in _DEPLOYMENT_OPTIONS.items():
        value = getattr(args, name)
        if value is None:
            continue
        if lowest is not None and value < lowest:
            raise SystemExit(f"dscrl eval: --{name.replace('_', '-')} must be >= {lowest}, got {value}")
        setattr(cfg, name, value == "on" if kind == ("on", "off") else value)
    try:
        task, env, planner, actor = held_out_pair(args.run, cfg, state, args.episodes, args.seed, args.unaligned)
    except FileNotFoundError as missing:
        raise SystemExit(f"dscrl eval --unaligned: {missing}") from None
    if args.planner_checkpoint:
        planner = load_planner(cfg, task, _state_dict_from(args.planner_checkpoint, "planner"))
    if args.control_checkpoint:
        actor.load_state_dict(_state_dict_from(args.control_checkpoint, "actor"))

    panels = 8 if args.plot_out else 0
    records, paths = run_episodes(env, deployed_planner(cfg, planner, task, args.seed), actor,
                                  cfg.subgoal_budget, plan_score(task), trajectories=min(panels, args.episodes),
                                  progress=True, sample_actions=cfg.control_actions == "sample", seed=args.seed)
    result = summarize(records, env.control_period)
    print(json.dumps(result.as_dict(), indent=2))
    if args.json_out:
        Path(args.json_out).write_text(json.dumps(result.as_dict(), indent=2))
    if args.episodes_out:
        rows = episode_outcomes(records, env.control_period)
        with open(args.episodes_out, "w", newline="") as out:
            writer = csv.DictWriter(out, fieldnames=list(rows[0]))
            writer.writeheader()
            writer.writerows(rows)
    column = "unaligned" if args.unaligned else "aligned"
    if args.plot_out:
        from dscrl.plots import episode_panels, save_episodes

        save_episodes(args.plot_out, episode_panels(records, paths, task.regions, panels),
                      suptitle=f"{cfg.task} ({column}, {args.episodes} episodes, seed {args.seed})")
    print(format_table({cfg.task: {column: EvalResult(**result.as_dict())}}))
    return result


def _plot(argv):
    parser = argparse.ArgumentParser(prog="dscrl plot", description="Plot training curves (score against "
                                     "samples) of one or more runs from their CSV logs.")
    parser.add_argument("runs", nargs="+", help="run folders (each with a logs/ folder)")
    parser.add_argument("--scalar", default="train/success_rate", help="logged scalar (default: train/success_rate)")
    parser.add_argument("--out", default="training_curves.png", help="output image (default: training_curves.png)")
    args = parser.parse_args(argv)

    from dscrl.plots import plot_training_curves

    path = plot_training_curves({Path(r).name: Path(r) / "logs" for r in args.runs}, args.scalar, args.out)
    print(f"wrote {path}")
    return path


COMMANDS = {
    "train": (_train, "train a planner and a controller together and evaluate them"),
    "eval": (_eval, "evaluate a trained run on held-out maps (SR, TtR)"),
    "plot": (_plot, "plot training curves from runs' logs"),
    "quickstart": (_quickstart, "small TurtleBot3 train + evaluate run (about 15 minutes on 2 CPU cores)"),
}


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
    command(argv[1:])
    return 0  # the console script exits with main()'s value


if __name__ == "__main__":
    main()
