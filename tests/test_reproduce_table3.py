"""dscrl reproduce table3 / fig4: samples to converge from held-out SR, chunked resumable runs, rows,
markdown and the figure, on synthetic logs and a stand-in trainer (the recipe itself: test_reproduce.py)."""

import json
import math
from pathlib import Path

import pytest
import torch

from dscrl import reproduce
from dscrl.plots import plot_alignment_curves


def test_samples_to_target_is_the_first_point_within_tolerance():
    samples, sr = [1e5, 2e5, 3e5, 4e5], [0.2, 0.90, 0.93, 0.97]
    # 5% below 0.97 is 0.9215: 0.90 is not within, 0.93 is
    assert reproduce.samples_to_target(samples, sr, target=0.97) == 3e5
    assert reproduce.samples_to_target(samples, sr, target=0.97, tolerance=0.08) == 2e5
    assert reproduce.samples_to_target(list(reversed(samples)), list(reversed(sr)), 0.97) == 3e5  # order-free
    assert math.isnan(reproduce.samples_to_target(samples, sr, target=0.97, max_samples=2.5e5))  # the dash
    assert math.isnan(reproduce.samples_to_target([], [], target=0.9))
    with pytest.raises(ValueError, match="differ in length"):
        reproduce.samples_to_target([1, 2], [0.1], 0.9)
    with pytest.raises(ValueError, match="target SR"):
        reproduce.samples_to_target([1], [0.1], 96.1)  # a percentage, not a rate


def test_table1_levels_from_this_projects_json_else_the_paper(tmp_path):
    rows = [{"table": "table1", "robot": "turtlebot3", "task": "loop", "column": c, "deployment": d, "sr": sr}
            for c, d, sr in (("aligned", "paper", 0.9), ("unaligned", "paper", 0.8), ("aligned", "full", 0.99))]
    table1 = tmp_path / "table1_turtlebot3.json"
    table1.write_text(json.dumps(rows))
    levels = reproduce.table1_levels("turtlebot3", "loop", table1, "paper")
    assert (levels["aligned"], levels["unaligned"]) == (0.9, 0.8) and "paper deployment" in levels["source"]
    assert reproduce.table1_levels("turtlebot3", "loop", table1, "full")["aligned"] == 0.99
    paper = reproduce.table1_levels("turtlebot3", "cover", table1)  # not in the JSON: the paper's figure
    assert paper["aligned"] == 0.961 and paper["source"] == "the paper's Table I"
    assert reproduce.table1_levels("turtlebot3", "loop", tmp_path / "absent.json")["aligned"] == 0.982


def _write_scalar(log_dir: Path, name: str, points):
    file = log_dir / "scalars" / f"{name}.csv"
    file.parent.mkdir(parents=True, exist_ok=True)
    file.write_text("".join(f"{s},{v}\n" for s, v in points))


def _stand_in_trainer(calls, sr_at, frames_per_iteration=1000, fail_at=None):
    """``dscrl train`` as the loop sees it: a checkpoint, and a results.json per finished chunk."""

    def train(argv):
        out = Path(argv[argv.index("--out-dir") + 1])
        iterations = int(argv[argv.index("--iterations") + 1])
        calls.append((iterations, "--resume" in argv))
        out.mkdir(parents=True, exist_ok=True)
        (out / "checkpoint.pt").write_text("")
        if fail_at is not None and iterations == fail_at:
            raise KeyboardInterrupt  # killed mid-chunk: no results.json for it
        frames = iterations * frames_per_iteration
        (out / "results.json").write_text(json.dumps({"iteration": iterations, "frames": frames, "wall_clock_s": 10.0,
                                                      "results": {"aligned": {"success_rate": sr_at(frames)}}}))

    return train


