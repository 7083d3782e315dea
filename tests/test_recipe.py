"""Two-iteration smoke runs of the co-learning recipe, the loss swap, and resuming."""

import json
from pathlib import Path

import pytest
import torch

from dscrl.recipes.colearn import main, parse_config

TINY = ("--task sequence --horizon 8 --num-maps 4 --eval-maps 4 --eval-episodes 4 --num-envs 4 "
        "--resolution 64 --frames-per-batch 128 --minibatch-size 64 --ppo-epochs 1 --control-batches 1 "
        "--planner-updates 1 --planner-batch 2 --subgoal-budget 5 --planner-pretrain-steps 2 "
        "--planner-pretrain-batch 4 --control-pretrain-frames 128 --plot-episodes 2").split()


@pytest.mark.parametrize("loss,mode", [("stl", "two-stage"), ("rs", "colearn"), ("rm", "colearn")])
def test_two_iterations_of_each_planner_loss(tmp_path, capsys, loss, mode):
    report = main(parse_config(TINY + ["--mode", mode, "--loss", loss, "--iterations", "2",
                                       "--out-dir", str(tmp_path)]))
    if mode == "two-stage":  # the unaligned pair is evaluated before alignment
        assert report["results"]["unaligned"]["episodes"] == 4
        assert (tmp_path / "planner_phi.pt").exists() and (tmp_path / "control_random_goals.pt").exists()
    assert report["iteration"] == 2
    assert report["frames"] > 0
    aligned = report["results"]["aligned"]
    assert aligned["episodes"] == 4 and 0.0 <= aligned["success_rate"] <= 1.0
    assert aligned["plan_segments_blocked"] in (0.0, 0.25, 0.5, 0.75, 1.0)  # measured on each of the 4 plans
    assert (tmp_path / "checkpoint.pt").exists() and (tmp_path / "episodes_aligned.png").exists()
    assert (tmp_path / "logs" / "scalars" / "train" / "success_rate.csv").exists()
    assert json.loads((tmp_path / "results.json").read_text())["config"]["loss"] == loss
    if mode == "two-stage":  # `dscrl eval` of both pairs, with another deployment projection
        from dscrl.cli import _eval

        # replanning off unless asked (it is on by default): the comparisons below are against the plain plan
        deployment = ["--episodes", "3", "--plan-segments", "2", "--plan-preferred-clearance", "0.05",
                      "--plan-min-room", "0"]
        results = {}
        for name, extra in (("aligned", []), ("unaligned", ["--unaligned"]),
                            ("swapped", ["--planner-checkpoint", str(tmp_path / "planner_phi.pt"),
                                         "--control-checkpoint", str(tmp_path / "control_random_goals.pt"),
                                         "--json-out", str(tmp_path / "swapped.json"),
                                         "--episodes-out", str(tmp_path / "swapped.csv"),
                                         "--plot-out", str(tmp_path / "swapped.png")]),
                            ("best_of_4", ["--plan-candidates", "4"]),
                            ("refined", ["--plan-refine-steps", "20", "--plan-refine-segments", "4"]),
                            ("wide", ["--plan-min-room", "0.05", "--plan-replan-rounds", "1"]),
                            ("sampled", ["--control-actions", "sample"]),
                            ("monitored", ["--collision-monitor", "on", "--collision-monitor-margin", "0.03",
                                           "--forward-only", "on"]),
                            ("steered", ["--collision-monitor", "on", "--collision-monitor-steer", "on"])):
            results[name] = _eval([str(tmp_path), *deployment, *extra])
            assert results[name].episodes == 3 and 0.0 <= results[name].success_rate <= 1.0
        # the final checkpoint with the pre-alignment weights swapped in is the unaligned pair
        swapped, unaligned = (results[name].as_dict() for name in ("swapped", "unaligned"))
        assert swapped.keys() == unaligned.keys()
        for key, value in swapped.items():  # a time to reach with no success is NaN in both
            # float32 sums may round differently from one process to the next (CI saw 2e-8)
            assert value == pytest.approx(unaligned[key], rel=1e-6, abs=1e-6, nan_ok=True), key
        written = json.loads((tmp_path / "swapped.json").read_text())
        assert written.keys() == results["swapped"].as_dict().keys() | {"commit"} and written["commit"]
        assert (tmp_path / "swapped.png").stat().st_size > 0
        # one CSV row per episode, whose successes and times give the summary's SR and TtR
        import csv
        import math

        with open(tmp_path / "swapped.csv", newline="") as f:
            rows = list(csv.DictReader(f))
        assert [int(row["episode"]) for row in rows] == [0, 1, 2]
        won = [float(row["time_s"]) for row in rows if row["success"] == "True"]
        assert len(won) / 3 == pytest.approx(swapped["success_rate"])
        assert (sum(won) / len(won) if won else math.nan) == pytest.approx(swapped["time_to_reach"], nan_ok=True)
        # the best of 4 plans by exact phi satisfies phi at least as often as the deterministic plan
        assert results["best_of_4"].plan_satisfaction >= results["aligned"].plan_satisfaction
        # refinement never turns a plan that satisfies phi into one that does not
        assert results["refined"].plan_satisfaction >= results["aligned"].plan_satisfaction
        # ... nor does replanning round tight passages
        assert results["wide"].plan_satisfaction >= results["aligned"].plan_satisfaction
        # the controller's actions drawn instead of its mean: same plans, so the same phi
        assert results["sampled"].plan_satisfaction == results["aligned"].plan_satisfaction
        # the failure report of examples/ reads the same run
        import runpy
        import sys

        argv, sys.argv = sys.argv, ["plan_margin_report.py", str(tmp_path), "--episodes", "3"]
        try:
            runpy.run_path(str(Path(__file__).parents[1] / "examples" / "plan_margin_report.py"), run_name="__main__")
        finally:
            sys.argv = argv
        assert "failures of 3" in capsys.readouterr().out
        with pytest.raises(SystemExit, match="--plan-candidates must be >= 1"):
            _eval([str(tmp_path), "--episodes", "2", "--plan-candidates", "0"])
        with pytest.raises(SystemExit, match="--plan-replan-rounds must be >= 1"):
            _eval([str(tmp_path), "--episodes", "2", "--plan-replan-rounds", "0"])
        from dscrl.checkpoint import CheckpointError

        with pytest.raises(CheckpointError, match="does not exist"):
            _eval([str(tmp_path), "--episodes", "2", "--control-checkpoint", str(tmp_path / "nope.pt")])
        with pytest.raises(CheckpointError, match="no 'actor' weights"):
            _eval([str(tmp_path), "--episodes", "2", "--control-checkpoint", str(tmp_path / "planner_phi.pt")])


