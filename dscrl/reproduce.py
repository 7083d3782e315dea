"""``dscrl reproduce TABLE --robot ROBOT``: every step of a published table, resumable, from configs.

A table is a list of steps, each a ``dscrl train`` run from a config file in ``configs/`` or a
``dscrl eval`` of such a run (the Doggo's random-goal controller is a run of
``examples/train_doggo_controller.py`` with the options of ``configs/table1/doggo/controller.yaml``,
then its 1,000-episode evaluation). A step whose output exists is skipped; a train step interrupted
half-way is resumed from its checkpoint (``--resume``), so the command can be run again after any
interruption and picks up where it stopped. The figures are written as JSON rows, one per cell
(``table1_<robot>.json``), and the markdown table is generated from them (``table1_<robot>.md``),
so the two never disagree.

Table I (paper section 5-B): per task, the *unaligned* pair (the planner trained on phi alone and
the controller trained on random goals) and the *aligned* pair (after alignment), each evaluated on
1,000 held-out maps (seed 10000) under two deployments: ``paper`` (the plan as the planner gives
it) and ``full`` (this project's additions, :data:`dscrl.planner.deployment.ADDITIONS`).

Table III (paper section 5-C, "End-to-End Training"): per task and planner loss (``stl``: eq. 4,
``rs``: eq. 5, ``rm``: the reward machine), ``--seeds`` runs from scratch (``--mode colearn``,
``configs/table3/<robot>/<loss>_<task>.yaml``). Each run trains in chunks of the config's
``iterations``; after every chunk the run's own evaluation gives the held-out SR (its config
deploys the plan as the planner gives it), appended to ``heldout.csv`` in the run folder, and the
run stops once that SR first comes within 5% (relative) of the task's Table I figure, or at
``--max-samples`` env transitions. The samples counted are the paper's: every env transition the
run collected (the recipe's ``frames`` counter, the x axis of its logs). A table cell is the mean
+- std over the converged seeds, a dash where none converged.

Fig. 4 (paper section 5-C, "Two-Stage Training"): Table I's unaligned pairs of Cover and Loop
aligned with each loss (``configs/fig4/<robot>/<loss>_<task>.yaml``), ``--seeds`` runs each, and
their SR against env transitions drawn by :func:`dscrl.plots.plot_alignment_curves`.

The MILP comparison (paper section 5-E): one run of ``examples/milp_comparison.py`` per config of
``configs/milp/<robot>/`` (stlpy's encoding of the Loop task solved by HiGHS, the ``milp`` extra):
solve time against T beside the planner's latency, and the MILP's paths tracked by a trained
pair's controller beside its planner; the script keeps each solve as it ends, so a rerun resumes.

The Table I figure a target or a level comes from is the ``table1_<robot>.json`` of this project's
run (``--table1-json``, default ``<--table1-dir>/table1_<robot>.json``), its ``aligned`` /
``unaligned`` rows of the ``--target-deployment``; without that file, the paper's Table I
(``configs/table3/<robot>/paper_table1.json``).
"""

from __future__ import annotations

import argparse
import csv
import importlib.util
import json
import math
import statistics
from pathlib import Path

import yaml
from tqdm.auto import tqdm

from dscrl.eval import ROBOT_NAMES
from dscrl.provenance import git_commit
from dscrl.recipes.config import yaml_problem
from dscrl.tasks import TASK_NAMES

CONFIGS = Path(__file__).resolve().parents[1] / "configs"
DOGGO_CONTROLLER_SCRIPT = CONFIGS.parent / "examples" / "train_doggo_controller.py"
MILP_SCRIPT = CONFIGS.parent / "examples" / "milp_comparison.py"
DEPLOYMENTS = ("paper", "full")
LOSSES = ("stl", "rs", "rm")
# A variant is a loss run with an addition the paper does not have, in rows of its own beside the
# loss's: config ``<variant>_<task>.yaml`` (its ``loss`` is the variant's base loss).
VARIANTS = {"stl_phi": "stl"}
LOSS_NAMES = {"stl": "Ours (eq. 4)", "rs": "RS (eq. 5)", "rm": "RM",
              "stl_phi": "Ours (eq. 4) + phi steps"}
ROWS = LOSSES + tuple(VARIANTS)  # the order of a table's columns
PAPER_TASKS = ("cover", "loop")  # the tasks of the paper's Table III and Fig. 4
TOLERANCE = 0.05  # "near Table I (+-5%)": relative to the Table I SR
HELDOUT = "heldout.csv"  # a Table III run's held-out SR after every chunk: frames, success_rate, wall_clock_s
LOGGED_HELDOUT = "eval/success_rate"  # held-out SR the recipe logs itself during training, where it does
COLUMNS = {"unaligned": "SR without alignment", "aligned": "SR with alignment"}




def table1_steps(robot: str, tasks, out: Path, overrides=(), episodes: int = 1000, seed: int = 10_000,
                 controller_seeds: int = 1) -> list[dict]:
    """Table I's steps for ``robot``: the random-goal controller (``configs/table1/<robot>/controller.yaml``),
    one training run per task from it (``configs/table1/<robot>/<task>.yaml``), then evaluations of
    both pairs under both deployments. With ``controller_seeds`` > 1 (TurtleBot3) the controller is
    trained with seeds 0..N-1 and the tasks start from the one :func:`select_controller` keeps."""
    controller = out / "controller"
    if robot == "doggo":  # the gait controller's own PPO script (docs/doggo_controller.md)
        steps = [{"name": "train the random-goal controller", "kind": "script", "run": controller,
                  "done": controller / "results.json", "script": DOGGO_CONTROLLER_SCRIPT,
                  "argv": ["--out", str(controller), *script_options(CONFIGS / "table1" / robot / "controller.yaml")],
                  "eval_argv": ["--eval", str(controller / "controller.pt"), "--episodes", str(episodes),
                                "--no-progress", "--json-out", str(controller / "results.json")]}]
        control = controller / "controller.pt"
    else:
        runs = [controller] + [out / f"controller_seed{k}" for k in range(1, controller_seeds)]
        steps = [{"name": "train the random-goal controller" + (f" (seed {k})" if controller_seeds > 1 else ""),
                  "kind": "train", "run": run, "done": run / "results.json",
                  "argv": ["--config", str(CONFIGS / "table1" / robot / "controller.yaml"), "--out-dir", str(run),
                           *(["--seed", str(k)] if k else []), *overrides]} for k, run in enumerate(runs)]
        control = out / SELECTED_CONTROLLER if controller_seeds > 1 else controller / "control_random_goals.pt"
        if controller_seeds > 1:
            steps.append({"name": "keep the controller that follows random goals best", "kind": "select",
                          "runs": runs, "done": control.with_suffix(".json"), "out": control})
    for task in tasks:
        config = CONFIGS / "table1" / robot / f"{task}.yaml"
        if not config.exists():
            raise FileNotFoundError(f"no config for Table I {robot}/{task}: {config}")
        run = out / task
        steps.append({"name": f"train {task}", "kind": "train", "run": run, "done": run / "results.json",
                      "argv": ["--config", str(config), "--out-dir", str(run), "--control-checkpoint",
                               str(control), *overrides]})
        for deployment in DEPLOYMENTS:  # the paper's first: a run cut short has its rows
            for column in COLUMNS:
                result = run / f"eval_{column}_{deployment}.json"
                episodes_csv = result.with_suffix(".csv")  # per episode: TtR on the two columns' common successes
                argv = [str(run), "--episodes", str(episodes), "--seed", str(seed), "--deployment", deployment,
                        "--json-out", str(result), "--episodes-out", str(episodes_csv)] + \
                    (["--unaligned"] if column == "unaligned" else [])
                steps.append({"name": f"eval {task} {column} {deployment}", "kind": "eval", "done": result,
                              "episodes_out": episodes_csv, "argv": argv,
                              "row": {"table": "table1", "robot": robot, "deployment": deployment, "task": task,
                                      "column": column, "episodes": episodes, "seed": seed}})
    return steps


