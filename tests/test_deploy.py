"""dscrl export and the robot-side runtime: exported graphs match the torch modules, and a simulated
TurtleBot3 episode replayed through the runtime gets the simulator's commands."""

import json
import math

import numpy as np
import pytest
import torch
from tensordict import TensorDict
from torchrl.envs import TransformedEnv
from torchrl.envs.utils import ExplorationType, set_exploration_type, step_mdp

from dscrl.deploy import DeployedMap, ExportedPair, PolicyRuntime, scan_to_beams
from dscrl.deploy.cli import export_main
from dscrl.deploy.export import load_pair, resolve_source
from dscrl.planner.policy import _field_and_slope, _sample_at
from deploy_runs import _pool, _projected_run, _run_folder

ort = pytest.importorskip("onnxruntime")
pytest.importorskip("onnxscript")


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    # no clearance projection: its loops make the export slow (test_projected_planner_* covers them)
    run = _run_folder(tmp_path_factory.mktemp("run"), plan_clearance=-1.0, control_lookahead=True,
                      control_subgoal_time=True)
    out = tmp_path_factory.mktemp("exported")
    meta = export_main([str(run), "--format", "onnx", "--out", str(out)])
    return run, out, meta


def test_export_writes_the_graphs_and_names_every_input_with_shape_dtype_and_unit(exported):
    _, out, meta = exported
    written = json.loads((out / "deploy.json").read_text())
    assert written["controller"]["inputs"] == meta["controller"]["inputs"]
    names = [spec["name"] for spec in written["controller"]["inputs"]]
    assert names == ["observation", "goal_obs", "next_goal_obs", "subgoal_time"]  # the run's extra inputs
    assert [spec["name"] for spec in written["planner_map"]["inputs"]] == ["mask", "sdf", "extent"]
    map_outputs = ["memory_kv", "probe_features", "probe_clearance", "field"]
    assert [spec["name"] for spec in written["planner_map"]["outputs"]] == map_outputs
    assert [spec["name"] for spec in written["planner"]["inputs"]] == [*map_outputs, "extent", "x0"]
    for part in ("planner_map", "planner", "controller"):
        session = ort.InferenceSession(str(out / written[part]["file"]))
        for key, nodes in (("inputs", session.get_inputs()), ("outputs", session.get_outputs())):
            assert len(nodes) == len(written[part][key])
            for spec, node in zip(written[part][key], nodes):
                assert node.name == spec["name"] and list(node.shape) == spec["shape"] and spec["units"]
    assert written["planner"]["outputs"][0]["shape"] == [1, 9, 2]
    assert written["robot"]["max_linear_velocity"] == pytest.approx(0.22)


def test_onnx_graphs_match_the_torch_modules_on_random_inputs(exported):
    run, out, _ = exported
    cfg, task, env, planner, actor = load_pair(run)
    options = ort.SessionOptions()
    options.intra_op_num_threads = 1
    controller = ort.InferenceSession(str(out / "controller.onnx"), options)
    generator = torch.Generator().manual_seed(1)
    inputs = {"observation": torch.rand(1, 40, generator=generator), "goal_obs": torch.randn(1, 2, generator=generator),
              "next_goal_obs": torch.randn(1, 2, generator=generator), "subgoal_time": torch.rand(1, 1, generator=generator)}
    for _ in range(5):
        inputs = {key: value + 0.3 * torch.randn(value.shape, generator=generator) for key, value in inputs.items()}
        td = TensorDict(dict(inputs), [1])
        with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
            expected = actor(td)["action"].numpy()
        got = controller.run(None, {key: value.numpy() for key, value in inputs.items()})[0]
        np.testing.assert_allclose(got, expected, atol=1e-5)
    pair = ExportedPair(out)
    pool = _pool(task, cfg.resolution)
    for m in range(len(pool)):
        x0 = torch.as_tensor(pool.sample_free_points(torch.tensor([m]), 0.13, generator), dtype=torch.float32)
        with torch.no_grad():
            expected = planner.plan(pool.mask[m:m + 1], pool.extent[m:m + 1], x0).numpy()
        world = (pool.mask[m].float().numpy(), pool.sdf[m].numpy(), pool.extent[m].float().numpy())
        got = pair.plan(*world, x0[0].numpy())
        np.testing.assert_allclose(got, expected[0], atol=1e-5)
        assert np.abs(np.diff(got, axis=0)).max() > 1e-3  # a plan that goes somewhere