def test_train_until_converged_stops_at_the_target_and_resumes_after_a_kill(tmp_path, monkeypatch):
    calls = []
    sr_at = lambda frames: min(1.0, frames / 10_000)  # noqa: E731  0.1 per 1,000 frames
    monkeypatch.setattr("dscrl.cli._train", _stand_in_trainer(calls, sr_at, fail_at=6))
    run = tmp_path / "run"
    with pytest.raises(KeyboardInterrupt):
        reproduce.train_until_converged(run, ["--out-dir", str(run)], target=0.9, chunk=2, max_samples=1e6)
    assert calls == [(2, False), (4, True), (6, True)]
    monkeypatch.setattr("dscrl.cli._train", _stand_in_trainer(calls, sr_at))
    outcome = reproduce.train_until_converged(run, ["--out-dir", str(run)], target=0.9, chunk=2, max_samples=1e6)
    # 0.95 * 0.9 = 0.855: first reached at 10,000 frames (iteration 10); the killed chunk is trained again
    assert calls[3:] == [(6, True), (8, True), (10, True)]
    assert outcome["converged"] and outcome["samples"] == 10_000 and outcome["wall_clock_s"] == 50.0
    samples, sr, wall = reproduce.heldout_curve(run)
    assert samples == [2000, 4000, 6000, 8000, 10_000] and wall == [10, 20, 30, 40, 50]
    # finished: its table3.json answers without training
    monkeypatch.setattr("dscrl.cli._train", lambda argv: pytest.fail("a finished run trained again"))
    assert reproduce.train_until_converged(run, [], target=0.9, chunk=2, max_samples=1e6) == outcome


def test_train_until_converged_gives_up_at_max_samples(tmp_path, monkeypatch):
    calls = []
    monkeypatch.setattr("dscrl.cli._train", _stand_in_trainer(calls, lambda frames: 0.5))
    outcome = reproduce.train_until_converged(tmp_path / "r", ["--out-dir", str(tmp_path / "r")], target=0.9,
                                              chunk=3, max_samples=7000)
    assert not outcome["converged"] and outcome["samples"] is None and outcome["samples_run"] == 9000
    assert [c[0] for c in calls] == [3, 6, 9]
    # asked again with a larger budget, it trains on from iteration 9 instead of answering "not converged"
    monkeypatch.setattr("dscrl.cli._train", _stand_in_trainer(calls, lambda frames: 0.9 if frames >= 12_000 else 0.5))
    more = reproduce.train_until_converged(tmp_path / "r", ["--out-dir", str(tmp_path / "r")], target=0.9,
                                           chunk=3, max_samples=20_000)
    assert [c for c in calls[3:]] == [(12, True)]
    assert more["converged"] and more["samples"] == 12_000 and more["max_samples"] == 20_000


def test_the_recipes_logged_held_out_sr_is_preferred(tmp_path):
    _write_scalar(tmp_path / "logs", "eval/success_rate", [(500, 0.3), (1500, 0.95)])
    (tmp_path / "heldout.csv").write_text("iteration,frames,success_rate,wall_clock_s\n2,2000,0.96,12.5\n")
    samples, sr, wall = reproduce.heldout_curve(tmp_path)
    assert samples == [500, 1500] and sr == [0.3, 0.95] and wall == [12.5, 12.5]
    assert reproduce.samples_to_target(samples, sr, 0.97) == 1500


