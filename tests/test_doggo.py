"""Tests of the Doggo MuJoCo env (issue 5): model, observation blocks, physics, flags, resets, specs."""

import math
import subprocess
import sys

import mujoco
import numpy as np
import pytest
import torch
from tensordict import TensorDict

from dscrl.envs import doggo_model
from dscrl.envs.doggo import OBSERVATION_BLOCKS, OBSERVATION_DIM, DoggoEnv, DoggoGymEnv, _FULL_STATE
from dscrl.maps import Circle, Layout, LayoutGenerator, MapPool, RotatedRectangle

EXTENT = (-1.5, -1.5, 1.5, 1.5)


@pytest.fixture(scope="module")
def pool():
    return MapPool.generate(LayoutGenerator.from_preset("doggo"), num_maps=3, resolution=64, seed=0)


@pytest.fixture(scope="module")
def one_circle_pool():
    # One disc of radius 0.2 at (1.0, 0.0): the robot placed at the origin facing +x sees it 0.8 m ahead.
    layout = Layout(EXTENT, (Circle((1.0, 0.0), 0.2),), start=(-1.0, -1.0))
    return MapPool.from_layouts([layout], resolution=64)


def _random_actions(generator, num_envs):
    return torch.rand(num_envs, 12, generator=generator) * 2 - 1


def test_model_compiles_with_12_actuators_and_the_documented_joints():
    model = doggo_model.load_robot_spec().compile()
    assert model.nu == 12
    assert [model.actuator(i).name for i in range(12)] == list(doggo_model.JOINT_NAMES)
    for i, name in enumerate(doggo_model.JOINT_NAMES):
        joint = model.joint(name)
        assert joint.type == mujoco.mjtJoint.mjJNT_HINGE
        assert model.actuator_trnid[i, 0] == joint.id
        np.testing.assert_array_equal(model.actuator_ctrlrange[i], [-1.0, 1.0])
    # 8 hip joints (azimuth about the leg's z axis, elevation about its y axis) and 4 ankles.
    assert sum(n.startswith("hip_") for n in doggo_model.JOINT_NAMES) == 8
    assert sum(n.startswith("ankle_") for n in doggo_model.JOINT_NAMES) == 4
    for leg in doggo_model.LEGS:
        np.testing.assert_allclose(model.jnt_axis[model.joint(f"hip_azimuth_{leg}").id], [0, 0, 1])
    assert model.nq == 7 + 12 and model.nv == 6 + 12


def test_build_model_places_the_layout_obstacles_and_walls_as_static_geoms():
    layout = Layout(EXTENT, (Circle((0.5, -0.3), 0.15), RotatedRectangle((-0.6, 0.4), (0.2, 0.1), 0.3)))
    obstacles = doggo_model.primitives_from_layout(layout)
    model = doggo_model.build_model(layout.extent, obstacles, num_bodies=4, num_geoms=6)
    cylinder = model.geom("obstacle_geom_0")
    assert cylinder.type == mujoco.mjtGeom.mjGEOM_CYLINDER
    np.testing.assert_allclose(model.geom_pos[cylinder.id][:2], (0.5, -0.3))
    np.testing.assert_allclose(model.geom_size[cylinder.id][0], 0.15)
    box = model.geom("obstacle_geom_1")
    np.testing.assert_allclose(model.geom_size[box.id][:2], (0.2, 0.1))
    # Padding: geoms no LiDAR ray sees, far below the floor where nothing can touch them.
    for k in range(2, 6):
        geom = model.geom(f"obstacle_geom_{k}")
        assert model.geom_group[geom.id] != doggo_model.OBSTACLE_GROUP
        assert model.geom_contype[geom.id] == 0  # like an obstacle: it never starts a contact itself
        assert model.geom_pos[geom.id][2] < -5.0 and model.geom_rgba[geom.id][3] == 0.0
    # The inner face of the east wall lies on xmax.
    wall = model.geom("wall_east")
    assert model.geom_pos[wall.id][0] - model.geom_size[wall.id][0] == pytest.approx(EXTENT[2])
    with pytest.raises(ValueError, match="num_geoms"):
        doggo_model.build_model(layout.extent, obstacles, num_geoms=1)