def test_the_kept_map_tensors_give_the_uncached_plans_and_a_changed_map_is_read_again(exported):
    run, out, _ = exported
    cfg, task, _, _, _ = load_pair(run)
    pool = _pool(task, cfg.resolution, maps=2, seed=11)
    maps = [(pool.mask[m].float().numpy(), pool.sdf[m].numpy(), pool.extent[m].float().numpy()) for m in range(2)]
    starts = [np.array(point, dtype=np.float32) for point in ((0.3, -0.2), (-0.5, 0.4), (0.1, 0.6))]
    kept, fresh = ExportedPair(out), ExportedPair(out)

    def uncached(world, x0):
        fresh.forget_map()
        return fresh.plan(*world, x0)

    tensors = kept.map_tensors(*maps[0])
    assert kept.map_tensors(*(a.copy() for a in maps[0])) is tensors  # equal arrays: the kept tensors
    for world in (maps[0], maps[1], maps[0]):  # a map, another map, the first map again
        for x0 in starts:
            np.testing.assert_array_equal(kept.plan(*world, x0), uncached(world, x0))
    assert not np.array_equal(kept.plan(*maps[0], starts[0]), kept.plan(*maps[1], starts[0]))
    # a map changed in place is a new map, for the pair and for a runtime planning on it
    mask, sdf, extent = (a.copy() for a in maps[0])
    before = kept.plan(mask, sdf, extent, starts[1])
    changed = kept.map_tensors(mask, sdf, extent)
    mask[:], sdf[:], extent[:] = maps[1]
    assert kept.map_tensors(mask, sdf, extent) is not changed
    after = kept.plan(mask, sdf, extent, starts[1])
    np.testing.assert_array_equal(after, uncached(maps[1], starts[1]))
    assert not np.array_equal(before, after)
    runtime = PolicyRuntime(out, (pool.mask[0].numpy(), pool.extent[0].tolist()))
    first = runtime.replan((*starts[2], 0.0))
    runtime.set_map((pool.mask[1].numpy(), pool.extent[1].tolist()))
    world = runtime.world
    arrays = (world.mask.astype(np.float32), world.sdf, np.float32(world.extent))
    np.testing.assert_array_equal(runtime.replan((*starts[2], 0.0)), uncached(arrays, starts[2]))
    runtime.world = DeployedMap.from_occupancy(pool.mask[0].numpy(), pool.extent[0].tolist(), cfg.resolution)
    np.testing.assert_array_equal(runtime.replan((*starts[2], 0.0)), first)


def test_a_simulated_episode_replayed_through_the_runtime_gets_the_same_commands(exported):
    from dscrl.collectors.plan_follow import PlanFollowTransform
    from dscrl.recipes.colearn import make_env

    run, out, meta = exported
    cfg, task, _, planner, actor = load_pair(run)
    pool = _pool(task, cfg.resolution, maps=1, seed=7)
    env = make_env(cfg, pool, 1, seed=3)
    transform = PlanFollowTransform(planner, cfg.subgoal_budget)
    tenv = TransformedEnv(env, transform)
    runtime = PolicyRuntime(out, (pool.mask[0].numpy(), pool.extent[0].tolist()))
    np.testing.assert_allclose(runtime.world.sdf, pool.sdf[0].numpy(), atol=1e-6)  # the runtime's SDF is the simulator's
    top = np.array([env.model.max_linear_velocity, env.model.max_angular_velocity])
    with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
        td = tenv.reset()
        steps = 0
        for steps in range(1, 400):
            pose = env.pose[0].numpy()
            scan = env.lidar_ranges()[0].numpy()  # 36 rays, ray k at 10 k degrees: a LaserScan's ranges
            command = runtime.command(pose, scan, angle_min=0.0, angle_increment=2 * math.pi / 36)
            if steps == 1:
                np.testing.assert_allclose(runtime.plan, transform._state["plan"][0].numpy(), atol=1e-5)
            td = actor(td)
            np.testing.assert_allclose(command, td["action"][0].numpy() * top, atol=1e-5)
            td = tenv.step(td)
            if td["next", "done"].any():
                break
            td = step_mdp(td)
    assert steps >= 10
    records = transform.pop_records()
    # where the simulator ended the episode, the runtime stops too, and says why
    last = runtime.command(env.pose[0].numpy(), env.lidar_ranges()[0].numpy())
    reached = int(records["subgoals_reached"][0])
    if bool(records["success"][0]):
        assert runtime.status == "finished" and last == (0.0, 0.0)
    elif not bool(records["collision"][0]):
        assert runtime.status == "stuck" and last == (0.0, 0.0)
    assert runtime.subgoal_index - 1 == reached
    # replanning starts from where the robot is
    plan = runtime.replan(env.pose[0].numpy())
    np.testing.assert_allclose(plan[0], env.pose[0, :2].numpy(), atol=1e-6)
    assert runtime.status == "following" and runtime.subgoal_index == 1
    assert math.isfinite(runtime.plan_robustness) and math.isfinite(runtime.executed_robustness())


