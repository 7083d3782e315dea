"""dscrl reproduce: every step of Table I from its configs, skipped once done, written as JSON and markdown."""

import json
from pathlib import Path

import pytest

from dscrl import reproduce
from dscrl.eval import read_episode_outcomes
from dscrl.recipes.config import read_config_file

TINY = ("--horizon 8 --num-maps 4 --eval-maps 4 --eval-episodes 4 --num-envs 4 --resolution 64 "
        "--frames-per-batch 128 --minibatch-size 64 --ppo-epochs 1 --control-batches 1 --planner-updates 1 "
        "--planner-batch 2 --subgoal-budget 5 --planner-pretrain-steps 2 --planner-pretrain-batch 4 "
        "--control-pretrain-frames 128 --plot-episodes 0 --iterations 1 --threads 1").split()


# options of a script, not of dscrl train
SCRIPT_CONFIGS = {reproduce.CONFIGS / "table1" / "doggo" / "controller.yaml",
                  *(reproduce.CONFIGS / "milp").rglob("*.yaml")}


@pytest.mark.parametrize("config", sorted(set(reproduce.CONFIGS.rglob("*.yaml")) - SCRIPT_CONFIGS),
                         ids=lambda p: f"{p.parent.name}/{p.stem}")
def test_every_published_config_reads(config):
    assert read_config_file(config)


def test_the_doggo_controller_step_runs_the_gait_script_with_its_config(tmp_path, monkeypatch):
    steps = reproduce.table1_steps("doggo", ["loop"], tmp_path, episodes=7)
    controller = steps[0]
    assert controller["kind"] == "script" and controller["script"].exists()
    main = reproduce._script_main(controller["script"])
    parse_args = main.__globals__["parse_args"]
    args = parse_args(controller["argv"])  # every option of the config is one of the script's
    assert args.out == str(tmp_path / "controller") and args.frames == 1_000_000 and args.goal_clearance == 0.25
    assert parse_args(controller["eval_argv"]).episodes == 7
    assert steps[1]["argv"][steps[1]["argv"].index("--control-checkpoint") + 1] == str(tmp_path / "controller" /
                                                                                          "controller.pt")
    calls = []

    def fake_main(argv):
        calls.append(argv)
        if "--json-out" in argv:
            (tmp_path / "controller" / "results.json").write_text("{}")

    monkeypatch.setattr(reproduce, "_script_main", lambda path: fake_main)
    (tmp_path / "controller").mkdir()
    (tmp_path / "controller" / "checkpoint.pt").write_bytes(b"")  # an interrupted run resumes
    reproduce.run_steps(steps[:1])
    assert calls == [controller["argv"] + ["--resume"], controller["eval_argv"]]
    reproduce.run_steps(steps[:1])  # done: not again
    assert len(calls) == 2


def test_evaluations_run_on_the_threads_the_training_runs_were_given(tmp_path, monkeypatch):
    assert reproduce.threads_option(["--num-envs", "4", "--threads", "1"]) == ["--threads", "1"]
    assert reproduce.threads_option(["--threads=2"]) == ["--threads", "2"]
    assert reproduce.threads_option(["--num-envs", "4"]) == []
    calls = []
    monkeypatch.setattr("dscrl.cli._eval", calls.append)
    monkeypatch.setattr("dscrl.recipes.build.forget_held_out_pools", lambda: None)
    step = {"name": "eval", "kind": "eval", "done": tmp_path / "eval.json", "argv": ["RUN", "--episodes", "3"],
            "row": {"task": "loop"}}
    reproduce.run_steps([step], ["--threads", "1"])
    assert calls == [["RUN", "--episodes", "3", "--threads", "1"]]


def test_eval_refuses_a_negative_thread_count_before_loading_anything(tmp_path):
    from dscrl.cli import main

    with pytest.raises(SystemExit, match="--threads must be >= 0"):
        main(["eval", str(tmp_path / "no_such_run"), "--threads", "-1"])