def ablation_steps(robot: str, tasks, table1_dir: Path, episodes: int = 1000, seed: int = 10_000) -> list[dict]:
    """Table I's trained pairs (``table1_dir/<task>``) under the paper's deployment with each of this
    project's additions switched on alone (``dscrl eval --deployment paper --add NAME``), beside
    Table I's own paper and full evaluations (run first where missing)."""
    from dscrl.planner.deployment import ADDITIONS, WHEELED_ONLY

    additions = [a for a in ADDITIONS if robot == "turtlebot3" or a not in WHEELED_ONLY]
    steps = []
    for task in tasks:
        run = table1_dir / task
        if not (run / "results.json").exists():
            raise FileNotFoundError(f"the ablation evaluates Table I's trained {task} pair: {run} has no finished run "
                                    f"(dscrl reproduce table1 --robot {robot} first)")
        for column in COLUMNS:
            for deployment in ("paper", *(f"paper + {a}" for a in additions), "full"):
                base, *added = deployment.split(" + ")
                name = deployment.replace(" + ", "_")
                result = run / f"eval_{column}_{name}.json"
                argv = [str(run), "--episodes", str(episodes), "--seed", str(seed), "--deployment", base,
                        "--json-out", str(result)] + [f"--add={a}" for a in added] + (
                        ["--unaligned"] if column == "unaligned" else [])
                steps.append({"name": f"eval {task} {column} {deployment}", "kind": "eval", "done": result,
                              "argv": argv, "row": {"table": "ablation", "robot": robot, "deployment": deployment,
                                                    "task": task, "column": column, "episodes": episodes,
                                                    "seed": seed}})
    return steps


def ablation_markdown(rows: list[dict]) -> str:
    """One table: per task, the paper's deployment, then each addition alone, then all of them."""
    robot = ROBOT_NAMES.get(rows[0]["robot"], rows[0]["robot"]) if rows else "?"
    out = [f"**{robot}: Table I's pairs under the paper's deployment, each addition alone, and all of them**", "",
           "| task | deployment | SR without alignment | SR with alignment | TtR without (s) | TtR with (s) | episodes |",
           "|---|---|---|---|---|---|---|"]
    cells = {(r["task"], r["deployment"], r["column"]): r for r in rows}
    for task, deployment in dict.fromkeys((r["task"], r["deployment"]) for r in rows):
        u, a = cells.get((task, deployment, "unaligned")), cells.get((task, deployment, "aligned"))
        label = "full (all additions)" if deployment == "full" else deployment
        out.append(f"| {task} | {label} | {_cell(u, 'sr', True)} | {_cell(a, 'sr', True)} | {_cell(u, 'ttr_s', False)} | "
                   f"{_cell(a, 'ttr_s', False)} | {(a or u)['episodes']} |")
    return "\n".join(out) + "\n"


def _cell(row, key, percent):
    if row is None or row.get(key) is None or row[key] != row[key]:
        return "-"
    return f"{100 * row[key]:.1f}%" if percent else f"{row[key]:.2f}"


def script_option_values(path: Path, required: bool = False) -> dict:
    """A script's config file: its ``options:`` mapping of the script's options to values
    (``required``: a file without one is refused, not read as no options). Problems are a
    ValueError naming the file."""
    try:
        data = yaml.safe_load(Path(path).read_text()) or {}
    except OSError as unreadable:
        raise ValueError(f"{path}: cannot be read ({unreadable.strerror or unreadable})") from None
    except yaml.YAMLError as bad:
        raise ValueError(f"{path}: not valid YAML{yaml_problem(bad)}") from None
    options = data.get("options", None if required else {}) if isinstance(data, dict) else None
    if not isinstance(options, dict):
        raise ValueError(f"{path}: 'options' must map the script's options to values")
    return options


def script_options(path: Path) -> list[str]:
    """A script's config file (``options:``, a mapping of the script's options) as its argv."""
    argv = []
    for name, value in script_option_values(path).items():
        flag = "--" + str(name).replace("_", "-")
        if value is True:
            argv.append(flag)
        elif value is not False:
            argv += [flag, *(map(str, value) if isinstance(value, list) else [str(value)])]
    return argv