def test_resume_continues_from_the_same_iteration_with_the_same_pid_state(tmp_path):
    args = TINY + ["--mode", "colearn", "--out-dir", str(tmp_path)]
    first = main(parse_config(args + ["--iterations", "1"]))
    saved = torch.load(tmp_path / "checkpoint.pt", weights_only=True)
    assert first["iteration"] == 1 and saved["counters"]["iteration"] == 1
    # The checkpoint says iteration 1 is done; --resume with 2 iterations picks it up from there.
    second = main(parse_config(args + ["--iterations", "2", "--resume"]))
    assert second["resumed"]
    resumed = torch.load(tmp_path / "checkpoint.pt", weights_only=True)
    assert resumed["counters"]["iteration"] == 2
    assert resumed["planner_loss"]["lagrangian.num_updates"] > saved["planner_loss"]["lagrangian.num_updates"]
    assert second["iteration"] == 2
    assert second["frames"] > first["frames"]


def test_a_controller_with_the_next_subgoal_and_near_range_lidar_aligns_on_deployed_plans_and_reloads(tmp_path):
    from dscrl.recipes.colearn import config_from_checkpoint, make_controller, make_env
    from dscrl.maps import LayoutGenerator, MapPool

    args = TINY + ["--mode", "colearn", "--iterations", "1", "--control-lookahead", "--control-near-range", "0.5",
                   "--align-on-deployed-plans", "--control-subgoal-time", "--plan-refine-steps", "10",
                   "--out-dir", str(tmp_path)]
    report = main(parse_config(args))
    assert report["iteration"] == 1
    state = torch.load(tmp_path / "checkpoint.pt", weights_only=True)
    cfg = config_from_checkpoint(state)
    assert cfg.control_lookahead and cfg.control_near_range == 0.5
    pool = MapPool.generate(LayoutGenerator.from_preset("turtlebot3"), num_maps=2, resolution=64, seed=0, progress=False)
    actor, _ = make_controller(cfg, make_env(cfg, pool, 2, seed=0))
    actor.load_state_dict(state["actor"])  # same inputs, same shapes
    assert "next_goal_obs" in actor.in_keys and "subgoal_time" in actor.in_keys
    # a checkpoint written before these options existed is read with the values it was trained with
    assert cfg.plan_segments == 3 and cfg.plan_preferred_clearance == 0.1  # today's deployment defaults
    for option in ("control_lookahead", "control_near_range", "plan_segments", "plan_preferred_clearance",
                   "control_subgoal_time", "plan_refine_steps", "plan_min_room", "control_actions"):
        del state["config"][option]
    old = config_from_checkpoint(state)
    assert old.plan_min_room == 0.0 and old.control_actions == "mean"  # what those runs were evaluated with
    assert not old.control_lookahead and old.control_near_range == 0.0
    assert not old.control_subgoal_time and old.plan_refine_steps == 0
    assert old.plan_segments == 0 and old.plan_preferred_clearance == 0.0


