"""examples/milp_comparison.py: stlpy's MILP of the Loop task, solved by HiGHS (optional peers)."""

import json
import subprocess
import sys
from pathlib import Path

import pytest

pytest.importorskip("stlpy")
pytest.importorskip("highspy")

SCRIPT = Path(__file__).resolve().parents[1] / "examples" / "milp_comparison.py"


def test_milp_paths_satisfy_the_loop_task_on_the_maps_signed_distance_field(tmp_path):
    out = tmp_path / "milp.json"
    subprocess.run([sys.executable, str(SCRIPT), "--horizons", "20", "--sweep-maps", "1", "--maps", "1",
                    "--horizon", "20", "--time-limit", "60", "--out", str(out)], check=True, capture_output=True)
    row = json.loads(out.read_text())["sweep"][0]
    assert row["horizon"] == 20 and row["binaries"] > 0
    # the MILP's encoding is conservative (inscribed squares, grown obstacles): an optimal path
    # satisfies phi on the exact signed distance field too
    assert row["optimal"] == row["paths_found"] == 1
    assert row["phi_satisfied"] == 1 and min(row["phi"]) > 0


def test_milp_paths_tracked_by_a_trained_loop_runs_controller(tmp_path):
    from dscrl.recipes.colearn import main
    from dscrl.recipes.config import parse_config

    run = tmp_path / "loop"
    main(parse_config(("--task loop --horizon 8 --num-maps 2 --eval-maps 2 --eval-episodes 2 --num-envs 2 "
                       "--resolution 64 --frames-per-batch 32 --minibatch-size 16 --ppo-epochs 1 --control-batches 1 "
                       "--planner-updates 1 --planner-batch 2 --subgoal-budget 5 --planner-pretrain-steps 2 "
                       "--planner-pretrain-batch 2 --control-pretrain-frames 32 --plot-episodes 0 --iterations 1 "
                       f"--threads 1 --mode two-stage --out-dir {run}").split()))
    out = tmp_path / "milp.json"
    subprocess.run([sys.executable, str(SCRIPT), "--run", str(run), "--horizons", "8", "--sweep-maps", "1",
                    "--maps", "2", "--horizon", "8", "--time-limit", "20", "--out", str(out)], check=True,
                   capture_output=True)
    tracking = json.loads(out.read_text())["tracking"]
    assert tracking["milp"]["horizon"] == 8 and tracking["milp"]["solves"]["maps"] == 2
    assert 0 <= tracking["milp"]["sr"] <= 1 and 0 <= tracking["planner"]["sr"] <= 1
    assert tracking["milp"]["successes"] == round(tracking["milp"]["sr"] * 2)
    for name in ("milp", "planner"):  # every episode ends one way: completed, collided or stalled
        outcomes = tracking[name]["outcomes"]
        assert outcomes["completed"] + outcomes["collided"] + outcomes["stalled"] == 2
        assert outcomes["completed"] >= round(tracking[name]["sr"] * 2)


def _script():
    import importlib.util

    spec = importlib.util.spec_from_file_location("milp_comparison", SCRIPT)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_an_obstacle_margin_keeps_the_milp_path_that_much_further_from_every_obstacle():
    import torch

    from dscrl.maps import LayoutGenerator, MapPool
    from dscrl.planner.policy import _sample_at
    from dscrl.tasks import make_task

    milp = _script()
    task = make_task("loop", "turtlebot3", horizon=20, M=2)
    pool = MapPool.generate(LayoutGenerator.from_preset("turtlebot3", keep_free=task.keep_free), 1, seed=10_000,
                            progress=False)
    layout, margin = pool.layouts[0], 0.05
    clearance = {}
    for m in (0.0, margin):
        result = milp.solve_loop(task, layout, layout.start, 0.2, 60.0, 1, margin=m)
        assert result["path"] is not None
        path = torch.as_tensor(result["path"], dtype=torch.float32)[None, 1:]
        extent = pool.extent[:1].float()
        clearance[m] = float(_sample_at(pool.sdf[:1, None], path, extent[:, :2], extent[:, 2:]).min())
    # the encoding is conservative (grown polygons outside the drawn shapes), so every position
    # keeps at least the radius plus the margin, up to the SDF's bilinear reading of one cell
    cell = float(pool.extent[0, 2] - pool.extent[0, 0]) / pool.sdf.shape[-1]
    assert clearance[0.0] >= task.robot_radius - cell
    assert clearance[margin] >= task.robot_radius + margin - cell
    with pytest.raises(SystemExit):
        milp.main(["--obstacle-margin", "0.7", "--horizons", "5"])


def test_a_config_run_resumes_from_its_solves_and_writes_its_table_and_plot(tmp_path, capsys):
    milp = _script()
    config = tmp_path / "tiny.yaml"
    config.write_text("options:\n  horizons: [12]\n  sweep_maps: 1\n  time_limit: 30\n  obstacle_margin: 0.0\n")
    out = tmp_path / "milp.json"
    first = milp.main(["--config", str(config), "--out", str(out)])
    assert first["sweep"][0]["horizon"] == 12 and first["sweep"][0]["maps"] == 1  # the config's options
    solves = out.with_suffix(".solves.jsonl")
    assert len(solves.read_text().splitlines()) == 1
    assert "| 12 |" in out.with_suffix(".md").read_text() and out.with_suffix(".png").stat().st_size > 0
    with open(solves, "a") as cut:  # a kill mid-write leaves half a line: that solve runs again
        cut.write('{"key": "x", "res')
    again = milp.main(["--config", str(config), "--out", str(out), "--sweep-maps", "2"])  # a flag overrides
    printed = capsys.readouterr().out
    assert "1 solves read back" in printed and "not a complete solve record" in printed
    assert again["sweep"][0]["maps"] == 2
    assert again["sweep"][0]["solve_s"][0] == first["sweep"][0]["solve_s"][0]  # read back, not solved again
    bad = tmp_path / "bad.yaml"
    bad.write_text("options:\n  horizonz: [12]\n")
    with pytest.raises(SystemExit):
        milp.main(["--config", str(bad), "--out", str(out)])
    assert "unknown options ['horizonz']" in capsys.readouterr().err


def test_the_published_configs_are_the_scripts_options():
    milp = _script()
    for config in sorted((SCRIPT.parents[1] / "configs" / "milp").rglob("*.yaml")):
        args = milp.parser_with_config(["--config", str(config)]).parse_args(["--config", str(config)])
        assert args.run == "turtlebot3/loop" and args.horizon == 100 and args.maps == 20, config