def test_table3_rows_and_markdown():
    done = lambda n, clock: {"converged": True, "samples": n, "samples_run": n, "wall_clock_s": clock}  # noqa: E731
    never = {"converged": False, "samples": None, "samples_run": 2e6, "wall_clock_s": 99.0}
    outcomes = {("cover", "stl"): [done(3e6, 100.0), done(5e6, 300.0)], ("cover", "rs"): [never, never],
                ("cover", "rm"): [done(9e6, 900.0), never]}
    targets = {"cover": {"aligned": 0.961, "source": "the paper's Table I"}}
    rows = reproduce.table3_rows("turtlebot3", outcomes, targets, "abc123")
    stl, rs, rm = rows
    assert (stl["samples_mean"], stl["samples_std"], stl["converged"], stl["seeds"]) == (4e6, 1e6, 2, 2)
    assert stl["wall_clock_s_mean"] == 200.0 and stl["table"] == "table3" and stl["commit"] == "abc123"
    assert rs["converged"] == 0 and rs["samples_mean"] is None and rs["samples_run_max"] == 2e6
    assert rs["wall_clock_s_run_max"] == 99.0 and rm["wall_clock_s_run_max"] == 900.0
    assert rm["converged"] == 1 and rm["samples_mean"] == 9e6 and rm["samples_std"] == 0.0
    markdown = reproduce.table3_markdown(json.loads(json.dumps(rows)))  # what the JSON file gives back
    line = next(row for row in markdown.splitlines() if row.startswith("| cover"))
    assert line == ("| cover | 96.1% | 4.00 +- 1.00 | - (0/2 seeds, up to 2.00) | 9.00 (1/2 seeds) "
                    "| 200 | - (up to 99) | 900 |")
    assert "A dash: no seed converged within the samples run" in markdown
    # 2 M without converging against ours' 4 M mean: 0.5 x, a lower bound; RM's one seed at 9 M: 2.2 x
    assert ("cover, RS (eq. 5): no seed converged, each ran at least 0.5 x the mean of Ours (eq. 4); cover, RM: "
            "2.2 x the mean of Ours (eq. 4)" in markdown)
    slow = {**never, "samples_run": 6e6}  # the bound is the seed that ran least: 2 M, not 6 M
    rows = reproduce.table3_rows("turtlebot3", {**outcomes, ("cover", "rs"): [never, slow]}, targets, "abc123")
    assert "RS (eq. 5): no seed converged, each ran at least 0.5 x" in reproduce.table3_markdown(rows)
    # every run on its own line: converged at / samples run, wall clock, samples per second
    per_run = [line for line in markdown.splitlines()[markdown.splitlines().index(
        "| task | column | seed | converged at (x 10^6) | samples run (x 10^6) | wall clock (s) | samples/s |"):]
        if line.startswith("| cover")]
    assert per_run == ["| cover | Ours (eq. 4) | 0 | 3.00 | 3.00 | 100 | 30,000 |",
                       "| cover | Ours (eq. 4) | 1 | 5.00 | 5.00 | 300 | 16,667 |",
                       "| cover | RS (eq. 5) | 0 | - | 2.00 | 99 | 20,202 |",
                       "| cover | RS (eq. 5) | 1 | - | 2.00 | 99 | 20,202 |",
                       "| cover | RM | 0 | 9.00 | 9.00 | 900 | 10,000 |",
                       "| cover | RM | 1 | - | 2.00 | 99 | 20,202 |"]


def test_table3_command_writes_json_and_markdown(tmp_path, monkeypatch):
    calls = []
    monkeypatch.setattr("dscrl.cli._train", _stand_in_trainer(calls, lambda frames: min(1.0, frames / 4000)))
    argv = ["table3", "--tasks", "loop", "--seeds", "2", "--out-dir", str(tmp_path), "--max-samples", "5000",
            "--chunk-iterations", "2", "--table1-dir", str(tmp_path / "no_table1")]
    rows = reproduce.reproduce_main(argv + ["--losses", "rm", "stl", "rs"])  # run in table order
    assert [(r["task"], r["loss"], r["seeds"], r["converged"]) for r in rows] == [("loop", loss, 2, 2)
                                                                              for loss in ("stl", "rs", "rm")]
    assert all(r["samples_mean"] == 4000 and r["target_sr"] == 0.982 for r in rows)  # 0.95 * 0.982 <= SR at 4,000
    assert [(run["seed"], run["samples"], run["wall_clock_s"]) for run in rows[0]["runs"]] == [(0, 4000, 20.0),
                                                                                             (1, 4000, 20.0)]
    assert {c[0] for c in calls} == {2, 4} and len(calls) == 12
    assert json.loads((tmp_path / "table3_turtlebot3.json").read_text()) == rows
    assert (tmp_path / "table3_turtlebot3.md").read_text() == reproduce.table3_markdown(rows)
    seeds = {json.loads((tmp_path / "loop" / "stl" / f"seed{k}" / "table3.json").read_text())["samples"]
             for k in range(2)}
    assert seeds == {4000}
    argv_seed1 = [a for a in reproduce.table3_runs("turtlebot3", ["loop"], 2, tmp_path)[1]["argv"]]
    assert argv_seed1[argv_seed1.index("--seed") + 1] == "1" and "colearn" in Path(argv_seed1[1]).read_text()
    # a variant run later adds its column; the three losses' rows stay
    variant = reproduce.reproduce_main(argv + ["--losses", "stl_phi"])
    assert [(r["loss"], r["converged"]) for r in variant] == [("stl_phi", 2)] and len(calls) == 16
    every = json.loads((tmp_path / "table3_turtlebot3.json").read_text())
    assert [r["loss"] for r in every] == ["stl", "rs", "rm", "stl_phi"]
    assert (tmp_path / "table3_turtlebot3_loop.png").stat().st_size > 10_000  # all four losses' curves
    header = next(line for line in (tmp_path / "table3_turtlebot3.md").read_text().splitlines()
                  if line.startswith("| task"))
    assert header.index("Ours (eq. 4) |") < header.index("RM |") < header.index("Ours (eq. 4) + phi steps |")