def test_a_script_config_must_map_options(tmp_path):
    bad = tmp_path / "bad.yaml"
    bad.write_text("options: [1, 2]\n")
    with pytest.raises(ValueError, match="'options' must map"):
        reproduce.script_options(bad)
    good = tmp_path / "good.yaml"
    good.write_text("options:\n  num_cells: [64, 64]\n  no_progress: true\n  resume: false\n")
    assert reproduce.script_options(good) == ["--num-cells", "64", "64", "--no-progress"]


def test_table1_runs_every_step_once_and_writes_json_and_markdown(tmp_path, monkeypatch):
    argv = ["table1", "--robot", "turtlebot3", "--tasks", "sequence", "--out-dir", str(tmp_path),
            "--episodes", "4", "--override", *TINY]
    rows = reproduce.reproduce_main(argv)
    assert {(r["column"], r["deployment"]) for r in rows} == {(c, d) for c in ("unaligned", "aligned")
                                                             for d in ("paper", "full")}
    assert all(r["episodes"] == 4 and 0 <= r["sr"] <= 1 and r["robot"] == "turtlebot3" for r in rows)
    evaluated = json.loads((tmp_path / "sequence" / "eval_aligned_paper.json").read_text())
    assert evaluated["commit"] and all(r["commit"] == evaluated["commit"] for r in rows)  # each cell's own commit
    assert json.loads((tmp_path / "table1_turtlebot3.json").read_text()) == json.loads(json.dumps(rows))  # NaN: one object
    markdown = (tmp_path / "table1_turtlebot3.md").read_text()
    assert "paper's deployment" in markdown and "SR without alignment" in markdown
    assert markdown.index("paper's deployment") < markdown.index("full deployment")
    # each pair's TtR on the episodes both columns succeed on, from the evaluations' per-episode files
    unaligned, aligned = (read_episode_outcomes(tmp_path / "sequence" / f"eval_{c}_paper.csv")
                          for c in ("unaligned", "aligned"))
    assert len(unaligned) == len(aligned) == 4
    both = [k for k in range(4) if unaligned[k]["success"] and aligned[k]["success"]]
    paper = {r["column"]: r for r in rows if r["deployment"] == "paper"}
    assert paper["aligned"]["common_successes"] == paper["unaligned"]["common_successes"] == len(both)
    if both:
        assert paper["aligned"]["ttr_common_s"] == pytest.approx(sum(aligned[k]["time_s"] for k in both) / len(both))
    assert "TtR on the episodes both succeed on" in markdown and f"({len(both)} episodes)" in markdown

    def refuse(argv):
        raise AssertionError(f"a finished step ran again: {argv}")

    monkeypatch.setattr("dscrl.cli._train", refuse)
    monkeypatch.setattr("dscrl.cli._eval", refuse)
    assert reproduce.reproduce_main(argv) == rows

    # --report-only runs nothing: a cell not evaluated yet is left out of the JSON and a dash in the markdown
    (tmp_path / "sequence" / "eval_aligned_full.json").rename(tmp_path / "aside.json")
    partial = reproduce.reproduce_main(["--report-only", *argv])  # before --override, which takes the rest
    unpaired = {"ttr_common_s", "common_successes"}  # the unaligned full cell has no aligned one to pair with now
    assert partial == [{k: v for k, v in r.items() if r["deployment"] == "paper" or k not in unpaired}
                       for r in rows if (r["column"], r["deployment"]) != ("aligned", "full")]
    full_table = (tmp_path / "table1_turtlebot3.md").read_text().split("full deployment")[1]
    assert "| sequence |" in full_table and "| - |" in full_table
    (tmp_path / "aside.json").rename(tmp_path / "sequence" / "eval_aligned_full.json")
    # a cell evaluated at another commit keeps it in the table
    (tmp_path / "sequence" / "eval_aligned_full.json").write_text(json.dumps({**evaluated, "commit": "0ldc0de"}))
    rebuilt = reproduce.reproduce_main(["--report-only", *argv])
    assert {r["commit"] for r in rebuilt if (r["column"], r["deployment"]) == ("aligned", "full")} == {"0ldc0de"}

    # the ablation reuses the paper and full evaluations, and adds one per addition
    monkeypatch.undo()
    ablation = reproduce.reproduce_main(["ablation", "--tasks", "sequence", "--table1-dir", str(tmp_path),
                                         "--out-dir", str(tmp_path / "ablation"), "--episodes", "4"])
    deployments = ["paper", "paper + clearance", "paper + candidates", "paper + refine", "paper + replan",
                   "paper + monitor", "full"]
    assert [r["deployment"] for r in ablation if r["column"] == "aligned"] == deployments
    same = {(r["column"], r["deployment"]): r["sr"] for r in rows}
    assert all(r["sr"] == same[(r["column"], r["deployment"])] for r in ablation if r["deployment"] in same)
    table = (tmp_path / "ablation" / "ablation_turtlebot3.md").read_text()
    seen = []

    def capture(cfg, *args, **kwargs):  # what --add hands the evaluation
        seen.append(cfg)
        raise SystemExit(0)

    monkeypatch.setattr("dscrl.recipes.build.evaluate_held_out", capture)
    with pytest.raises(SystemExit):
        from dscrl.cli import _eval

        _eval([str(tmp_path / "sequence"), "--deployment", "paper", "--add", "refine"])
    assert seen[0].plan_refine_steps == 200 and seen[0].plan_candidates == 1 and not seen[0].collision_monitor
    assert table.count("| sequence |") == len(deployments) and "full (all additions)" in table