def test_models_of_different_maps_share_one_mjdata_layout():
    """mujoco.rollout steps every map's model with the same per-thread MjData, so the padded models
    of maps with different obstacle counts must have the same mjData size (mujoco 4.2 checks it;
    the bounding-volume hierarchy, which counts collidable geoms per body, used to differ)."""
    layouts = [Layout(EXTENT, (Circle((0.5, -0.3), 0.15),)),
               Layout(EXTENT, (Circle((0.5, -0.3), 0.15), RotatedRectangle((-0.6, 0.4), (0.2, 0.1), 0.3),
                               Circle((-0.5, -0.5), 0.1)))]
    obstacles = [doggo_model.primitives_from_layout(layout) for layout in layouts]
    bodies = 5
    geoms = max(doggo_model.geom_slots(groups, bodies) for groups in obstacles)
    models = [doggo_model.build_model(EXTENT, groups, bodies, geoms) for groups in obstacles]
    assert models[0].ngeom == models[1].ngeom
    assert models[0].nbvh == models[1].nbvh and models[0].nbuffer == models[1].nbuffer
    with pytest.raises(ValueError, match="geom slots"):
        doggo_model.build_model(EXTENT, obstacles[1], bodies, doggo_model.geom_slots(obstacles[1], bodies) - 1)


def test_polygon_and_mask_obstacles_become_solid_geoms_covering_the_mask():
    layout = Layout(EXTENT, (Circle((0.0, 0.0), 0.3),))
    traced = doggo_model.primitives_from_mask(layout.rasterize(128), EXTENT)
    assert len(traced) == 1  # one contour, one obstacle
    model = doggo_model.build_model(EXTENT, traced)
    data = mujoco.MjData(model)
    mujoco.mj_kinematics(model, data)
    group = np.zeros(6, np.uint8)
    group[doggo_model.OBSTACLE_GROUP] = 1
    geomid = np.zeros(1, np.int32)
    for angle in np.linspace(0, 2 * np.pi, 12, endpoint=False):
        start = np.array([1.2 * math.cos(angle), 1.2 * math.sin(angle), 0.2])
        dist = mujoco.mj_ray(model, data, start, -start * [1, 1, 0] / 1.2, group, 1, -1, geomid)
        # The traced polygon's surface is within two pixels (2 * 3 / 128 m) of the disc's.
        assert dist == pytest.approx(0.9, abs=2 * 3 / 128)


def test_a_pool_without_layouts_gets_obstacles_traced_from_its_masks(one_circle_pool):
    masks_only = MapPool(one_circle_pool.mask, one_circle_pool.sdf, one_circle_pool.extent, one_circle_pool.starts)
    assert masks_only.layouts is None
    env = DoggoEnv(num_envs=1, map_pool=masks_only, seed=0)
    env.reset()
    td = env.place([0], [[0.0, 0.0]], [0.0])
    lidar = td["observation"][0, OBSERVATION_BLOCKS["lidar"]].double().numpy() * env.lidar_max_range
    # The disc of radius 0.2 at (1, 0), traced from a 64-pixel mask (cells of 4.7 cm).
    assert lidar[0] == pytest.approx(0.8, abs=0.05)
    env.place([0], [[0.85, 0.0]], [0.0])  # inside the traced obstacle
    td = env.step(env._reset(TensorDict({"_reset": torch.zeros(1, 1, dtype=torch.bool)}, [1])).set("action", torch.zeros(1, 12)))
    assert td["next", "obstacle_contact"].all()