def test_table3_variant_configs_are_the_loss_plus_their_addition():
    from dscrl.recipes.config import config_from_file

    default = reproduce.table3_runs("turtlebot3", ["cover"], 1, Path("out"))
    assert [r["loss"] for r in default] == ["stl", "rs", "rm", "stl_phi"]
    with pytest.raises(ValueError, match="unknown loss 'ppo'"):
        reproduce.table3_runs("turtlebot3", ["cover"], 1, Path("out"), losses=["ppo"])
    with pytest.raises(FileNotFoundError, match="no config for Fig. 4 turtlebot3/cover/stl_phi"):
        reproduce._seed_runs("fig4", "Fig. 4", "turtlebot3", "cover", 1, Path("out"), (), ["stl_phi"])
    for task in reproduce.PAPER_TASKS:
        for variant, loss in reproduce.VARIANTS.items():
            base = config_from_file(str(reproduce.CONFIGS / "table3" / "turtlebot3" / f"{loss}_{task}.yaml"))
            with_it = config_from_file(str(reproduce.CONFIGS / "table3" / "turtlebot3" / f"{variant}_{task}.yaml"))
            assert with_it.loss == loss and with_it.planner_phi_steps > 0 and base.planner_phi_steps == 0
            changed = {k for k, v in vars(with_it).items() if vars(base)[k] != v}
            assert changed == {"planner_phi_steps"}


def test_fig4_needs_table1s_unaligned_pairs(tmp_path):
    with pytest.raises(FileNotFoundError, match="planner_phi.pt is missing"):
        reproduce.fig4_runs("turtlebot3", ["cover"], 5, tmp_path / "out", tmp_path / "table1")


def test_fig4_plot_from_synthetic_logs(tmp_path, monkeypatch):
    table1 = tmp_path / "table1"
    for needed in (table1 / "cover" / "planner_phi.pt", table1 / "controller" / "control_random_goals.pt"):
        needed.parent.mkdir(parents=True, exist_ok=True)
        needed.write_text("")

    def train(argv):  # the alignment run's log of train/success_rate against env samples
        out = Path(argv[argv.index("--out-dir") + 1])
        seed = int(argv[argv.index("--seed") + 1])
        assert argv[argv.index("--planner-checkpoint") + 1] == str(table1 / "cover" / "planner_phi.pt")
        _write_scalar(out / "logs", "train/success_rate", [(k * 1000, 0.7 + 0.02 * k + 0.01 * seed) for k in range(10)])
        (out / "results.json").write_text(json.dumps({"frames": 9000 + seed, "wall_clock_s": 60.0}))

    evaluated = []

    def evaluate(argv):  # the aligned pair on the held-out maps, as dscrl eval --json-out writes it
        evaluated.append(argv)
        seed = int(Path(argv[0]).name[-1])
        Path(argv[argv.index("--json-out") + 1]).write_text(json.dumps(
            {"success_rate": 0.5 + 0.1 * seed, "time_to_reach": 20.0, "plan_satisfaction": 0.9,
             "collision_rate": 0.1}))

    monkeypatch.setattr("dscrl.cli._train", train)
    monkeypatch.setattr("dscrl.cli._eval", evaluate)
    out = tmp_path / "fig4"
    rows = reproduce.reproduce_main(["fig4", "--tasks", "cover", "--seeds", "3", "--out-dir", str(out),
                                     "--table1-dir", str(table1), "--episodes", "50"])
    assert len(rows) == 9 and {r["loss"] for r in rows} == {"stl", "rs", "rm"}
    # each aligned pair evaluated once, under the paper's deployment, on the asked maps
    assert len(evaluated) == 9 and all(a[a.index("--deployment") + 1] == "paper" and a[a.index("--episodes") + 1]
                                       == "50" for a in evaluated)
    assert [r["sr"] for r in rows if r["loss"] == "stl"] == [0.5, 0.6, 0.7] and rows[0]["samples"] == 9000
    png = out / "fig4_turtlebot3_cover.png"
    assert png.stat().st_size > 10_000 and png.read_bytes()[:4] == b"\x89PNG"
    markdown = (out / "fig4_turtlebot3.md").read_text()
    assert "fig4_turtlebot3_cover.png" in markdown and "| cover | Ours" in markdown and "60.0 +- 8.2%" in markdown