def test_the_ablation_needs_table1s_runs(tmp_path):
    with pytest.raises(FileNotFoundError, match="reproduce table1"):
        reproduce.reproduce_main(["ablation", "--tasks", "loop", "--table1-dir", str(tmp_path)])


def test_eval_add_switches_on_one_addition(tmp_path):
    from dscrl.cli import _eval_parser

    args = _eval_parser().parse_args(["run", "--deployment", "paper", "--add", "refine", "--add", "monitor"])
    assert args.add == ["refine", "monitor"]
    with pytest.raises(SystemExit):
        _eval_parser().parse_args(["run", "--add", "teleport"])


def test_a_table_built_task_by_task_keeps_the_rows_of_the_tasks_not_run(tmp_path, monkeypatch):
    def row(task, sr):
        return {"table": "table1", "robot": "turtlebot3", "deployment": "paper", "task": task,
                "column": "aligned", "episodes": 4, "seed": 10000, "sr": sr, "ttr_s": 20.0,
                "collision_rate": 0.1, "plan_satisfaction": 0.9, "commit": "abc"}

    (tmp_path / "table1_turtlebot3.json").write_text(json.dumps([row("loop", 0.5), row("sequence", 0.1)]))
    monkeypatch.setattr(reproduce, "table1_steps", lambda *a, **k: [])
    monkeypatch.setattr(reproduce, "run_steps", lambda steps, eval_options=(): None)
    monkeypatch.setattr(reproduce, "table1_rows", lambda steps, commit: [row("sequence", 0.7)])
    rows = reproduce.reproduce_main(["table1", "--tasks", "sequence", "--out-dir", str(tmp_path)])
    written = json.loads((tmp_path / "table1_turtlebot3.json").read_text())
    # sequence's row replaced, loop's kept, in the tasks' order
    assert rows == [row("sequence", 0.7)] and written == [row("sequence", 0.7), row("loop", 0.5)]
    markdown = (tmp_path / "table1_turtlebot3.md").read_text()
    assert markdown.index("| sequence |") < markdown.index("| loop |")