def _script_main(path: Path):
    """``main`` of an example script of the repository, loaded from its file."""
    spec = importlib.util.spec_from_file_location(path.stem, path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module.main


SELECTED_CONTROLLER = "controller_selected.pt"
FOLLOW_RATE = "pretrain/control_follow_rate"  # the scalar the recipe logs in the controller's pre-training
FOLLOW_RATE_LOG = Path("logs") / "scalars" / f"{FOLLOW_RATE}.csv"


def follow_rate_score(run: Path, last: int = 20) -> float:
    """How well a random-goal controller run follows its subgoals at the end of training: the mean of
    the last ``last`` batches' logged follow rate (``logs/scalars/pretrain/control_follow_rate.csv``,
    the share of episodes that reach every subgoal). Uses the controller's own training episodes,
    nothing of the tasks' held-out maps."""
    from dscrl.plots import read_scalar

    path = Path(run) / FOLLOW_RATE_LOG
    if not path.exists():
        raise FileNotFoundError(f"{run} has no follow-rate log ({FOLLOW_RATE_LOG}): not a finished controller run")
    _, values = read_scalar(Path(run) / "logs", FOLLOW_RATE)
    if not len(values):
        raise ValueError(f"{path} is empty")
    return float(values[-last:].mean())


def select_controller(runs, out: Path, last: int = 20) -> dict:
    """Copies the ``control_random_goals.pt`` of the run in ``runs`` with the highest
    :func:`follow_rate_score` (over its last ``last`` batches) to ``out`` (atomically) and writes ``out`` with suffix ``.json``:
    every run's score and the one kept. One training run of the controller differs from another of
    the same config by up to 44 points of task SR (``docs/results.md``), and its follow rate on random
    goals ranks them as their task SR does."""
    from dscrl.pretrained import save_bytes_atomic

    scores = {str(run): follow_rate_score(run, last) for run in runs}
    chosen = max(scores, key=scores.get)
    save_bytes_atomic(Path(out), (Path(chosen) / "control_random_goals.pt").read_bytes())
    record = {"scores": scores, "chosen": chosen, "score": f"mean follow rate, last {last} training batches"}
    save_bytes_atomic(Path(out).with_suffix(".json"), (json.dumps(record, indent=1) + "\n").encode())
    return record


def threads_option(overrides) -> list[str]:
    """``["--threads", N]`` where the train options ``overrides`` set torch's threads, else ``[]``:
    what :func:`run_steps` gives the evaluations, so that they run on the threads the training
    runs were given."""
    probe = argparse.ArgumentParser(add_help=False)
    probe.add_argument("--threads", default=None)
    known, _ = probe.parse_known_args(list(overrides))
    return [] if known.threads is None else ["--threads", known.threads]


def run_steps(steps: list[dict], eval_options=()) -> None:
    """Runs the steps not yet done, in order; a train step with a checkpoint resumes; each
    evaluation gets ``eval_options`` after its own (:func:`threads_option`)."""
    from dscrl.cli import _eval, _train

    from dscrl.recipes.build import forget_held_out_pools

    todo = [step for step in steps if not Path(step["done"]).exists()]
    for index, step in enumerate(tqdm(todo, desc="reproduce", unit="step")):
        print(f"step: {step['name']}")
        resume = ["--resume"] if "run" in step and (Path(step["run"]) / "checkpoint.pt").exists() else []
        if step["kind"] == "train":
            _train(step["argv"] + resume)
        elif step["kind"] == "select":
            chosen = select_controller(step["runs"], step["out"])
            print(f"kept the controller of {chosen['chosen']} (follow rate {chosen['scores'][chosen['chosen']]:.3f})")
        elif step["kind"] == "script":  # train, then evaluate into the step's "done" file
            main = _script_main(step["script"])
            main(step["argv"] + resume)
            if "eval_argv" in step:
                main(step["eval_argv"])
        else:
            _eval(step["argv"] + list(eval_options))
            following = todo[index + 1] if index + 1 < len(todo) else None
            if following is None or following["kind"] != "eval" or following["row"]["task"] != step["row"]["task"]:
                forget_held_out_pools()  # the task's held-out maps are not evaluated on again


def milp_steps(robot: str, out: Path) -> list[dict]:
    """One run of ``examples/milp_comparison.py`` per config of ``configs/milp/<robot>/`` (the script
    keeps every solve as it ends, so a rerun picks up where an interrupted one stopped)."""
    configs = sorted((CONFIGS / "milp" / robot).glob("*.yaml"))
    if not configs:
        raise FileNotFoundError(f"no MILP configs for {robot} in {CONFIGS / 'milp' / robot}")
    return [{"name": f"MILP comparison, {config.stem}", "kind": "script", "script": MILP_SCRIPT,
             "argv": ["--config", str(config), "--out", str(out / f"milp_{config.stem}.json")],
             "done": out / f"milp_{config.stem}.json", "config": config} for config in configs]


def milp_rows(steps: list[dict]) -> list[dict]:
    """A row per finished config: its figures (the script's JSON) and its tables (the script's markdown)."""
    rows = []
    for step in steps:
        done = Path(step["done"])
        if done.exists():
            report, table = json.loads(done.read_text()), done.with_suffix(".md")
            rows.append({"task": "loop", "variant": step["config"].stem, "config": str(step["config"].relative_to(CONFIGS.parent)),
                         "commit": report.get("commit"), "report": report,
                         "table_md": table.read_text() if table.exists() else ""})
    return rows


def milp_markdown(rows: list[dict]) -> str:
    if not rows:
        return "No MILP configuration has finished yet.\n"
    return "\n".join(f"`{row['config']}` (commit {row['commit']}):\n\n{row['table_md']}" for row in rows)


def table1_rows(steps: list[dict], commit: str) -> list[dict]:
    """A row per finished evaluation step (one not run yet, under ``--report-only``, has none), with the
    commit its evaluation ran at (``commit``, the table's, for an evaluation file that does not say).
    Where both columns of a task and deployment kept their episodes (``episodes_out``), each of the two
    rows also has ``ttr_common_s``, its TtR on the ``common_successes`` episodes both pairs succeed on
    (:func:`dscrl.eval.paired_time_to_reach`)."""
    from dscrl.eval import paired_time_to_reach, read_episode_outcomes

    rows, kept = [], {}  # kept: (task, deployment) -> {column: (row, its episodes)}
    for step in steps:
        if step["kind"] != "eval" or not Path(step["done"]).exists():
            continue
        result = json.loads(Path(step["done"]).read_text())
        row = {**step["row"], "sr": result["success_rate"], "ttr_s": result["time_to_reach"],
               "collision_rate": result["collision_rate"], "plan_satisfaction": result["plan_satisfaction"],
               "commit": result.get("commit", commit)}  # the evaluation's own commit where it recorded one
        rows.append(row)
        if step.get("episodes_out") and Path(step["episodes_out"]).exists():
            kept.setdefault((row["task"], row["deployment"]), {})[row["column"]] = \
                (row, read_episode_outcomes(step["episodes_out"]))
    for pair in kept.values():
        if set(pair) == set(COLUMNS):
            (u, u_episodes), (a, a_episodes) = pair["unaligned"], pair["aligned"]
            u["ttr_common_s"], a["ttr_common_s"], n = paired_time_to_reach(u_episodes, a_episodes)
            u["common_successes"] = a["common_successes"] = n
    return rows


def table1_markdown(rows: list[dict]) -> str:
    """The markdown of Table I from its JSON rows: one table per deployment, the paper's first."""
    robot = ROBOT_NAMES.get(rows[0]["robot"], rows[0]["robot"]) if rows else "?"
    out = []
    for deployment in DEPLOYMENTS:
        cells = {(r["task"], r["column"]): r for r in rows if r["deployment"] == deployment}
        if not cells:
            continue
        title = ("the paper's deployment (the plan as the planner gives it)" if deployment == "paper" else
                 "the full deployment (clearance projection, best of 8 plans, refinement, replanning round tight "
                 "passages" + (", steering collision monitor)" if rows[0]["robot"] == "turtlebot3" else ")"))
        common = any("ttr_common_s" in row for row in cells.values())  # the column where episodes were kept
        out += [f"**{robot}, {title}**", "",
                "| task | SR without alignment | SR with alignment | TtR without (s) | TtR with (s) | "
                + ("TtR on the episodes both succeed on, without / with (s) | " if common else "")
                + "plans with phi > 0, without / with | collisions, without / with | episodes |",
                "|---|---|---|---|---|---|---|---|" + ("---|" if common else "")]
        for task in dict.fromkeys(task for task, _ in cells):
            u, a = cells.get((task, "unaligned")), cells.get((task, "aligned"))

            episodes = (a or u)["episodes"]
            paired = (f"{_cell(u, 'ttr_common_s', False)} / {_cell(a, 'ttr_common_s', False)} "
                      f"({(a or u).get('common_successes', '-')} episodes) | " if common else "")
            out.append(f"| {task} | {_cell(u, 'sr', True)} | {_cell(a, 'sr', True)} | {_cell(u, 'ttr_s', False)} | "
                       f"{_cell(a, 'ttr_s', False)} | {paired}{_cell(u, 'plan_satisfaction', True)} / "
                       f"{_cell(a, 'plan_satisfaction', True)} | {_cell(u, 'collision_rate', True)} / "
                       f"{_cell(a, 'collision_rate', True)} | {episodes} |")
        out.append("")
    return "\n".join(out)


# ---------------------------------------------------------------------- Table III and Fig. 4
def table1_levels(robot: str, task: str, table1_json=None, deployment: str = "paper") -> dict:
    """``{"unaligned": sr, "aligned": sr, "source": ...}`` of ``task``: from this project's Table I
    JSON rows (``table1_json``, the ``deployment`` rows) when the file exists and holds the task,
    else from the paper's Table I (``configs/table3/<robot>/paper_table1.json``)."""
    if table1_json is not None and Path(table1_json).exists():
        rows = [r for r in json.loads(Path(table1_json).read_text())
                if r.get("task") == task and r.get("deployment") == deployment and r.get("robot") == robot]
        levels = {r["column"]: float(r["sr"]) for r in rows if r.get("column") in COLUMNS}
        if "aligned" in levels:
            return {**levels, "source": f"{Path(table1_json).name} ({deployment} deployment)"}
    paper = CONFIGS / "table3" / robot / "paper_table1.json"
    if not paper.exists():
        raise FileNotFoundError(f"no Table I figures for {robot}/{task}: neither {table1_json} nor {paper}")
    figures = json.loads(paper.read_text())["sr"]
    if task not in figures:
        raise FileNotFoundError(f"{paper} has no Table I figure for {task}")
    return {**figures[task], "source": "the paper's Table I"}


def samples_to_target(samples, success_rate, target: float, tolerance: float = TOLERANCE,
                      max_samples: float = math.inf) -> float:
    """The first sample count at which held-out SR comes within ``tolerance`` (relative) of
    ``target`` (SR >= (1 - tolerance) * target; above the target counts too), at or before
    ``max_samples``; ``nan`` if it never does (the paper's dash, Table III)."""
    if len(samples) != len(success_rate):
        raise ValueError(f"samples and success_rate differ in length: {len(samples)} and {len(success_rate)}")
    if not 0 < target <= 1:
        raise ValueError(f"the target SR must be in (0, 1], got {target}")
    for n, sr in sorted(zip(samples, success_rate)):
        if n > max_samples:
            break
        if sr >= (1 - tolerance) * target:
            return float(n)
    return math.nan


def _chunks(run: Path) -> list[dict]:
    """The rows of a run's ``heldout.csv``: one per finished chunk (iteration, frames, success_rate,
    wall_clock_s, the run's cumulative training time)."""
    file = run / HELDOUT
    if not file.exists():
        return []
    with open(file) as handle:
        return [{k: float(v) for k, v in row.items()} for row in csv.DictReader(handle)]


def heldout_curve(run) -> tuple[list, list, list]:
    """``(samples, success_rate, wall_clock_s)`` of a run's held-out SR along training: the recipe's
    own logged ``eval/success_rate`` where it logs one (finer: every few iterations), else the
    ``heldout.csv`` that :func:`train_until_converged` writes after every chunk. The wall clock is
    the run's cumulative training time at each point, read from ``heldout.csv`` (at the first chunk
    that ended at or after the point; nan where it has none)."""
    run = Path(run)
    chunks = _chunks(run)

    def clock(samples: float) -> float:
        return next((c["wall_clock_s"] for c in chunks if c["frames"] >= samples), math.nan)

    logged = run / "logs" / "scalars" / f"{LOGGED_HELDOUT}.csv"
    if logged.exists():
        from dscrl.plots import read_scalar

        samples, sr = read_scalar(run / "logs", LOGGED_HELDOUT)
        return [float(s) for s in samples], [float(v) for v in sr], [clock(float(s)) for s in samples]
    return [c["frames"] for c in chunks], [c["success_rate"] for c in chunks], [c["wall_clock_s"] for c in chunks]


def _append_chunk(run: Path, report: dict, wall_clock_s: float) -> None:
    file = run / HELDOUT
    new = not file.exists()
    with open(file, "a", newline="") as handle:
        writer = csv.writer(handle)
        if new:
            writer.writerow(["iteration", "frames", "success_rate", "wall_clock_s"])
        writer.writerow([report["iteration"], report["frames"], report["results"]["aligned"]["success_rate"],
                         wall_clock_s])


def train_until_converged(run: Path, argv: list, target: float, chunk: int, max_samples: float,
                          tolerance: float = TOLERANCE, train: bool = True) -> dict:
    """Trains the run of ``argv`` (``dscrl train`` options) in chunks of ``chunk`` alignment
    iterations, each ending in the run's held-out evaluation (a row of ``heldout.csv``), until
    held-out SR is within ``tolerance`` of ``target`` or ``max_samples`` transitions are spent.
    Interrupted, it resumes from the run's checkpoint and its ``heldout.csv``; a chunk trained but
    not yet recorded is recorded from its ``results.json``; a run that gave up at a smaller
    ``max_samples`` (or another target) trains on from where it stopped. Returns (and writes as ``table3.json``)
    ``{"converged", "samples", "samples_run", "wall_clock_s", "target", ...}``. With ``train=False``
    nothing is trained: the outcome of the run as it is, ``"finished": False`` (and no
    ``table3.json``) where it has neither converged nor spent ``max_samples``."""
    from dscrl.cli import _train

    if chunk < 1:
        raise ValueError(f"a chunk must hold at least one iteration, got {chunk}")
    run = Path(run)
    done = run / "table3.json"
    if done.exists():
        outcome = json.loads(done.read_text())
        # a run that gave up below a larger budget trains on; a converged one, or one asked the same, answers
        if outcome["converged"] or (outcome["max_samples"] >= max_samples and outcome["target"] == target) \
                or not train:
            return outcome
        done.unlink()
    results = run / "results.json"
    while True:
        chunks = _chunks(run)
        recorded = chunks[-1] if chunks else {"iteration": 0.0, "frames": 0.0, "wall_clock_s": 0.0}
        report = json.loads(results.read_text()) if results.exists() else None
        if report and report["iteration"] > recorded["iteration"] and train:  # trained, not recorded (a kill between)
            _append_chunk(run, report, recorded["wall_clock_s"] + report["wall_clock_s"])
            continue
        samples, sr, wall = heldout_curve(run)
        converged_at = samples_to_target(samples, sr, target, tolerance, max_samples)
        if converged_at == converged_at or recorded["frames"] >= max_samples or not train:
            break
        resume = ["--resume"] if (run / "checkpoint.pt").exists() else []
        _train(argv + ["--iterations", str(int(recorded["iteration"]) + chunk)] + resume)
    converged = converged_at == converged_at
    outcome = {"converged": converged, "samples": converged_at if converged else None,
               "samples_run": recorded["frames"],
               "wall_clock_s": wall[samples.index(converged_at)] if converged else recorded["wall_clock_s"],
               "target": target, "tolerance": tolerance, "max_samples": max_samples}
    if not converged and recorded["frames"] < max_samples:  # only without training: the run goes on later
        return {**outcome, "finished": False}
    done.write_text(json.dumps(outcome, indent=1))
    return outcome


def table3_runs(robot: str, tasks, seeds: int, out: Path, overrides=(), losses=None) -> list[dict]:
    """Table III's runs: per task, loss (``losses``; default: the three and the variants that have a
    config) and seed, a from-scratch run of ``configs/table3/<robot>/<loss>_<task>.yaml`` in
    ``out/<task>/<loss>/seed<k>``."""
    return [spec for task in tasks
            for spec in _seed_runs("table3", "Table III", robot, task, seeds, out, overrides, losses)]


def _seed_runs(folder: str, title: str, robot: str, task: str, seeds: int, out: Path, extra,
               losses=None) -> list[dict]:
    """Per loss (``losses``, in table order; default: :data:`LOSSES` and the variants with a config
    here) and seed, the run of ``configs/<folder>/<robot>/<loss>_<task>.yaml`` in
    ``out/<task>/<loss>/seed<k>``: its ``dscrl train`` argv (``extra`` options last)."""
    def config_of(loss):
        return CONFIGS / folder / robot / f"{loss}_{task}.yaml"

    if losses is None:
        losses = LOSSES + tuple(v for v in VARIANTS if config_of(v).exists())
    unknown = [loss for loss in losses if loss not in ROWS]
    if unknown:
        raise ValueError(f"unknown loss {unknown[0]!r}: one of {', '.join(ROWS)}")
    runs = []
    for loss in (loss for loss in ROWS if loss in losses):
        config = config_of(loss)
        if not config.exists():
            raise FileNotFoundError(f"no config for {title} {robot}/{task}/{loss}: {config}")
        for seed in range(seeds):
            run = out / task / loss / f"seed{seed}"
            runs.append({"task": task, "loss": loss, "seed": seed, "run": run,
                         "argv": ["--config", str(config), "--out-dir", str(run), "--seed", str(seed), *extra]})
    return runs


def _finite(value) -> bool:
    return value is not None and math.isfinite(float(value))


def table3_rows(robot: str, outcomes: dict, targets: dict, commit: str) -> list[dict]:
    """One JSON row per (task, loss) from ``outcomes[(task, loss)]``, a list of per-seed
    :func:`train_until_converged` results: samples mean +- std over the converged seeds (None where
    none converged), the number converged, the mean wall clock to convergence, and the longest wall
    clock any seed ran (what a cell no seed converged in cost)."""
    rows = []
    for (task, loss), seeds in outcomes.items():
        hit = [s for s in seeds if s["converged"]]
        samples = [float(s["samples"]) for s in hit]
        clocks = [float(s["wall_clock_s"]) for s in hit if _finite(s["wall_clock_s"])]
        spent = [float(s["wall_clock_s"]) for s in seeds if _finite(s["wall_clock_s"])]
        rows.append({"table": "table3", "robot": robot, "task": task, "loss": loss, "seeds": len(seeds),
                     "converged": len(hit), "unfinished": sum(not s.get("finished", True) for s in seeds),
                     "samples_mean": statistics.fmean(samples) if samples else None,
                     "samples_std": statistics.pstdev(samples) if len(samples) > 1 else (0.0 if samples else None),
                     "wall_clock_s_mean": statistics.fmean(clocks) if clocks else None,
                     "wall_clock_s_run_max": max(spent) if spent else None,
                     "samples_run_max": max(float(s["samples_run"]) for s in seeds) if seeds else 0.0,
                     "samples_run_min": min(float(s["samples_run"]) for s in seeds) if seeds else 0.0,
                     "target_sr": targets[task]["aligned"], "target_source": targets[task]["source"],
                     "tolerance": TOLERANCE, "commit": commit,
                     "runs": [{"seed": s.get("seed", k), "converged": s["converged"], "samples": s["samples"],
                               "samples_run": s["samples_run"], "wall_clock_s": s["wall_clock_s"],
                               "finished": s.get("finished", True)} for k, s in enumerate(seeds)]})
    return rows


def _per_run_lines(rows: list[dict]) -> list[str]:
    """Table III's runs one per line: samples to converge or run, and the wall clock they took."""
    runs = [(r, run) for r in rows for run in r.get("runs", [])]  # rows written before "runs" have none
    if not runs:
        return []
    out = ["", "Per run (wall clock: the run's own, summed over its sittings):", "",
           "| task | column | seed | converged at (x 10^6) | samples run (x 10^6) | wall clock (s) | samples/s |",
           "|---|---|---|---|---|---|---|"]
    for row, run in runs:
        at = f"{run['samples'] / 1e6:.2f}" if run["converged"] else ("unfinished" if not run["finished"] else "-")
        spent = run["samples"] if run["converged"] else run["samples_run"]  # what the wall clock bought
        clock = float(run["wall_clock_s"]) if _finite(run["wall_clock_s"]) and run["wall_clock_s"] > 0 else None
        timing = "- | -" if clock is None else f"{clock:.0f} | {spent / clock:,.0f}"
        out.append(f"| {row['task']} | {LOSS_NAMES[row['loss']]} | {run['seed']} | {at} | "
                   f"{run['samples_run'] / 1e6:.2f} | {timing} |")
    return out


def _baseline_ratios(cells: dict) -> list[str]:
    """Per task and baseline (a column whose base loss is not ``stl``: ``rs``, ``rm``) that ran, its
    samples as a multiple of each ours column (base loss ``stl``: ``stl``, ``stl_phi``) that
    converged: the converged means' ratio, or, where the baseline never converged, a lower bound (the
    fewest samples any of its seeds ran without converging)."""
    def is_ours(loss):
        return VARIANTS.get(loss, loss) == "stl"

    lines = []
    for task in dict.fromkeys(task for task, _ in cells):
        ours = [cells[(task, loss)] for loss in ROWS if is_ours(loss) and (task, loss) in cells
                and cells[(task, loss)]["converged"]]
        for loss in (loss for loss in ROWS if not is_ours(loss)):
            row = cells.get((task, loss))
            if row is None:
                continue
            for mine in ours:
                if row["converged"]:
                    what = f"{row['samples_mean'] / mine['samples_mean']:.1f} x"
                else:  # every seed ran at least this far (rows written before the minimum was kept: the most)
                    ran = row.get("samples_run_min", row["samples_run_max"])
                    what = f"no seed converged, each ran at least {ran / mine['samples_mean']:.1f} x"
                lines.append(f"{task}, {LOSS_NAMES[loss]}: {what} the mean of {LOSS_NAMES[mine['loss']]}")
    return lines


def table3_markdown(rows: list[dict]) -> str:
    """The markdown of Table III from its JSON rows: samples to converge (x 10^6) per task and loss."""
    if not rows:
        return ""
    robot = rows[0]["robot"]
    cells = {(r["task"], r["loss"]): r for r in rows}
    losses = [loss for loss in ROWS if any(r["loss"] == loss for r in rows)]
    out = [f"**{robot}: env samples (x 10^6) until held-out SR is within {100 * TOLERANCE:.0f}% of Table I, "
           "trained from scratch, mean +- std over the converged seeds**", "",
           "| task | target SR | " + " | ".join(LOSS_NAMES[loss] for loss in losses) + " | "
           + " | ".join(f"{LOSS_NAMES[loss]} wall clock (s)" for loss in losses) + " |",
           "|---" * (2 + 2 * len(losses)) + "|"]
    dashes = False  # a cell no seed converged in: the line that explains "up to"
    for task in dict.fromkeys(task for task, _ in cells):
        first = next(cells[(task, loss)] for loss in losses if (task, loss) in cells)
        samples, clocks = [], []
        for loss in losses:
            row = cells.get((task, loss))
            if row is None:
                samples.append("")
                clocks.append("")
                continue
            unfinished = row.get("unfinished", 0)
            part = "" if row["converged"] == row["seeds"] else \
                f" ({row['converged']}/{row['seeds']} seeds" + (f", {unfinished} unfinished)" if unfinished else ")")
            if not row["converged"]:  # how far its seeds got: a dash at 2 M is not one at 100 M
                samples.append(f"-{part[:-1]}, up to {row['samples_run_max'] / 1e6:.2f})")
                spent = row.get("wall_clock_s_run_max")  # absent from rows written before it was kept
                clocks.append("-" if spent is None else f"- (up to {spent:.0f})")
                dashes = True
                continue
            # one converged seed has no spread to show; its count says so
            spread = f" +- {row['samples_std'] / 1e6:.2f}" if row["converged"] > 1 else ("" if part else " (1 seed)")
            samples.append(f"{row['samples_mean'] / 1e6:.2f}{spread}{part}")
            clocks.append("-" if row["wall_clock_s_mean"] is None else f"{row['wall_clock_s_mean']:.0f}")
        out.append(f"| {task} | {100 * first['target_sr']:.1f}% | " + " | ".join(samples) + " | "
                   + " | ".join(clocks) + " |")
    ratios = _baseline_ratios(cells)
    if ratios:
        out += ["", "Baselines against ours (the paper's claim: they need more samples or do not converge): "
                + "; ".join(ratios) + "."]
    sources = sorted({r["target_source"] for r in rows})
    counts = sorted({r["seeds"] for r in rows})
    out += ["", f"Targets: the aligned SR of {', '.join(sources)}. Seeds per cell: "
            + (f"{counts[0]}." if len(counts) == 1 else f"{counts[0]} to {counts[-1]} (each cell's count beside it).")]
    if dashes:
        out.append("A dash: no seed converged within the samples run (\"up to\": the most any of its seeds "
                   "ran, x 10^6, and in the wall-clock column the longest any of them trained, s).")
    if any(r.get("unfinished") for r in rows):
        out.append("An unfinished seed has neither converged nor spent its samples yet (stopped, or still "
                   "training): the table shows the runs as they are (`--report-only`); the command without it "
                   "trains them on.")
    out += _per_run_lines(rows)
    return "\n".join(out) + "\n"


def table1_unaligned(robot: str, task: str, table1_dir: Path) -> tuple[Path, Path]:
    """``(planner, controller)`` files of Table I's unaligned ``task`` pair in ``table1_dir``: the
    task run's ``planner_phi.pt`` and the random-goal controller its tasks started from."""
    control = table1_dir / SELECTED_CONTROLLER  # Table I's tasks started from it where it chose one
    if not control.exists():
        control = table1_dir / "controller" / "control_random_goals.pt"
    planner = table1_dir / task / "planner_phi.pt"
    for needed in (planner, control):
        if not needed.exists():
            raise FileNotFoundError(f"Fig. 4 aligns Table I's unaligned {task} pair: {needed} is missing (run "
                                    f"dscrl reproduce table1 --robot {robot} first, pass --table1-dir, or "
                                    "align the shipped pairs with --from-pretrained)")
    return planner, control


def shipped_unaligned(robot: str, task: str, out: Path) -> tuple[Path, Path]:
    """``(planner, controller)`` files of the shipped pair ``robot/task``'s unaligned column
    (:func:`dscrl.pretrained.load_pair`), written once to ``out/pretrained/<task>/`` as
    ``planner_phi.pt`` and ``control_random_goals.pt``. A shipped pair has no critic: the
    alignment's PPO starts its critic afresh."""
    from dscrl.checkpoint import save_atomic
    from dscrl.pretrained import load_pair

    folder = out / "pretrained" / task
    planner, control = folder / "planner_phi.pt", folder / "control_random_goals.pt"
    if not (planner.exists() and control.exists()):
        weights, actor = load_pair(f"{robot}/{task}").state_dicts("unaligned")
        folder.mkdir(parents=True, exist_ok=True)
        save_atomic(weights, planner, keep_previous=False)
        save_atomic({"actor": actor}, control, keep_previous=False)
    return planner, control


def fig4_runs(robot: str, tasks, seeds: int, out: Path, table1_dir: Path | None, overrides=(), episodes: int = 1000,
              seed: int = 10_000, deployment: str = "paper", losses=None) -> list[dict]:
    """Fig. 4's steps: per task, loss and seed, the task's unaligned pair (Table I's in ``table1_dir``,
    :func:`table1_unaligned`; with ``table1_dir=None`` the shipped one, :func:`shipped_unaligned`)
    aligned by ``configs/fig4/<robot>/<loss>_<task>.yaml`` in ``out/<task>/<loss>/seed<k>``, then the
    aligned pair on ``episodes`` held-out maps (``seed``) under ``deployment``, as Table I evaluates it."""
    steps = []
    for task in tasks:
        planner, control = (shipped_unaligned(robot, task, out) if table1_dir is None
                            else table1_unaligned(robot, task, table1_dir))
        if table1_dir is None:  # the start's own level, on the maps the aligned pairs are evaluated on
            result = planner.parent / f"eval_unaligned_{deployment}.json"
            steps.append({"name": f"eval {task}: the shipped unaligned pair, {deployment}", "kind": "eval",
                          "level": True, "done": result,
                          "argv": ["--pretrained", f"{robot}/{task}", "--unaligned", "--episodes", str(episodes),
                                   "--seed", str(seed), "--deployment", deployment, "--json-out", str(result)],
                          "row": {"task": task}})
        extra = ["--planner-checkpoint", str(planner), "--control-checkpoint", str(control), *overrides]
        for spec in _seed_runs("fig4", "Fig. 4", robot, task, seeds, out, extra, losses):
            run = spec["run"]
            steps.append({**spec, "done": run / "results.json", "kind": "train",
                          "name": f"align {task} with {spec['loss']}, seed {spec['seed']}"})
            result = run / f"eval_aligned_{deployment}.json"
            steps.append({"name": f"eval {task} {spec['loss']} seed {spec['seed']} aligned {deployment}",
                          "kind": "eval", "done": result, "run_dir": run,
                          "argv": [str(run), "--episodes", str(episodes), "--seed", str(seed), "--deployment",
                                   deployment, "--json-out", str(result)],
                          "row": {"table": "fig4", "robot": robot, "task": task, "loss": spec["loss"],
                                  "seed": spec["seed"], "deployment": deployment, "episodes": episodes,
                                  "eval_seed": seed, "start": "shipped" if table1_dir is None else "table1"}})
    return steps


def fig4_rows(steps: list[dict], commit: str) -> list[dict]:
    """One JSON row per aligned and evaluated run: its held-out SR and TtR after alignment (as Table
    I's rows) and the env samples and wall clock its alignment took."""
    rows = []
    for step in steps:
        if step["kind"] != "eval" or step.get("level") or not Path(step["done"]).exists():
            continue
        row = table1_rows([step], commit)[0]
        report = json.loads((Path(step["run_dir"]) / "results.json").read_text())
        rows.append({**row, "run": str(step["run_dir"]), "samples": report["frames"],
                     "wall_clock_s": report["wall_clock_s"]})
    return rows


def fig4_plots(robot: str, runs: list[dict], out: Path, levels: dict) -> list[Path]:
    """One PNG per task (``fig4_<robot>_<task>.png`` in ``out``) from the runs' logs."""
    from dscrl.plots import plot_alignment_curves

    paths = []
    runs = [r for r in runs if r["kind"] == "train" and (r["run"] / "logs").exists()]  # started runs
    for task in dict.fromkeys(r["task"] for r in runs):
        by_loss = {LOSS_NAMES[loss]: [r["run"] / "logs" for r in runs if r["task"] == task and r["loss"] == loss]
                   for loss in ROWS}  # plot_alignment_curves leaves out the losses without runs
        config = next(r["run"] for r in runs if r["task"] == task) / "config.yaml"  # the run's resolved options
        maps = yaml.safe_load(config.read_text()).get("evaluation", {}).get("eval_episodes") if config.exists() else None
        curves = f"\n(curves: held-out SR, {maps} maps of each seed's own)" if maps else ""
        paths.append(plot_alignment_curves(by_loss, out / f"fig4_{robot}_{task}.png", levels=levels[task],
                                           title=f"{ROBOT_NAMES.get(robot, robot)}, {task}: aligning the unaligned "
                                           f"pair{curves}"))
    return paths


def fig4_markdown(rows: list[dict]) -> str:
    """Per task and loss, the held-out SR after alignment (mean +- std over the seeds) and the env
    samples spent, and the names of Fig. 4's plots (``fig4_<robot>_<task>.png``, beside the JSON)."""
    if not rows:
        return ""
    plots = [f"`fig4_{r['robot']}_{r['task']}.png`" for r in {(r["robot"], r["task"]): r for r in rows}.values()]
    first = rows[0]
    starts = {r.get("start", "table1") for r in rows}  # rows written before "start" are Table I's
    start = {"shipped": "the shipped unaligned pair (`--from-pretrained`; its critic trained afresh)",
             "table1": "Table I's unaligned pair"}
    pairs = " or ".join(start[s] for s in sorted(starts)) + (" (each row's start in the JSON)" if len(starts) > 1 else "")
    out = [f"**{ROBOT_NAMES.get(first['robot'], first['robot'])}: {pairs} aligned with each loss, "
            f"then {first['episodes']:,} held-out maps (seed {first['eval_seed']}), {first['deployment']} deployment**",
            "", "| task | loss | seeds | SR after alignment | TtR (s) | plans with phi > 0 | collisions | "
            "env samples (x 10^6) |", "|---|---|---|---|---|---|---|---|"]
    for (task, loss) in dict.fromkeys((r["task"], r["loss"]) for r in rows):
        cell = [r for r in rows if r["task"] == task and r["loss"] == loss]

        def spread(key, scale=1.0, digits=1):
            values = [scale * float(r[key]) for r in cell]
            mean = statistics.fmean(values)
            return f"{mean:.{digits}f}" + (f" +- {statistics.pstdev(values):.{digits}f}" if len(values) > 1 else "")

        out.append(f"| {task} | {LOSS_NAMES[loss]} | {len(cell)} | {spread('sr', 100)}% | {spread('ttr_s', 1, 2)} | "
                   f"{spread('plan_satisfaction', 100)}% | {spread('collision_rate', 100)}% | "
                   f"{spread('samples', 1e-6, 2)} |")
    out += ["", f"The curves: {', '.join(plots)}, beside this table."]
    return "\n".join(out) + "\n"


def table3_plots(robot: str, tasks, out: Path, targets: dict) -> list[Path]:
    """One PNG per task (``table3_<robot>_<task>.png`` in ``out``): the held-out SR against env
    samples (:func:`heldout_curve`) of every run in ``out/<task>/<loss>/seed<k>``, whichever call
    trained it, a cross where it converged (its ``table3.json``), and the task's convergence
    threshold and Table I level as dashed lines."""
    from dscrl.plots import plot_heldout_runs

    paths = []
    for task in tasks:
        curves, converged = {}, {}
        for loss in ROWS:
            seeds = sorted((out / task / loss).glob("seed*"), key=lambda d: int(d.name[4:]) if d.name[4:].isdigit() else 0)
            for run in seeds:
                samples, sr, _ = heldout_curve(run)
                if not samples:
                    continue
                done = run / "table3.json"
                outcome = json.loads(done.read_text()) if done.exists() else {}
                curves.setdefault(LOSS_NAMES[loss], []).append((samples, sr))
                converged.setdefault(LOSS_NAMES[loss], []).append(outcome.get("samples"))
        if not curves:
            continue
        level = targets[task]["aligned"]
        levels = {f"converged: within {100 * TOLERANCE:.0f}% of Table I": (1 - TOLERANCE) * level,
                  f"Table I aligned SR ({targets[task]['source']})": level}
        paths.append(plot_heldout_runs(curves, out / f"table3_{robot}_{task}.png", levels=levels, markers=converged,
                                       title=f"{ROBOT_NAMES.get(robot, robot)}, {task}: trained from scratch (x: converged)"))
    return paths


def _table3(args, out: Path, table1_json) -> list[dict]:
    from dscrl.recipes.config import config_from_file

    targets = {task: table1_levels(args.robot, task, table1_json, args.target_deployment) for task in args.tasks}
    runs = table3_runs(args.robot, args.tasks, args.seeds, out, args.override, args.losses)
    if args.report_only:  # a run not started is not a seed of the report
        runs = [spec for spec in runs if _chunks(spec["run"]) or (spec["run"] / "results.json").exists()]
    else:  # every run's options (config + --override) checked before any run trains
        from dscrl.recipes.config import parse_config

        for spec in runs:
            parse_config(spec["argv"], prog=f"dscrl reproduce table3 ({_run_name(spec)})")
    jobs = [(spec["run"], spec["argv"], targets[spec["task"]]["aligned"],
             args.chunk_iterations or config_from_file(spec["argv"][1]).iterations, args.max_samples) for spec in runs]
    if args.jobs > 1 and not args.report_only:
        results = train_side_by_side(runs, jobs, args.jobs, out / "logs")
    else:
        results = []
        for spec, job in zip(tqdm(runs, desc="table3", unit="run"), jobs):
            print(f"run: {_run_name(spec)} (target SR {100 * targets[spec['task']]['aligned']:.1f}%, "
                  f"{targets[spec['task']]['source']})")
            results.append(train_until_converged(*job, train=not args.report_only))
    outcomes: dict = {}
    for spec, outcome in zip(runs, results):
        outcomes.setdefault((spec["task"], spec["loss"]), []).append({**outcome, "seed": spec["seed"]})
    table3_plots(args.robot, args.tasks, out, targets)
    return table3_rows(args.robot, outcomes, targets, git_commit())


def _run_name(spec: dict) -> str:
    return f"{spec['task']} {spec['loss']} seed {spec['seed']}"


def train_side_by_side(runs: list[dict], jobs: list[tuple], workers: int, log_dir: Path) -> list[dict]:
    """:func:`train_until_converged` of each of ``jobs`` (its arguments; ``runs``: their specs), on
    ``workers`` processes at once, each run's output in ``log_dir/<task>_<loss>_seed<k>.log``.
    Returns the outcomes in the order of ``jobs``; a run that fails leaves the others training,
    and once all have ended the failures are raised together, each with its log. Each run gets
    ``--threads`` (the cores this process may use, shared out) unless its options set them. Why
    processes: a run's env steps and PPO updates are small-tensor work that one core keeps busy,
    so seeds side by side scale where more torch threads in one run do not."""
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor, as_completed

    from dscrl.envs.lidar import usable_cores

    if not jobs:
        return []
    log_dir.mkdir(parents=True, exist_ok=True)
    threads = [] if threads_option(runs[0]["argv"]) else ["--threads", str(max(1, usable_cores() // workers))]
    logs = [log_dir / f"{spec['task']}_{spec['loss']}_seed{spec['seed']}.log" for spec in runs]
    outcomes: list = [None] * len(jobs)
    failed = []
    # spawn: a fresh interpreter per worker (a fork would copy this process's torch and OpenMP state)
    with ProcessPoolExecutor(workers, mp_context=multiprocessing.get_context("spawn")) as pool:
        futures = {pool.submit(_train_logged, logs[k], run, argv + threads, *rest): k
                   for k, (run, argv, *rest) in enumerate(jobs)}
        print(f"training {len(jobs)} runs, {workers} at a time; their output: {log_dir}/")
        for future in tqdm(as_completed(futures), total=len(futures), desc="table3", unit="run"):
            k = futures[future]
            try:
                outcomes[k] = future.result()
            except (Exception, SystemExit) as error:  # the others train on; reported below
                failed.append(f"{_run_name(runs[k])}: {type(error).__name__}: {error} (log: {logs[k]})")
    if failed:
        raise RuntimeError(f"{len(failed)} of {len(jobs)} runs failed (the others finished):\n" + "\n".join(failed))
    return outcomes


def _train_logged(log: Path, *job) -> dict:
    """:func:`train_until_converged` of ``job`` in a worker process, its output appended to ``log``."""
    import contextlib

    with open(log, "a", buffering=1) as out, contextlib.redirect_stdout(out), contextlib.redirect_stderr(out):
        return train_until_converged(*job)


def reproduce_main(argv=None):
    parser = argparse.ArgumentParser(prog="dscrl reproduce", description="Run every step of a published table "
                                     "from its configs (skipping finished steps, resuming interrupted ones) and "
                                     "write the table as JSON rows and markdown.")
    parser.add_argument("table", choices=("table1", "ablation", "table3", "fig4", "milp"),
                        help="the table or figure to reproduce (ablation: Table I's trained pairs under the paper's "
                        "deployment with each addition alone; milp: section 5-E, configs/milp/<robot>/, needs the "
                        "milp extra)")
    parser.add_argument("--robot", choices=("turtlebot3", "doggo"), default="turtlebot3", help="the robot")
    parser.add_argument("--tasks", nargs="+", choices=TASK_NAMES, default=None,
                        help="tasks (rows; default: all five for table1, cover and loop for table3 and fig4)")
    parser.add_argument("--seeds", type=int, default=5, help="table3, fig4: seeds per task and loss (0..N-1)")
    parser.add_argument("--controller-seeds", type=int, default=1,
                        help="table1, TurtleBot3: train the random-goal controller with seeds 0..N-1 and start "
                        "every task from the one with the highest follow rate on its own random goals (last 20 "
                        "training batches; no held-out map is used). 1: one controller, seed 0")
    parser.add_argument("--losses", nargs="+", choices=ROWS, default=None,
                        help="table3, fig4: the planner losses (columns) to run: stl (eq. 4), rs (eq. 5), rm (the "
                        "reward machine), stl_phi (eq. 4 with sample-free phi steps, an addition); default: the "
                        "three and each variant that has a config for the table")
    parser.add_argument("--max-samples", type=float, default=1e8, help="table3: env transitions a run may spend "
                        "before it counts as not converged (the paper's 100 x 10^6)")
    parser.add_argument("--report-only", action="store_true", help="table1, ablation, table3, fig4, milp: train and evaluate "
                        "nothing; write the table (and table3's plots) from the steps finished so far (table1 and "
                        "ablation: a cell not evaluated yet is a dash; table3: runs not started are left out, "
                        "unfinished ones are counted as such), e.g. while another call is still running them")
    parser.add_argument("--jobs", type=int, default=1, help="table3: runs trained side by side, each in its "
                        "own process with its output in <out-dir>/logs/ (default 1: one after another here); "
                        "each gets the cores shared out as --threads unless --override sets them")
    parser.add_argument("--chunk-iterations", type=int, default=0, help="table3: alignment iterations between two "
                        "held-out evaluations (0: the config's iterations)")
    parser.add_argument("--table1-dir", default=None, help="ablation, table3, fig4: the Table I run folder (default: "
                        "runs/table1/<robot>); fig4 aligns its unaligned pairs")
    parser.add_argument("--from-pretrained", action="store_true", help="fig4: align the unaligned pairs shipped "
                        "in the package (dscrl pretrained) instead of a Table I run folder's; they ship without "
                        "their critics, so the alignment's PPO starts its critic afresh")
    parser.add_argument("--table1-json", default=None, help="table3, fig4: Table I's JSON rows the targets and "
                        "levels come from (default: <table1-dir>/table1_<robot>.json; absent: the paper's Table I)")
    parser.add_argument("--target-deployment", choices=DEPLOYMENTS, default="paper",
                        help="table3, fig4: the Table I deployment whose SR is the target (default: paper)")
    parser.add_argument("--out-dir", default=None, help="where the runs go (default: runs/<table>/<robot>)")
    parser.add_argument("--episodes", type=int, default=1000, help="held-out episodes per cell")
    parser.add_argument("--seed", type=int, default=10_000, help="seed of the held-out maps")
    parser.add_argument("--override", nargs=argparse.REMAINDER, default=[],
                        help="dscrl train options applied to every training run (last; e.g. --override "
                        "--num-envs 64), for smaller trial runs")
    args = parser.parse_args(argv)
    if args.episodes < 1:
        parser.error(f"--episodes must be >= 1, got {args.episodes}")
    if args.seeds < 1:
        parser.error(f"--seeds must be >= 1, got {args.seeds}")
    if args.controller_seeds < 1:
        parser.error(f"--controller-seeds must be >= 1, got {args.controller_seeds}")
    if args.controller_seeds > 1 and (args.table != "table1" or args.robot != "turtlebot3"):
        parser.error("--controller-seeds is for table1 --robot turtlebot3 (the Doggo's controller script has no "
                     "selection)")
    if not args.max_samples > 0:
        parser.error(f"--max-samples must be > 0, got {args.max_samples}")
    if args.jobs < 1:
        parser.error(f"--jobs must be >= 1, got {args.jobs}")
    if args.jobs > 1 and args.table != "table3":
        parser.error(f"--jobs is for table3 (its runs are independent), not {args.table}")
    if args.chunk_iterations < 0:
        parser.error(f"--chunk-iterations must be >= 0, got {args.chunk_iterations}")
    if args.from_pretrained and (args.table != "fig4" or args.table1_dir):
        parser.error("--from-pretrained is for fig4, in place of --table1-dir")
    if args.table == "milp" and args.tasks not in (None, ["loop"]):
        parser.error("milp: the comparison is on the Loop task only (--tasks loop)")
    args.tasks = args.tasks or list(TASK_NAMES if args.table in ("table1", "ablation") else
                                    ["loop"] if args.table == "milp" else PAPER_TASKS)
    out = Path(args.out_dir or f"runs/{'table1' if args.table == 'ablation' else args.table}/{args.robot}")
    table1_dir = Path(args.table1_dir or f"runs/table1/{args.robot}")
    table1_json = Path(args.table1_json) if args.table1_json else table1_dir / f"table1_{args.robot}.json"
    eval_options = threads_option(args.override)  # the evaluations' threads, those of the training runs
    if args.table == "table1":
        steps = table1_steps(args.robot, args.tasks, out, args.override, args.episodes, args.seed,
                             args.controller_seeds)
        if not args.report_only:
            run_steps(steps, eval_options)
        rows = table1_rows(steps, git_commit())
    elif args.table == "ablation":
        steps = ablation_steps(args.robot, args.tasks, table1_dir, args.episodes, args.seed)
        if not args.report_only:
            run_steps(steps, eval_options)
        rows = table1_rows(steps, git_commit())
    elif args.table == "table3":
        rows = _table3(args, out, table1_json)
    elif args.table == "milp":
        steps = milp_steps(args.robot, out)
        if not args.report_only:
            run_steps(steps, eval_options)
        rows = milp_rows(steps)
        if rows:
            from dscrl.plots import plot_solve_times

            plot_solve_times({f"obstacles + {row['report']['obstacle_margin_m']:g} m": row["report"]["sweep"]
                              for row in rows}, out / f"milp_{args.robot}.png", rows[0]["report"]["time_limit_s"])
    else:
        runs = fig4_runs(args.robot, args.tasks, args.seeds, out, None if args.from_pretrained else table1_dir,
                         args.override, args.episodes, args.seed, args.target_deployment, args.losses)
        if not args.report_only:
            run_steps(runs, eval_options)
        levels = {}
        for task in args.tasks:
            found = table1_levels(args.robot, task, table1_json, args.target_deployment)
            levels[task] = {f"{column} pair, held-out SR, Table I ({found['source']})": found[column]
                            for column in ("unaligned", "aligned") if column in found}
            shipped = [Path(r["done"]) for r in runs if r.get("level") and r["row"]["task"] == task]
            if shipped and shipped[0].exists():  # the start: the shipped (int8) unaligned pair, same maps
                levels[task] = {f"shipped unaligned pair, {args.episodes:,} held-out maps":
                                json.loads(shipped[0].read_text())["success_rate"], **levels[task]}
        fig4_plots(args.robot, runs, out, levels)
        rows = fig4_rows(runs, git_commit())
    out.mkdir(parents=True, exist_ok=True)
    table_json = out / f"{args.table}_{args.robot}.json"
    # rows of the tasks (and losses) this call did not run are kept: a table built piece by piece holds them all
    ran = {(r.get("task"), r.get("loss")) for r in rows}
    kept = [r for r in json.loads(table_json.read_text())
            if r.get("task") not in args.tasks or (r.get("loss") is not None and (r["task"], r["loss"]) not in ran)] \
        if table_json.exists() else []
    every = sorted(kept + rows, key=lambda r: TASK_NAMES.index(r["task"]) if r.get("task") in TASK_NAMES else 99)
    markdown = {"table1": table1_markdown, "ablation": ablation_markdown, "table3": table3_markdown,
                "fig4": fig4_markdown, "milp": milp_markdown}[args.table](every)
    table_json.write_text(json.dumps(every, indent=1))
    (out / f"{args.table}_{args.robot}.md").write_text(markdown)
    print(markdown)
    return rows