@pytest.mark.parametrize("group", [0, 2])
def test_planner_only_alignment_keeps_the_controller_frozen(tmp_path, group):
    # group 2: the planner phase samples 2 plans for each of its (map, start)s, leave-one-out baseline
    report = main(parse_config(TINY + ["--mode", "two-stage", "--iterations", "1", "--control-batches", "0",
                                       "--planner-batch", "4", "--planner-group-size", str(group),
                                       "--out-dir", str(tmp_path)]))
    assert report["iteration"] == 1 and report["frames"] > 0
    state = torch.load(tmp_path / "checkpoint.pt", weights_only=True)
    before = torch.load(tmp_path / "control_random_goals.pt", weights_only=True)["actor"]
    for name, value in state["actor"].items():
        torch.testing.assert_close(value, before[name])
    phi_only = torch.load(tmp_path / "planner_phi.pt", weights_only=True)
    assert any(not torch.equal(value, phi_only[name]) for name, value in state["planner"].items())


def test_control_only_alignment_keeps_the_planner_frozen(tmp_path):
    # planner_updates 0: PPO on the frozen planner's deployed plans (a final control phase)
    report = main(parse_config(TINY + ["--mode", "two-stage", "--iterations", "2", "--planner-updates", "0",
                                       "--align-on-deployed-plans", "--out-dir", str(tmp_path)]))
    assert report["iteration"] == 2 and report["frames"] > 0
    state = torch.load(tmp_path / "checkpoint.pt", weights_only=True)
    phi_only = torch.load(tmp_path / "planner_phi.pt", weights_only=True)
    for name, value in state["planner"].items():
        torch.testing.assert_close(value, phi_only[name])
    before = torch.load(tmp_path / "control_random_goals.pt", weights_only=True)["actor"]
    assert any(not torch.equal(value, before[name]) for name, value in state["actor"].items())
    # its episodes' success is logged apart from the alignment's score
    scalars = tmp_path / "logs" / "scalars" / "train"
    assert (scalars / "control_success_rate.csv").exists() and not (scalars / "success_rate.csv").exists()


def test_an_iteration_that_trains_nothing_is_refused(tmp_path, capsys):
    with pytest.raises(SystemExit):
        main(parse_config(TINY + ["--control-batches", "0", "--planner-updates", "0", "--out-dir", str(tmp_path)]))
    assert "would train nothing" in capsys.readouterr().err
    assert not tmp_path.joinpath("logs").exists()  # refused before anything was written


def test_the_pathwise_estimator_fits_and_logs_the_length_model(tmp_path):
    report = main(parse_config(TINY + ["--mode", "two-stage", "--iterations", "1", "--control-batches", "0",
                                       "--planner-batch", "4", "--planner-group-size", "2",
                                       "--planner-estimator", "pathwise", "--out-dir", str(tmp_path)]))
    assert report["config"]["planner_estimator"] == "pathwise"
    slope = (tmp_path / "logs" / "scalars" / "train" / "planner_reward_slope.csv").read_text().split()
    assert len(slope) == 1 and float(slope[0].split(",")[1]) >= 0.0   # one iteration, a slope never below 0
    with pytest.raises(SystemExit):
        parse_config(TINY + ["--planner-estimator", "reinforce"])


@pytest.mark.parametrize("group", [1, 3, -2])
def test_a_planner_group_size_that_cannot_split_the_batch_is_refused(tmp_path, group, capsys):
    with pytest.raises(SystemExit):
        main(parse_config(TINY + ["--planner-batch", "4", "--planner-group-size", str(group), "--out-dir", str(tmp_path)]))
    assert "--planner-group-size" in capsys.readouterr().err