def test_observation_is_74_d_and_each_block_matches_the_mujoco_state(pool):
    env = DoggoEnv(num_envs=3, map_pool=pool, seed=1, max_episode_steps=None)
    td = env.reset()
    assert td["observation"].shape == (3, OBSERVATION_DIM) == (3, 74)
    assert td["goal"].shape == td["goal_obs"].shape == (3, 2)
    generator = torch.Generator().manual_seed(0)
    for _ in range(3):
        td = env.step(td.set("action", _random_actions(generator, 3)))["next"]
    obs = td["observation"].double().numpy()
    for row in range(3):
        model = env._robot_models[row]
        data = mujoco.MjData(model)
        mujoco.mj_setState(model, data, env._state[row], _FULL_STATE)
        angles = np.array([data.joint(name).qpos[0] for name in doggo_model.JOINT_NAMES])
        speeds = np.array([data.joint(name).qvel[0] for name in doggo_model.JOINT_NAMES])
        np.testing.assert_allclose(obs[row, OBSERVATION_BLOCKS["joint_sin"]], np.sin(angles), atol=1e-6)
        np.testing.assert_allclose(obs[row, OBSERVATION_BLOCKS["joint_cos"]], np.cos(angles), atol=1e-6)
        np.testing.assert_allclose(obs[row, OBSERVATION_BLOCKS["joint_velocity"]], speeds, rtol=1e-5, atol=1e-5)
        np.testing.assert_allclose(obs[row, OBSERVATION_BLOCKS["position"]], data.qpos[:2], atol=1e-6)
        np.testing.assert_allclose(td["position"][row].double().numpy(), data.qpos[:2], atol=1e-6)
        touch = obs[row, OBSERVATION_BLOCKS["foot_touch"]]
        np.testing.assert_array_equal(obs[row, OBSERVATION_BLOCKS["foot_contact"]], (touch > 0).astype(float))


def test_batched_rollout_matches_sequential_mj_step_including_the_sensors(pool):
    env = DoggoEnv(num_envs=2, map_pool=pool, seed=2, max_episode_steps=None)
    td = env.reset()
    row = 1
    model = env._robot_models[row]
    data = mujoco.MjData(model)
    mujoco.mj_setState(model, data, env._state[row], _FULL_STATE)
    generator = torch.Generator().manual_seed(5)
    for _ in range(4):
        action = _random_actions(generator, 2)
        td = env.step(td.set("action", action))["next"]
        data.ctrl[:] = action[row].double().numpy()
        for _ in range(env.frame_skip):
            mujoco.mj_step(model, data)
    obs = td["observation"][row].double().numpy()
    np.testing.assert_allclose(env._state[row, 1 : 1 + model.nq], data.qpos, atol=1e-6)
    for name in ("accelerometer", "velocimeter", "gyro", "magnetometer"):
        np.testing.assert_allclose(obs[OBSERVATION_BLOCKS[name]], data.sensor(name).data, rtol=1e-4, atol=1e-4)
    touch = np.array([data.sensor(f"touch_{leg}").data[0] for leg in doggo_model.LEGS])
    np.testing.assert_allclose(obs[OBSERVATION_BLOCKS["foot_touch"]], touch, rtol=1e-4, atol=1e-4)


def test_lidar_cast_on_two_threads_equals_one_thread_on_many_maps(pool):
    """With 8 or more robots the LiDAR rays are cast on two threads. Each thread needs its own
    MjData of a map (mujoco 4.2's mj_multiRay crashed when two threads shared one); the readings
    must not depend on the split."""
    from torchrl.envs.utils import step_mdp

    env = DoggoEnv(num_envs=16, map_pool=pool, seed=5, max_episode_steps=None, num_threads=2)
    td = env.reset()
    generator = torch.Generator().manual_seed(0)
    for _ in range(40):
        td = step_mdp(env.step(td.set("action", torch.rand(16, 12, generator=generator) * 2 - 1)))
    assert len({id(model) for model in env._robot_models}) > 1  # robots on several maps
    rows, qpos = np.arange(16), env._state[:, 1 : 1 + env._nq].copy()
    threaded = env._lidar(rows, qpos)
    for _ in range(2000):  # a shared data crashed within a few hundred threaded casts (not every run)
        np.testing.assert_array_equal(env._lidar(rows, qpos), threaded)
    ray_pool, env._ray_pool = env._ray_pool, None
    try:
        np.testing.assert_array_equal(threaded, env._lidar(rows, qpos))
    finally:
        env._ray_pool = ray_pool
    env.close()