def test_fig4_from_pretrained_aligns_the_shipped_unaligned_pair(tmp_path, monkeypatch):
    from dscrl.checkpoint import load_file, state_dict_from
    from dscrl.pretrained import load_pair

    started = []

    def train(argv):  # records the weights the alignment would start from; no run
        started.append(argv)

    evaluated = []
    monkeypatch.setattr("dscrl.cli._train", train)
    monkeypatch.setattr("dscrl.cli._eval", evaluated.append)
    out = tmp_path / "fig4"
    rows = reproduce.reproduce_main(["fig4", "--tasks", "cover", "--seeds", "1", "--losses", "rs",
                                     "--out-dir", str(out), "--from-pretrained", "--episodes", "30"])
    assert rows == [] and len(started) == 1  # nothing finished: no row, no plot
    # the start's own level first: the shipped unaligned pair on the maps the aligned pairs get
    assert evaluated[0][:3] == ["--pretrained", "turtlebot3/cover", "--unaligned"]
    assert evaluated[0][evaluated[0].index("--episodes") + 1] == "30"
    assert Path(evaluated[0][evaluated[0].index("--json-out") + 1]).parent == out / "pretrained" / "cover"
    argv = started[0]
    planner = Path(argv[argv.index("--planner-checkpoint") + 1])
    control = Path(argv[argv.index("--control-checkpoint") + 1])
    assert planner == out / "pretrained" / "cover" / "planner_phi.pt"
    shipped_planner, shipped_actor = load_pair("turtlebot3/cover").state_dicts("unaligned")
    written = state_dict_from(planner, "planner")
    assert written.keys() == shipped_planner.keys()
    assert all(torch.equal(written[k], shipped_planner[k]) for k in written)
    actor = load_file(control)["actor"]
    assert all(torch.equal(actor[k], shipped_actor[k]) for k in shipped_actor)
    with pytest.raises(SystemExit):
        reproduce.reproduce_main(["table3", "--from-pretrained"])