def test_projected_samples_without_a_projection_are_refused(tmp_path, capsys):
    with pytest.raises(SystemExit):
        main(parse_config(TINY + ["--align-projected-samples", "--plan-clearance", "-1", "--out-dir", str(tmp_path)]))
    assert "--align-projected-samples" in capsys.readouterr().err


def test_continuing_a_finished_run_restarts_lambda_and_keeps_the_original(tmp_path):
    import importlib.util

    spec = importlib.util.spec_from_file_location("continue_alignment", Path(__file__).parents[1] / "examples" / "continue_alignment.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    run, new = tmp_path / "run", tmp_path / "continued"
    main(parse_config(TINY + ["--mode", "two-stage", "--iterations", "1", "--out-dir", str(run)]))
    original = torch.load(run / "checkpoint.pt", weights_only=True)
    report = module.continue_alignment([str(run), str(new), "--more-iterations", "2", "--lambda-restart", "0.25",
                                        "--control-batches", "0", "--planner-batch", "4", "--planner-group-size", "2",
                                        "--collision-monitor", "on", "--align-projected-samples", "on"])
    assert report["iteration"] == 3 and report["config"]["planner_group_size"] == 2
    assert report["config"]["align_projected_samples"] is True
    assert report["config"]["collision_monitor"] is True and report["config"]["horizon"] == 8  # the run's own options
    state = torch.load(new / "checkpoint.pt", weights_only=True)
    # one PID update per planner update from 0.25 (the cost is >= 0, so lambda only rises from there)
    assert int(state["planner_loss"]["lagrangian.num_updates"]) == int(original["planner_loss"]["lagrangian.num_updates"]) + 2
    assert 0.25 <= float(state["planner_loss"]["lagrangian.value"]) < float(original["planner_loss"]["lagrangian.value"])
    for name, value in state["actor"].items():  # control-batches 0: the controller stays as it was
        torch.testing.assert_close(value, original["actor"][name])
    kept = torch.load(run / "checkpoint.pt", weights_only=True)  # the finished run is left as it was
    assert kept["counters"]["iteration"] == 1
    assert all(torch.equal(value, original["planner"][name]) for name, value in kept["planner"].items())
    with pytest.raises(SystemExit):
        module.parse_args([str(run), str(new), "--more-iterations", "0"])

    # the gradient-agreement diagnostic reads the continued run: cosines are cosines, norms positive
    spec = importlib.util.spec_from_file_location("agreement", Path(__file__).parents[1] / "examples" / "planner_gradient_agreement.py")
    agreement = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(agreement)
    figures = agreement.gradient_agreement([str(new), "--batch", "4", "--group-size", "2", "--projected-samples", "on",
                                            "--exploration-scale", "0.05", "--json-out", str(tmp_path / "agree.json")])
    assert -1.0 <= figures["cosine_pg"] <= 1.0 and -1.0 <= figures["cosine_phi"] <= 1.0
    assert figures["norm_phi"] > 0 and figures["projected_samples"] and figures["exploration_scale"] == 0.05
    assert (tmp_path / "agree.json").exists()
    with pytest.raises(SystemExit):
        agreement.parse_args([str(new), "--batch", "4", "--group-size", "3"])


def test_a_one_layer_multi_hypothesis_planner_aligns_and_any_planner_checkpoint_evaluates(tmp_path):
    """The recommended decoder (one layer, K plans split at the heads) co-learns, and
    `dscrl eval` and `--planner-checkpoint` rebuild whatever decoder a planner file holds."""
    from dscrl.cli import _eval
    from dscrl.planner import PlanningPolicy

    run = tmp_path / "k2"
    report = main(parse_config(TINY + ["--mode", "two-stage", "--iterations", "1", "--planner-layers", "1",
                                       "--planner-hypotheses", "2", "--planner-max-queries", "4",
                                       "--planner-d-model", "32", "--planner-dim-feedforward", "48",
                                       "--out-dir", str(run)]))
    assert report["iteration"] == 1 and report["results"]["aligned"]["episodes"] == 4
    saved = torch.load(run / "checkpoint.pt", weights_only=True)
    expected = {"d_model": 32, "dim_feedforward": 48, "num_layers": 1, "refine": True, "hypotheses": 2,
                "hypothesis_split": "heads", "steps_per_query": 2,  # 8 steps from at most 4 queries
                "refine_passes": 1, "refine_local": False}
    assert PlanningPolicy.architecture(saved["planner"]) == expected
    assert PlanningPolicy.architecture(torch.load(run / "planner_phi.pt", weights_only=True)) == expected
    # the run's own pairs ...
    deployment = ["--episodes", "2", "--plan-min-room", "0"]
    for extra in ([], ["--unaligned"]):
        assert _eval([str(run), *deployment, *extra]).episodes == 2
    # ... and a two-layer one-plan planner of other sizes swapped into it
    other = PlanningPolicy(horizon=8, num_layers=2, d_model=16, dim_feedforward=24)
    torch.save(other.state_dict(), tmp_path / "other.pt")
    assert _eval([str(run), *deployment, "--planner-checkpoint", str(tmp_path / "other.pt")]).episodes == 2
    # a run started from a phi-trained planner takes its decoder, whatever the command line says
    started = tmp_path / "from_k2"
    main(parse_config(TINY + ["--mode", "two-stage", "--iterations", "1", "--control-batches", "0",
                              "--planner-checkpoint", str(run / "planner_phi.pt"), "--out-dir", str(started)]))
    resumed = torch.load(started / "checkpoint.pt", weights_only=True)
    assert resumed["config"]["planner_layers"] == 1 and resumed["config"]["planner_hypotheses"] == 2
    assert resumed["config"]["planner_d_model"] == 32
    assert PlanningPolicy.architecture(resumed["planner"]) == expected


def test_a_state_dict_that_is_not_a_planner_is_named():
    from dscrl.planner import PlanningPolicy

    with pytest.raises(ValueError, match="not a PlanningPolicy state_dict"):
        PlanningPolicy.architecture({"actor.weight": torch.zeros(2)})


def test_default_threads_are_the_free_cores_between_one_and_two(monkeypatch):
    import os

    from dscrl.recipes import build
    from dscrl.recipes.build import set_threads

    before = torch.get_num_threads()
    monkeypatch.setattr(os, "sched_getaffinity", lambda pid: {0, 1, 2, 3}, raising=False)
    monkeypatch.setattr(build, "runnable_elsewhere", lambda: None)  # the load average's branch first
    try:
        monkeypatch.setattr(os, "getloadavg", lambda: (3.2, 0.0, 0.0))
        assert set_threads(0) == 1 and torch.get_num_threads() == 1  # 4 cores, 3 busy
        monkeypatch.setattr(os, "getloadavg", lambda: (0.4, 0.0, 0.0))
        assert set_threads(0) == 2  # never more than 2 by default
        monkeypatch.setattr(os, "getloadavg", lambda: (9.0, 0.0, 0.0))
        assert set_threads(0) == 1 and set_threads(3) == 3  # an explicit count is kept
        # where the runnable tasks can be read, they decide, not a load average left by ended work
        monkeypatch.setattr(build, "runnable_elsewhere", lambda: 0)
        assert set_threads(0) == 2
        monkeypatch.setattr(build, "runnable_elsewhere", lambda: 3)
        assert set_threads(0) == 1
    finally:
        torch.set_num_threads(before)


def test_runnable_elsewhere_reads_the_running_field_less_the_reader(tmp_path):
    from dscrl.recipes.build import runnable_elsewhere

    loadavg = tmp_path / "loadavg"
    loadavg.write_text("1.02 1.18 1.85 3/345 12345\n")
    assert runnable_elsewhere(reads=2, interval_s=0.0, path=str(loadavg)) == 2
    loadavg.write_text("garbage\n")
    assert runnable_elsewhere(reads=1, path=str(loadavg)) is None
    assert runnable_elsewhere(reads=1, path=str(tmp_path / "missing")) is None


def test_evaluations_on_the_same_held_out_maps_share_one_pool_and_its_lidar_table(monkeypatch):
    from dscrl.envs import lidar
    from dscrl.maps import LayoutGenerator, MapPool
    from dscrl.recipes.build import forget_held_out_pools, held_out_pool, make_env
    from dscrl.recipes.config import Config
    from dscrl.tasks import make_task

    cfg, task = Config(task="loop", resolution=64), make_task("loop")
    first = held_out_pool(cfg, task, 3, 123)
    expected = MapPool.generate(LayoutGenerator.from_preset("turtlebot3", keep_free=task.keep_free), num_maps=3,
                                resolution=64, seed=123)
    assert torch.equal(torch.as_tensor(first.mask), torch.as_tensor(expected.mask))  # the maps of that seed
    builds = []
    build = lidar.PolarRangeTable.from_masks.__func__
    monkeypatch.setattr(lidar.PolarRangeTable, "from_masks",
                        classmethod(lambda cls, *a, **k: builds.append(1) or build(cls, *a, **k)))
    for _ in range(2):  # e.g. the paper's and the full deployment of one pair
        make_env(cfg, held_out_pool(cfg, task, 3, 123), 3, seed=123).close()
    assert held_out_pool(cfg, task, 3, 123) is first and len(builds) == 1
    assert held_out_pool(cfg, task, 3, 124) is not first  # another seed, other maps
    again = held_out_pool(cfg, task, 3, 123)
    forget_held_out_pools()  # reproduce, once a task's evaluations are done: the table is freed
    assert held_out_pool(cfg, task, 3, 123) is not again


def test_a_run_trained_in_chunks_in_one_process_keeps_its_maps_and_trains_as_with_fresh_ones(tmp_path, monkeypatch):
    """Table III trains a run in chunks in one process: the later chunks reuse the maps and their
    LiDAR tables (no build), and the run ends exactly where chunks with freshly drawn maps end."""
    from dscrl.envs import lidar
    from dscrl.recipes.build import forget_held_out_pools

    builds = []
    build = lidar.PolarRangeTable.from_masks.__func__
    monkeypatch.setattr(lidar.PolarRangeTable, "from_masks",
                        classmethod(lambda cls, *a, **k: builds.append(1) or build(cls, *a, **k)))

    def two_chunks(out, fresh_maps: bool) -> tuple[dict, int]:
        for iterations in (1, 2):
            if fresh_maps:
                forget_held_out_pools()
            before = len(builds)
            report = main(parse_config(TINY + ["--mode", "colearn", "--iterations", str(iterations), "--out-dir",
                                               str(out)] + (["--resume"] if iterations > 1 else [])))
        return report, len(builds) - before  # the LiDAR tables the second chunk built

    forget_held_out_pools()
    fresh, fresh_builds = two_chunks(tmp_path / "fresh", True)
    kept, kept_builds = two_chunks(tmp_path / "kept", False)
    assert fresh_builds >= 2 and kept_builds == 0  # training and held-out maps: built again, or kept
    for key in ("success_rate", "mean_robustness", "time_to_reach", "collision_rate"):
        assert kept["results"]["aligned"][key] == pytest.approx(fresh["results"]["aligned"][key], nan_ok=True, abs=0)
    assert kept["frames"] == fresh["frames"]
    forget_held_out_pools()


def test_eval_every_logs_held_out_sr_at_those_iterations_and_the_last_one_equals_the_final_evaluation(tmp_path):
    import csv

    report = main(parse_config(TINY + ["--mode", "colearn", "--iterations", "4", "--eval-every", "2",
                                       "--out-dir", str(tmp_path)]))
    with open(tmp_path / "logs" / "scalars" / "eval" / "success_rate.csv") as rows:
        logged = [tuple(map(float, row)) for row in csv.reader(rows)]
    train_steps = []
    with open(tmp_path / "logs" / "scalars" / "train" / "success_rate.csv") as rows:
        train_steps = [float(row[0]) for row in csv.reader(rows)]
    # one point after iterations 2 and 4, at the env samples those iterations ended on
    assert [step for step, _ in logged] == [train_steps[1], train_steps[3]]
    assert all(0.0 <= sr <= 1.0 for _, sr in logged)
    # the last point is the pair the run ends with, on the same maps: its final evaluation
    assert logged[-1][1] == report["results"]["aligned"]["success_rate"]


def test_two_stage_eval_every_starts_the_curve_at_the_unaligned_pair(tmp_path):
    import csv

    report = main(parse_config(TINY + ["--mode", "two-stage", "--iterations", "2", "--eval-every", "2",
                                       "--out-dir", str(tmp_path)]))
    with open(tmp_path / "logs" / "scalars" / "eval" / "success_rate.csv") as rows:
        logged = [tuple(map(float, row)) for row in csv.reader(rows)]
    with open(tmp_path / "logs" / "scalars" / "train" / "success_rate.csv") as rows:
        train_steps = [float(row[0]) for row in csv.reader(rows)]
    # Fig. 4's first point: the unaligned pair on the same maps, before the alignment's first sample
    assert len(logged) == 2 and logged[0][0] < train_steps[0] and logged[1][0] == train_steps[1]
    assert logged[0][1] == report["results"]["unaligned"]["success_rate"]
    assert logged[1][1] == report["results"]["aligned"]["success_rate"]


def test_align_keep_best_ends_with_the_pair_of_the_best_validation_iteration(tmp_path, capsys):
    import csv

    from dscrl.checkpoint import load_file

    main(parse_config(TINY + ["--mode", "colearn", "--iterations", "4", "--eval-every", "1", "--align-keep-best",
                              "--out-dir", str(tmp_path)]))
    with open(tmp_path / "logs" / "scalars" / "eval" / "validation_success_rate.csv") as rows:
        scores = [float(row[1]) for row in csv.reader(rows)]
    assert len(scores) == 4
    best = load_file(tmp_path / "aligned_best.pt", "best")
    assert best["iteration"] == 1 + scores.index(max(scores))      # the first iteration with the top score
    assert best["validation_success_rate"] == max(scores)
    final = load_file(tmp_path / "checkpoint.pt", "checkpoint")     # what dscrl eval reads as the aligned pair
    for key in ("planner", "actor"):
        for name, tensor in best[key].items():
            assert torch.equal(final[key][name], tensor), f"{key}.{name} is not the kept pair's"
    with pytest.raises(SystemExit):
        parse_config(TINY + ["--align-keep-best"])           # nothing evaluated to choose from
    assert "--align-keep-best picks among the pairs evaluated every --eval-every" in capsys.readouterr().err


def test_a_planner_with_more_refinement_passes_trains_saves_and_restarts_from_its_weights(tmp_path):
    from dscrl.checkpoint import load_file
    from dscrl.planner import PlanningPolicy

    main(parse_config(TINY + ["--mode", "unaligned", "--planner-refine-passes", "2", "--out-dir", str(tmp_path / "a")]))
    saved = load_file(tmp_path / "a" / "planner_phi.pt", "planner")
    assert PlanningPolicy.architecture(saved)["refine_passes"] == 2
    # a run started from those weights takes their passes, whatever its own option says
    main(parse_config(TINY + ["--mode", "two-stage", "--iterations", "1", "--planner-checkpoint",
                              str(tmp_path / "a" / "planner_phi.pt"), "--out-dir", str(tmp_path / "b")]))
    assert "planner_refine_passes: 2" in (tmp_path / "b" / "config.yaml").read_text()


def test_planner_phi_steps_train_the_planner_without_env_samples(tmp_path):
    import csv

    # one thread: runs repeat bit for bit at a fixed thread count, and --threads 0 would take the
    # cores free at each run's start, which other processes change between the two runs compared
    args = TINY + ["--mode", "colearn", "--iterations", "1", "--control-batches", "0", "--planner-updates", "0",
                   "--threads", "1"]
    plain = main(parse_config(args + ["--planner-phi-steps", "0", "--control-batches", "1",
                                      "--out-dir", str(tmp_path / "plain")]))
    phi = main(parse_config(args + ["--planner-phi-steps", "3", "--out-dir", str(tmp_path / "phi")]))
    # phi steps alone: an iteration that moves the planner and spends no env sample
    assert phi["frames"] == 0 and plain["frames"] > 0
    start = torch.load(tmp_path / "phi" / "checkpoint.pt", weights_only=True)["planner"]
    fresh = main(parse_config(args + ["--planner-phi-steps", "3", "--iterations", "1", "--out-dir",
                                      str(tmp_path / "phi2")]))
    assert fresh["frames"] == 0
    again = torch.load(tmp_path / "phi2" / "checkpoint.pt", weights_only=True)["planner"]
    assert all(torch.equal(start[k], again[k]) for k in start)  # the same seed, the same steps
    untouched = torch.load(tmp_path / "plain" / "checkpoint.pt", weights_only=True)["planner"]
    assert any(not torch.equal(start[k], untouched[k]) for k in start)  # the phi steps moved the planner
    with open(tmp_path / "phi" / "logs" / "scalars" / "train" / "planner_phi_steps_satisfaction.csv") as rows:
        assert [0.0 <= float(v) <= 1.0 for _, v in csv.reader(rows)] == [True]