def test_lidar_measures_the_distance_to_a_known_obstacle_and_the_walls(one_circle_pool):
    env = DoggoEnv(num_envs=1, map_pool=one_circle_pool, seed=0, lidar_max_range=3.0)
    env.reset()
    td = env.place([0], [[0.0, 0.0]], [0.0])
    lidar = td["observation"][0, OBSERVATION_BLOCKS["lidar"]].double().numpy() * 3.0
    # Beam 0 points along the heading (+x) at the disc: 1.0 - 0.2 m; beam 4 (+y) and 8 (-x) at walls.
    assert lidar[0] == pytest.approx(0.8, abs=2e-3)
    assert lidar[4] == pytest.approx(1.5, abs=2e-3)
    assert lidar[8] == pytest.approx(1.5, abs=2e-3)
    # Turned by 90 degrees, beam 12 (heading - 90 degrees) now looks at the disc.
    td = env.place([0], [[0.0, 0.0]], [math.pi / 2])
    lidar = td["observation"][0, OBSERVATION_BLOCKS["lidar"]].double().numpy() * 3.0
    assert lidar[12] == pytest.approx(0.8, abs=2e-3)
    assert lidar[0] == pytest.approx(1.5, abs=2e-3)


def test_physics_is_stable_under_random_actions_for_1000_steps(pool):
    env = DoggoEnv(num_envs=4, map_pool=pool, seed=3, max_episode_steps=None)
    td = env.reset()
    generator = torch.Generator().manual_seed(1)
    touched = torch.zeros(4, dtype=torch.bool)
    for _ in range(1000):
        td = env.step(td.set("action", _random_actions(generator, 4)))["next"]
        assert torch.isfinite(td["observation"]).all()
        # Random actions alone never tip the robot over: a fall may only follow a collision, after
        # which the robot (not reset here) keeps pushing into the obstacle.
        assert not (td["fell"][:, 0] & ~touched).any(), "uniformly random actions tipped the robot over"
        touched |= td["obstacle_contact"][:, 0]
    qvel = env._state[:, 1 + 19 : 1 + 19 + 18]
    assert np.isfinite(env._state).all() and np.abs(qvel).max() < 50.0
    xy = env._state[:, 1:3]
    assert (np.abs(xy) < 1.5 + 0.1).all()  # nobody escaped through a wall


def test_zero_action_lets_the_robot_stand_for_five_seconds(one_circle_pool):
    env = DoggoEnv(num_envs=2, map_pool=one_circle_pool, seed=4, max_episode_steps=None)
    td = env.reset()
    heights = []
    for _ in range(50):  # 5 s
        td = env.step(td.set("action", torch.zeros(2, 12)))["next"]
        heights.append(env._state[:, 3].copy())
        assert not td["fell"].any() and not td["collision"].any()
    heights = np.array(heights)
    assert heights.min() > env.fall_height + 0.05
    np.testing.assert_allclose(heights[-1], env.model_facts["standing_height"], atol=0.01)
    assert td["observation"][:, OBSERVATION_BLOCKS["joint_velocity"]].abs().max() < 0.05