def test_fig4_report_only_tables_the_finished_runs_and_plots_the_started_ones(tmp_path, monkeypatch):
    table1 = tmp_path / "table1"
    for needed in (table1 / "cover" / "planner_phi.pt", table1 / "controller" / "control_random_goals.pt"):
        needed.parent.mkdir(parents=True, exist_ok=True)
        needed.write_text("")
    monkeypatch.setattr("dscrl.cli._train", lambda argv: pytest.fail("--report-only trained a run"))
    monkeypatch.setattr("dscrl.cli._eval", lambda argv: pytest.fail("--report-only evaluated a run"))
    out = tmp_path / "fig4"
    for seed in (0, 1):  # seed 0 aligned and evaluated, seed 1 still aligning, seed 2 not started
        run = out / "cover" / "stl" / f"seed{seed}"
        _write_scalar(run / "logs", "eval/success_rate", [(k * 1000, 0.5 + 0.05 * k) for k in range(3 + seed)])
    (out / "cover" / "stl" / "seed0" / "results.json").write_text(json.dumps({"frames": 2000, "wall_clock_s": 9.0}))
    (out / "cover" / "stl" / "seed0" / "eval_aligned_paper.json").write_text(json.dumps(
        {"success_rate": 0.6, "time_to_reach": 20.0, "plan_satisfaction": 0.9, "collision_rate": 0.1}))
    rows = reproduce.reproduce_main(["fig4", "--tasks", "cover", "--seeds", "3", "--losses", "stl",
                                     "--out-dir", str(out), "--table1-dir", str(table1), "--report-only"])
    assert [(r["seed"], r["sr"], r["samples"], r["start"]) for r in rows] == [(0, 0.6, 2000, "table1")]
    assert "Table I's unaligned pair aligned with each loss" in (out / "fig4_turtlebot3.md").read_text()
    assert (out / "fig4_turtlebot3_cover.png").read_bytes()[:4] == b"\x89PNG"


def test_plot_alignment_curves_levels_and_legend(tmp_path):
    import matplotlib.pyplot as plt

    runs = {}
    for label in ("Ours (eq. 4)", "RS (eq. 5)"):
        runs[label] = []
        for seed in range(2):
            log = tmp_path / label[:2] / f"s{seed}"
            _write_scalar(log, "train/success_rate", [(k * 100, 0.5 + 0.05 * k) for k in range(5)])
            runs[label].append(log)
    captured = {}
    monkeypatch_save = plt.Figure.savefig

    def keep(fig, *args, **kwargs):
        captured["ax"] = fig.axes[0]
        return monkeypatch_save(fig, *args, **kwargs)

    plt.Figure.savefig = keep
    try:
        path = plot_alignment_curves({**runs, "RM": []}, tmp_path / "fig.png",
                                     levels={"unaligned pair": 0.731, "aligned pair": 0.961}, title="cover")
    finally:
        plt.Figure.savefig = monkeypatch_save
    ax = captured["ax"]
    labels = [text.get_text() for text in ax.get_legend().get_texts()]
    assert labels == ["Ours (eq. 4) (mean of 2 seeds)", "RS (eq. 5) (mean of 2 seeds)", "unaligned pair: 73.1%",
                      "aligned pair: 96.1%"]
    assert ax.get_title() == "cover" and "(%)" in ax.get_ylabel() and "env samples" in ax.get_xlabel()
    assert path.exists() and max(ax.lines[0].get_ydata()) == pytest.approx(70.0)  # SR in %
    with pytest.raises(ValueError, match="at least one run"):
        plot_alignment_curves({"RM": []}, tmp_path / "none.png")


def test_plot_heldout_runs_one_line_per_seed_and_the_levels(tmp_path, monkeypatch):
    import matplotlib.axes

    from dscrl.plots import plot_heldout_runs

    with pytest.raises(ValueError, match="at least one run"):
        plot_heldout_runs({"ours": []}, tmp_path / "none.png")
    drawn = []
    original = matplotlib.axes.Axes.plot
    monkeypatch.setattr(matplotlib.axes.Axes, "plot", lambda self, *a, **k: drawn.append(k.get("label")) or
                        original(self, *a, **k))
    runs = {"ours": [([1e5, 2e5], [0.1, 0.5]), ([1e5, 2e5, 3e5], [0.0, 0.2, 0.6])], "RS": [([1e5], [0.0])]}
    path = plot_heldout_runs(runs, tmp_path / "t3.png", levels={"target": 0.49}, markers={"ours": [2e5, 3e5]})
    assert path.stat().st_size > 10_000
    lines = [label for label in drawn if label != "_nolegend_"]
    assert lines == ["ours (2 seeds)", None, None, None, "RS (1 seed)"]  # 3 seed lines + 2 crosses, labelled once