def test_the_torch_export_format_runs_the_same_plans_and_actions(exported, tmp_path):
    run, onnx_dir, _ = exported
    meta = export_main([str(run), "--format", "torch", "--out", str(tmp_path)])
    assert meta["planner"]["file"] == "planner.pt2"
    world = (np.zeros((64, 64), dtype=bool), (-1.21, -1.21, 1.21, 1.21))
    a, b = PolicyRuntime(onnx_dir, world), PolicyRuntime(tmp_path, world)
    np.testing.assert_allclose(a.replan((0.3, -0.2, 0.0)), b.replan((0.3, -0.2, 0.0)), atol=1e-5)
    scan = np.full(36, 1.5)
    np.testing.assert_allclose(a.command((0.3, -0.2, 0.5), scan), b.command((0.3, -0.2, 0.5), scan), atol=1e-5)


@pytest.mark.slow
def test_projected_planner_through_onnxruntime_gives_the_planners_plans(tmp_path):
    """The ONNX loops of the projection (about a minute to export) against the eager planner. Float
    differences of ~1e-7 between onnxruntime and torch can flip one of the projection's discrete
    choices (the shortest point of a segment, a 1% improvement), so a few plans differ by more
    than the rest; every plan stays within a fraction of a map cell and as clear as the planner's."""
    run = _projected_run(tmp_path / "run")
    meta = export_main([str(run), "--format", "onnx", "--out", str(tmp_path / "exported")])
    assert meta["planner"]["clear_segments"] == 3
    cfg, task, _, planner, _ = load_pair(run)
    pair = ExportedPair(tmp_path / "exported")
    pool = _pool(task, cfg.resolution, maps=3, seed=3)
    generator = torch.Generator().manual_seed(0)
    differences = []
    for m in range(len(pool)):
        mask, sdf, extent = pool.mask[m].float().numpy(), pool.sdf[m].numpy(), pool.extent[m].float().numpy()
        for _ in range(4):
            x0 = torch.as_tensor(pool.sample_free_points(torch.tensor([m]), 0.0, generator), dtype=torch.float32)
            td = TensorDict({("map", "mask"): pool.mask[m:m + 1], ("map", "sdf"): pool.sdf[m:m + 1],
                             ("map", "extent"): pool.extent[m:m + 1].float(), "x0": x0}, [1])
            with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
                expected = planner(td)["plan"][0]
            got = pair.plan(mask, sdf, extent, x0[0].numpy())
            differences.append(float(np.abs(got - expected.numpy()).max()))
            lo, hi = pool.extent[m:m + 1, :2].float(), pool.extent[m:m + 1, 2:].float()
            field = _field_and_slope(pool.sdf[m:m + 1], 1, lo, hi)

            def clearance(plan):
                points = planner._clearance_points(torch.as_tensor(plan)[None])
                return float(_sample_at(field, points, lo, hi)[..., 0].min())

            assert clearance(got) >= min(clearance(expected), planner.min_clearance) - 1e-3
    cell = float(pool.extent[0, 2] - pool.extent[0, 0]) / cfg.resolution
    assert np.median(differences) < 1e-5 and max(differences) < 0.1 * cell