def test_a_trot_gait_walks_forward_without_falling(one_circle_pool):
    env = DoggoEnv(num_envs=1, map_pool=one_circle_pool, seed=0, max_episode_steps=None)
    env.reset()
    td = env.place([0], [[-1.0, -0.8]], [0.0])
    start = td["position"][0].clone()
    legs_in_phase = torch.tensor([0.0, math.pi, math.pi, 0.0])  # fl + br, then fr + bl
    swing_forward = torch.tensor([1.0, -1.0, 1.0, -1.0])  # the azimuth that moves each foot forward
    for step in range(100):  # 10 s at 1 Hz
        phase = 2 * math.pi * 0.1 * step + legs_in_phase
        action = torch.cat([torch.sin(phase) * swing_forward, torch.cos(phase), torch.sin(phase)])
        td = env.step(td.set("action", action.reshape(1, 12)))["next"]
        assert not td["fell"].any()
    travelled = td["position"][0] - start
    assert travelled[0] > 0.4, f"the trot moved the torso by {travelled.tolist()} in 10 s"


def test_walking_into_an_obstacle_is_flagged_as_a_collision(one_circle_pool):
    env = DoggoEnv(num_envs=2, map_pool=one_circle_pool, seed=0)
    env.reset()
    # Robot 0 overlaps the disc at (1, 0) with its front legs; robot 1 stands in free space.
    env.place([0, 1], [[0.78, 0.0], [-0.5, -0.5]], [0.0, 0.0])
    td = env._reset(TensorDict({"_reset": torch.zeros(2, 1, dtype=torch.bool)}, [2]))
    td = env.step(td.set("action", torch.zeros(2, 12)))["next"]
    assert td["obstacle_contact"][:, 0].tolist() == [True, False]
    assert td["collision"][:, 0].tolist() == [True, False]
    assert td["terminated"][:, 0].tolist() == [True, False]
    assert not td["fell"].any()


def test_a_torso_below_the_fall_height_is_a_collision_with_reason_fell(one_circle_pool):
    env = DoggoEnv(num_envs=1, map_pool=one_circle_pool, seed=0, fall_height=0.25)
    td = env.reset()
    td = env.step(td.set("action", torch.zeros(1, 12)))["next"]
    assert td["fell"].all() and td["collision"].all() and td["terminated"].all() and td["done"].all()
    assert not td["obstacle_contact"].any()


def test_reward_is_eq_10_and_a_goal_set_in_the_step_input_is_used(pool):
    env = DoggoEnv(num_envs=2, map_pool=pool, seed=5, max_episode_steps=None)
    td = env.reset()
    goal = torch.tensor([[1.0, 1.0], [-1.0, 0.5]])
    before = td["position"].clone()
    generator = torch.Generator().manual_seed(2)
    out = env.step(td.set("goal", goal).set("action", _random_actions(generator, 2)))["next"]
    after = out["position"]
    expected = torch.linalg.vector_norm(goal - before, dim=-1) - torch.linalg.vector_norm(goal - after, dim=-1)
    torch.testing.assert_close(out["reward"][:, 0], expected)
    torch.testing.assert_close(out["goal"], goal)
    torch.testing.assert_close(out["goal_obs"], env.relative_goal(goal))
    heading = env._heading
    delta = goal - after
    ahead = torch.cos(heading) * delta[:, 0] + torch.sin(heading) * delta[:, 1]
    torch.testing.assert_close(out["goal_obs"][:, 0], ahead)


def test_goal_reached_terminates_only_when_asked(one_circle_pool):
    for terminate in (True, False):
        env = DoggoEnv(num_envs=1, map_pool=one_circle_pool, seed=0, terminate_on_goal=terminate)
        td = env.reset()
        td = env.step(td.set("goal", td["position"].clone()).set("action", torch.zeros(1, 12)))["next"]
        assert td["goal_reached"].all()
        assert bool(td["terminated"].all()) is terminate


def test_truncation_after_max_episode_steps(one_circle_pool):
    env = DoggoEnv(num_envs=1, map_pool=one_circle_pool, seed=0, max_episode_steps=3)
    td = env.rollout(10)
    assert td.shape == (1, 3)
    assert td["next", "truncated"][0, :, 0].tolist() == [False, False, True]