def test_report_only_trains_nothing_and_marks_unfinished_runs(tmp_path, monkeypatch):
    calls = []
    monkeypatch.setattr("dscrl.cli._train", _stand_in_trainer(calls, lambda frames: 0.2))
    argv = ["table3", "--tasks", "cover", "--seeds", "3", "--out-dir", str(tmp_path), "--chunk-iterations", "2",
            "--table1-dir", str(tmp_path / "no_table1"), "--losses", "stl"]
    run = tmp_path / "cover" / "stl" / "seed0"
    reproduce.train_until_converged(run, ["--out-dir", str(run)], target=0.9, chunk=2, max_samples=4000)  # gave up
    seed1 = tmp_path / "cover" / "stl" / "seed1"
    with pytest.raises(KeyboardInterrupt):  # stopped half-way: one chunk recorded
        monkeypatch.setattr("dscrl.cli._train", _stand_in_trainer(calls, lambda frames: 0.2, fail_at=4))
        reproduce.train_until_converged(seed1, ["--out-dir", str(seed1)], target=0.9, chunk=2, max_samples=1e6)
    calls.clear()
    monkeypatch.setattr("dscrl.cli._train", lambda argv: pytest.fail("--report-only trained"))
    rows = reproduce.reproduce_main(argv + ["--report-only", "--max-samples", "4000"])
    assert calls == [] and not (seed1 / "table3.json").exists()  # seed 2 never started: not a seed of the report
    assert [(r["seeds"], r["converged"], r["unfinished"]) for r in rows] == [(2, 0, 1)]
    markdown = (tmp_path / "table3_turtlebot3.md").read_text()
    assert "| - (0/2 seeds, 1 unfinished, up to" in markdown and "--report-only" in markdown
    assert (tmp_path / "table3_turtlebot3_cover.png").exists()


TINY_TABLE3 = ("--num-maps 4 --eval-maps 4 --eval-episodes 4 --num-envs 4 --resolution 64 --frames-per-batch 128 "
               "--minibatch-size 64 --ppo-epochs 1 --control-batches 1 --planner-updates 1 --planner-batch 2 "
               "--subgoal-budget 5 --horizon 8 --plot-episodes 0 --threads 1").split()


def test_table3_jobs_trains_the_runs_side_by_side_as_one_after_another_does(tmp_path):
    def table3(folder, *options):
        return reproduce.reproduce_main(["table3", "--tasks", "loop", "--losses", "rs", "--seeds", "2",
                                         "--max-samples", "1000", "--chunk-iterations", "1", "--table1-dir",
                                         str(tmp_path / "none"), "--out-dir", str(tmp_path / folder), *options,
                                         "--override", *TINY_TABLE3])

    serial, side_by_side = table3("serial"), table3("jobs", "--jobs", "2")
    keys = ("task", "loss", "seeds", "converged", "samples_run_max", "samples_mean")
    assert [{k: r[k] for k in keys} for r in side_by_side] == [{k: r[k] for k in keys} for r in serial]
    for seed in range(2):  # the same training, in another process
        curves = [reproduce.heldout_curve(tmp_path / folder / "loop" / "rs" / f"seed{seed}")[:2]
                  for folder in ("serial", "jobs")]
        assert curves[0] == curves[1] and len(curves[0][0]) >= 1
        log = tmp_path / "jobs" / "logs" / f"loop_rs_seed{seed}.log"
        assert "aligning" in log.read_text()  # each run's output in its own log


def test_table3_refuses_bad_jobs_and_bad_run_options_before_training(tmp_path, monkeypatch, capsys):
    monkeypatch.setattr("dscrl.cli._train", lambda argv: pytest.fail("trained"))
    base = ["table3", "--tasks", "loop", "--seeds", "1", "--out-dir", str(tmp_path)]
    for argv, message in ((base + ["--jobs", "0"], "--jobs must be >= 1, got 0"),
                          (["fig4", "--jobs", "2", "--out-dir", str(tmp_path)], "--jobs is for table3"),
                          (base + ["--jobs", "2", "--override", "--num-envs", "-3"], "--num-envs")):
        with pytest.raises(SystemExit):
            reproduce.reproduce_main(argv)
        assert message in capsys.readouterr().err
    assert not (tmp_path / "loop").exists() and not (tmp_path / "logs").exists()  # nothing started