def test_controller_seeds_train_each_seed_and_keep_the_best_follower(tmp_path):
    steps = reproduce.table1_steps("turtlebot3", ["loop"], tmp_path, episodes=3, controller_seeds=3)
    controllers = [s for s in steps if s["name"].startswith("train the random-goal controller")]
    assert [s["run"].name for s in controllers] == ["controller", "controller_seed1", "controller_seed2"]
    assert "--seed" not in controllers[0]["argv"] and controllers[2]["argv"][-2:] == ["--seed", "2"]
    select = steps[3]
    assert select["kind"] == "select" and select["runs"] == [s["run"] for s in controllers]
    task = next(s for s in steps if s["name"] == "train loop")
    assert task["argv"][task["argv"].index("--control-checkpoint") + 1] == str(tmp_path / "controller_selected.pt")
    # one controller: the tasks start from it, as before
    single = reproduce.table1_steps("turtlebot3", ["loop"], tmp_path, episodes=3)
    assert [s["kind"] for s in single].count("select") == 0
    assert str(tmp_path / "controller" / "control_random_goals.pt") in single[1]["argv"]

    for run, rates in zip(select["runs"], ([0.9] * 30 + [0.5] * 20, [0.1] * 30 + [0.7] * 20, [0.6] * 50)):
        log = run / reproduce.FOLLOW_RATE_LOG
        log.parent.mkdir(parents=True)
        log.write_text("".join(f"{16384 * (i + 1)},{r}\n" for i, r in enumerate(rates)))
        (run / "control_random_goals.pt").write_bytes(run.name.encode())
    record = reproduce.select_controller(select["runs"], select["out"])
    assert record["chosen"] == str(select["runs"][1])  # the last 20 batches decide: 0.7 > 0.6 > 0.5
    assert select["out"].read_bytes() == b"controller_seed1"
    assert json.loads(select["done"].read_text())["scores"][str(select["runs"][0])] == pytest.approx(0.5)
    with pytest.raises(FileNotFoundError, match="follow-rate log"):
        reproduce.follow_rate_score(tmp_path / "nowhere")


def test_controller_seeds_are_refused_where_there_is_no_selection():
    with pytest.raises(SystemExit):
        reproduce.reproduce_main(["table1", "--robot", "doggo", "--controller-seeds", "2", "--report-only"])
    with pytest.raises(SystemExit):
        reproduce.reproduce_main(["table1", "--controller-seeds", "0", "--report-only"])


def test_milp_runs_each_config_once_and_writes_their_tables_and_one_plot(tmp_path, monkeypatch):
    steps = reproduce.milp_steps("turtlebot3", tmp_path)
    assert {step["config"].stem for step in steps} == {"radius", "margin_5cm"}
    for step in steps:  # the script's parser reads them (tests/test_milp_comparison.py, with stlpy)
        assert step["argv"][:2] == ["--config", str(step["config"])]
    calls = []

    def fake_main(argv):
        calls.append(argv)
        out = Path(argv[argv.index("--out") + 1])
        margin = 0.05 if "margin" in out.stem else 0.0
        sweep = [{"horizon": t, "solve_s": [t / 10], "solve_s_median": t / 10, "planner_latency_s": 0.01}
                 for t in (10, 20)]
        out.write_text(json.dumps({"commit": "abc1234", "obstacle_margin_m": margin, "time_limit_s": 60.0,
                                   "sweep": sweep}))
        out.with_suffix(".md").write_text(f"| table of margin {margin} |\n")

    monkeypatch.setattr(reproduce, "_script_main", lambda path: fake_main)
    rows = reproduce.reproduce_main(["milp", "--out-dir", str(tmp_path)])
    assert len(calls) == 2 and all("--resume" not in argv for argv in calls)  # the script resumes by itself
    assert [row["variant"] for row in rows] == ["margin_5cm", "radius"]
    markdown = (tmp_path / "milp_turtlebot3.md").read_text()
    assert "table of margin 0.05" in markdown and "table of margin 0.0" in markdown and "abc1234" in markdown
    assert (tmp_path / "milp_turtlebot3.png").stat().st_size > 0
    reproduce.reproduce_main(["milp", "--out-dir", str(tmp_path)])  # done: not again
    assert len(calls) == 2
    with pytest.raises(SystemExit):
        reproduce.reproduce_main(["milp", "--tasks", "cover", "--out-dir", str(tmp_path)])