def test_reset_onto_a_new_map_moves_the_obstacle_geoms(pool):
    env = DoggoEnv(num_envs=1, map_pool=pool, seed=0)
    seen = {}
    td = env.reset()
    for _ in range(12):
        index = int(td["map_index"][0])
        model = env._robot_models[0]
        geom = model.geom("obstacle_geom_0")
        first = doggo_model.obstacle_primitives(pool, index)[0][0]
        np.testing.assert_allclose(model.geom_pos[geom.id][:2], first.center, atol=1e-9)
        seen[index] = model.geom_pos[geom.id][:2].copy()
        td = env.reset()
    assert len(seen) >= 2, "twelve resets never changed the map"
    positions = list(seen.values())
    assert not np.allclose(positions[0], positions[1])


def test_seeded_runs_are_reproducible(pool):
    runs = []
    for _ in range(2):
        env = DoggoEnv(num_envs=3, map_pool=pool, seed=11)
        generator = torch.Generator().manual_seed(3)
        td = env.reset()
        observations = [td["observation"]]
        for _ in range(5):
            td = env.step(td.set("action", _random_actions(generator, 3)))["next"]
            observations.append(td["observation"])
        runs.append((torch.stack(observations), td["goal"], td["map_index"]))
    for a, b in zip(*runs):
        torch.testing.assert_close(a, b, rtol=0, atol=0)


def test_partial_reset_touches_only_the_named_robots(pool):
    env = DoggoEnv(num_envs=4, map_pool=pool, seed=6)
    td = env.reset()
    generator = torch.Generator().manual_seed(4)
    for _ in range(3):
        td = env.step(td.set("action", _random_actions(generator, 4)))["next"]
    state_before = env._state.copy()
    reset = torch.tensor([[False], [True], [False], [False]])
    out = env.reset(td.clone().set("_reset", reset))
    keep = [0, 2, 3]
    np.testing.assert_array_equal(env._state[keep], state_before[keep])
    for key in ("observation", "goal", "position", "map_index"):
        torch.testing.assert_close(out[key][keep], td[key][keep])
    assert not torch.equal(out["observation"][1], td["observation"][1])
    assert not torch.equal(out["goal"][1], td["goal"][1])  # the carried-over goal is replaced


def test_start_groups_share_map_start_and_heading_at_a_full_reset(pool):
    env = DoggoEnv(num_envs=4, map_pool=pool, seed=2, start_groups=2)
    td = env.reset()
    for key in ("observation", "position", "goal", "map_index"):
        assert torch.equal(td[key][0], td[key][1]) and torch.equal(td[key][2], td[key][3]), key
    assert not torch.equal(td["position"][0], td["position"][2])
    np.testing.assert_array_equal(env._state[0], env._state[1])
    with pytest.raises(ValueError, match="start_groups"):
        DoggoEnv(num_envs=4, map_pool=pool, start_groups=3)


def test_a_goal_given_to_reset_is_used(pool):
    env = DoggoEnv(num_envs=2, map_pool=pool, seed=0)
    goal = torch.tensor([[0.3, -0.2], [0.0, 0.0]])
    td = env.reset(TensorDict({"goal": goal}, [2]))
    torch.testing.assert_close(td["goal"], goal)
    # A plain reset keeps a given goal only where it changes the robot's goal; set_state=True always.
    mixed = td["goal"].clone()
    mixed[0] = torch.tensor([-0.4, 0.6])
    out = env.reset(TensorDict({"goal": mixed}, [2]))
    torch.testing.assert_close(out["goal"][0], mixed[0])
    assert not torch.equal(out["goal"][1], mixed[1])
    same = out["goal"].clone()  # unchanged goals: a plain reset would redraw both
    torch.testing.assert_close(env.reset(TensorDict({"goal": same}, [2]), set_state=True)["goal"], same)


def test_check_env_specs(pool):
    from torchrl.envs.utils import check_env_specs

    env = DoggoEnv(num_envs=3, map_pool=pool, seed=0)
    check_env_specs(env, seed=0)
    assert env.observation_spec["observation"].shape == (3, 74)
    assert env.action_spec.shape == (3, 12)