def test_export_refuses_what_it_cannot_export_with_one_clear_error(tmp_path):
    with pytest.raises(SystemExit, match="neither a run folder"):
        export_main([str(tmp_path / "nothing"), "--out", str(tmp_path / "x")])
    (tmp_path / "empty").mkdir()
    with pytest.raises(SystemExit, match="without a checkpoint.pt"):
        export_main([str(tmp_path / "empty")])
    torch.save({"actor": {}}, tmp_path / "bare.pt")
    with pytest.raises(SystemExit, match="lacks"):
        export_main([str(tmp_path / "bare.pt")])
    assert resolve_source(tmp_path / "bare.pt") == tmp_path / "bare.pt"


def test_scans_become_the_controllers_beams_and_maps_the_planners_grid(tmp_path):
    # a 360-ray scan from -pi: beam k (at 10 k degrees) is ray 180 + 10 k; no return reads max range
    ranges = np.arange(360, dtype=np.float32) / 100
    ranges[180] = np.inf
    beams = scan_to_beams(ranges, 36, 3.5, angle_min=-math.pi, angle_increment=math.pi / 180)
    assert beams[0] == 3.5 and beams[18] == 3.5  # ray 180 has no return, ray 0 reads 0 (invalid)
    np.testing.assert_allclose(beams[1:18], (180 + 10 * np.arange(1, 18)) / 100, atol=1e-6)
    np.testing.assert_allclose(beams[19:], (10 * np.arange(19, 36) - 180) / 100, atol=1e-6)
    assert scan_to_beams(np.full(36, 9.0), 36, 3.5).max() == 3.5  # longer than the LiDAR's range: its range
    # a ROS map (the TurtleBot3 world) on the planner's 64-cell grid: square, obstacles kept
    from pathlib import Path

    ros = Path("/work/shared/data/ros_maps/turtlebot3_world.yaml")
    if ros.exists():
        world = DeployedMap.from_ros(ros, 64)
        assert world.mask.shape == (64, 64) and world.mask.any() and not world.mask.all()
        width = world.extent[2] - world.extent[0]
        assert width == pytest.approx(world.extent[3] - world.extent[1])
        assert world.sdf[world.mask].max() <= 0 < world.sdf[~world.mask].min()
    with pytest.raises(ValueError, match="no free cell"):
        DeployedMap.from_occupancy(np.ones((8, 8), dtype=bool), (0, 0, 1, 1), 8)


def test_the_ros2_example_imports_without_ros_and_its_loop_drives_the_runtime(exported):
    import runpy
    from pathlib import Path

    example = runpy.run_path(str(Path(__file__).parents[1] / "examples" / "ros2_node.py"), run_name="ros2_node")
    assert example["yaw_from_quaternion"](0.0, 0.0, math.sin(0.4), math.cos(0.4)) == pytest.approx(0.8)
    _, out, _ = exported
    loop = example["CommandLoop"](PolicyRuntime(out, (np.zeros((64, 64), dtype=bool), (-1.21, -1.21, 1.21, 1.21))))
    assert loop.on_scan(np.full(360, 2.0), 0.0, math.pi / 180) == (0.0, 0.0)  # no odometry yet
    loop.on_pose(0.2, 0.1, 0.3)
    linear, angular = loop.on_scan(np.full(360, 2.0), 0.0, math.pi / 180)
    assert loop.runtime.status == "following" and abs(linear) <= 0.22 and abs(angular) <= 2.84
    if example["rclpy"] is None:
        with pytest.raises(SystemExit, match="needs ROS 2"):
            example["main"]([str(out), "map.yaml"])


def test_a_shipped_pair_is_exported_by_its_name():
    from dscrl.deploy.export import checkpoint_state, shipped_names
    from dscrl.pretrained import load_pair as load_shipped

    assert "turtlebot3/sequence" in shipped_names()
    cfg, task, env, planner, actor = load_pair("turtlebot3/sequence")  # `dscrl export turtlebot3/sequence`
    shipped_planner, shipped_actor = load_shipped("turtlebot3/sequence").state_dicts("aligned")
    assert cfg.task == "sequence" and task.name == "sequence"
    assert all(torch.equal(planner.state_dict()[k], v) for k, v in shipped_planner.items())
    assert all(torch.equal(actor.state_dict()[k], v) for k, v in shipped_actor.items())
    assert set(checkpoint_state("turtlebot3/sequence")) == {"config", "planner", "actor"}
    env.close()