def test_gymnasium_checker_passes_and_the_id_is_registered():
    import gymnasium
    from gymnasium.utils.env_checker import check_env

    import dscrl.envs  # noqa: F401  (registers the ids)

    env = gymnasium.make("dscrl/Doggo-v0", num_maps=1, map_resolution=32, render_mode="rgb_array")
    assert isinstance(env.unwrapped, DoggoGymEnv)
    check_env(env.unwrapped, skip_render_check=False)
    obs, info = env.reset(seed=0, options={"goal": (0.25, 0.5)})
    np.testing.assert_allclose(obs["goal"], (0.25, 0.5))
    obs, reward, terminated, truncated, info = env.step(np.zeros(12, np.float32))
    assert obs["observation"].shape == (74,) and set(info) >= {"collision", "fell", "obstacle_contact"}
    assert env.render().shape == (448, 448, 3)
    env.close()


def test_control_period_is_frame_skip_times_the_timestep_and_matches_the_simulated_time(pool):
    # The recipe and `dscrl eval` read env.control_period to turn steps into seconds (TtR).
    env = DoggoEnv(num_envs=2, map_pool=pool, seed=0)
    assert env.control_period == pytest.approx(0.1)
    env.close()
    env = DoggoEnv(num_envs=2, map_pool=pool, seed=0, frame_skip=4)
    assert env.control_period == pytest.approx(4 * env.model_facts["timestep"])
    td = env.reset()
    start_time = env._state[:, 0].copy()  # the full-physics state starts with the simulated time
    env.step(td.set("action", torch.zeros(2, 12)))
    np.testing.assert_allclose(env._state[:, 0] - start_time, env.control_period, atol=1e-9)
    env.close()


def test_bad_arguments_raise_value_errors_that_name_the_problem(pool):
    with pytest.raises(ValueError, match="num_envs"):
        DoggoEnv(num_envs=0, map_pool=pool)
    with pytest.raises(ValueError, match="frame_skip"):
        DoggoEnv(num_envs=1, map_pool=pool, frame_skip=0)
    with pytest.raises(ValueError, match="goal_radius"):
        DoggoEnv(num_envs=1, map_pool=pool, goal_radius=-1.0)
    env = DoggoEnv(num_envs=2, map_pool=pool, seed=0)
    td = env.reset()
    with pytest.raises(ValueError, match="action"):
        env.step(td.set("action", torch.full((2, 12), float("nan"))))
    with pytest.raises(ValueError, match="goal must be"):
        env.relative_goal(torch.zeros(3, 2))
    with pytest.raises(ValueError, match="env_ids"):
        env.place([5], [[0.0, 0.0]])


def test_render_draws_the_map_and_render_frame_needs_gl(one_circle_pool):
    env = DoggoEnv(num_envs=1, map_pool=one_circle_pool, seed=0)
    env.reset()
    image = env.render(0, path=np.array([[0.0, 0.0], [0.5, 0.5]]))
    assert image.shape == (448, 448, 3) and image.dtype == np.uint8 and image.std() > 0
    try:
        frame = env.render_frame(0, width=64, height=48)
    except RuntimeError as exc:  # no GL backend on this machine: the message says what to do
        assert "MUJOCO_GL" in str(exc)
    else:
        assert frame.shape == (48, 64, 3) and frame.std() > 0
        renderer = env._renderer[1]
        assert np.array_equal(env.render_frame(0, width=64, height=48), frame)  # same state, same frame
        assert env._renderer[1] is renderer  # one GL context for a clip, not one per frame
        env.render_frame(0, width=32, height=32)
        assert env._renderer[1] is not renderer  # another size: a new one, the old one closed
        env.close()
        assert env._renderer is None


def test_importing_dscrl_envs_does_not_import_mujoco():
    code = "import sys, dscrl.envs; assert 'mujoco' not in sys.modules; print('ok')"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0 and "ok" in out.stdout, out.stderr
