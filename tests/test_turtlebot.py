"""Tests of dscrl.envs.turtlebot: specs, kinematics, collisions, reward (eq. 10), flags, resets, seeding, driving."""


import numpy as np
import pytest
import torch
from tensordict import TensorDict
from torchrl.envs.utils import check_env_specs

from dscrl.envs.common import control_reward, goal_in_robot_frame
from dscrl.envs.turtlebot import TurtleBotEnv, unicycle_step
from dscrl.maps import MapPool, SignedDistanceField

EXTENT = (-1.21, -1.21, 1.21, 1.21)


def make_pool(masks, extent=EXTENT):
    masks = np.asarray(masks, dtype=bool)
    extents = np.tile(np.asarray(extent, dtype=np.float64), (len(masks), 1))
    sdf = SignedDistanceField(masks, extents).field
    starts = np.zeros((len(masks), 2))
    return MapPool(torch.from_numpy(masks), sdf, extents, starts)


def pixel_centres(shape, extent):
    h, w = shape
    xmin, ymin, xmax, ymax = extent
    ii, jj = np.mgrid[0:h, 0:w]
    return xmin + (jj + 0.5) * (xmax - xmin) / w, ymax - (ii + 0.5) * (ymax - ymin) / h


BOX = (0.2, -0.3, 0.6, 0.3)  # (xmin, ymin, xmax, ymax) of a box obstacle


def box_mask(resolution=112, extent=EXTENT, box=BOX):
    xs, ys = pixel_centres((resolution, resolution), extent)
    return (xs >= box[0]) & (xs <= box[2]) & (ys >= box[1]) & (ys <= box[3])


@pytest.fixture(scope="module")
def box_pool():
    return make_pool([box_mask(), np.zeros((112, 112), bool)])


@pytest.fixture(scope="module")
def empty_pool():
    return make_pool([np.zeros((64, 64), bool)], extent=(-5.0, -5.0, 5.0, 5.0))


def small_env(pool, num_envs=8, **kwargs):
    kwargs.setdefault("lidar_resolution", 56)
    return TurtleBotEnv(num_envs=num_envs, map_pool=pool, **kwargs)


@pytest.mark.parametrize("num_envs", [1, 5, 32])
def test_specs_pass_check_env_specs(box_pool, num_envs):
    env = small_env(box_pool, num_envs)
    check_env_specs(env)
    td = env.reset()
    assert td["observation"].shape == (num_envs, 40)
    assert td["goal_obs"].shape == (num_envs, 2) and td["goal"].shape == (num_envs, 2)
    assert td["map", "mask"].shape == (num_envs, 112, 112)
    assert torch.equal(td["map", "mask"], box_pool.mask[td["map_index"]])
    assert torch.equal(td["map", "sdf"], box_pool.sdf[td["map_index"]])


def test_specs_without_map_entries(box_pool):
    env = small_env(box_pool, 4, include_map=False)
    check_env_specs(env)
    assert "map" not in env.reset().keys()


def test_default_pool_from_the_turtlebot3_preset():
    env = TurtleBotEnv(num_envs=3, num_maps=2, seed=0, lidar_resolution=56)
    td = env.reset()
    assert torch.allclose(td["map", "extent"], torch.tensor(EXTENT).expand(3, 4))
    assert (env.clearance(td["position"]) >= env.robot_radius).all()


def test_random_rollout_stays_in_arena_or_flags_collision(box_pool):
    env = small_env(box_pool, 64, max_episode_steps=40, include_map=False)
    td = env.rollout(120, break_when_any_done=False)
    pos, collision = td["next", "position"], td["next", "collision"].squeeze(-1)
    xmin, ymin, xmax, ymax = EXTENT
    r = env.robot_radius
    inside = (pos[..., 0] - r >= xmin) & (pos[..., 0] + r <= xmax) & (pos[..., 1] - r >= ymin) & (pos[..., 1] + r <= ymax)
    assert (inside | collision).all()
    assert collision.any(), "random driving for 120 steps should hit something"
    assert torch.equal(td["next", "terminated"], td["next", "collision"] | td["next", "goal_reached"])


@pytest.mark.parametrize("linear,angular", [(0.8, 0.5), (1.0, -1.0), (0.5, 0.0), (-0.3, 0.2)])
def test_kinematics_match_the_closed_form(empty_pool, linear, angular):
    env = small_env(empty_pool, 4, max_episode_steps=None, goal_radius=1e-6)
    td = env.reset()
    x0, y0, th0 = env.pose.clone().unbind(-1)
    steps = 60
    action = torch.tensor([[linear, angular]]).expand(4, 2)
    v, w = linear * env.model.max_linear_velocity, angular * env.model.max_angular_velocity
    for _ in range(steps):
        td = env.step(td.set("action", action))["next"]
    t = steps * env.control_period
    if w == 0:
        x = x0 + v * t * torch.cos(th0)
        y = y0 + v * t * torch.sin(th0)
    else:
        x = x0 + v / w * (torch.sin(th0 + w * t) - torch.sin(th0))
        y = y0 - v / w * (torch.cos(th0 + w * t) - torch.cos(th0))
    theta = th0 + w * t
    assert torch.allclose(env.pose[:, 0], x, atol=1e-4) and torch.allclose(env.pose[:, 1], y, atol=1e-4)
    assert torch.allclose(torch.sin(env.pose[:, 2]), torch.sin(theta), atol=1e-4)
    assert torch.allclose(torch.cos(env.pose[:, 2]), torch.cos(theta), atol=1e-4)
    obs = td["observation"]
    assert torch.allclose(obs[:, :2], env.pose[:, :2]) and torch.allclose(obs[:, 2], torch.sin(env.pose[:, 2]))
    assert torch.allclose(obs[:, 3], torch.cos(env.pose[:, 2]))


def test_actions_are_clipped_to_the_model_limits(empty_pool):
    pose = torch.zeros(1, 3)
    out = unicycle_step(pose, torch.tensor([0.22]), torch.tensor([0.0]), 0.1)
    assert torch.allclose(out, torch.tensor([[0.022, 0.0, 0.0]]))
    env = small_env(empty_pool, 2, model="waffle")
    td = env.reset()
    before = env.pose.clone()
    env.step(td.set("action", torch.tensor([[5.0, 0.0], [0.0, -5.0]])))
    assert torch.allclose((env.pose[0, :2] - before[0, :2]).norm(), torch.tensor(0.026), atol=1e-5)
    turned = torch.atan2(torch.sin(env.pose[1, 2] - before[1, 2]), torch.cos(env.pose[1, 2] - before[1, 2]))
    assert torch.allclose(turned, torch.tensor(-0.182), atol=1e-5)


def test_a_forward_only_robot_never_reverses_and_its_policy_never_asks_to(empty_pool):
    from dscrl.planner import make_control_modules

    env = small_env(empty_pool, 3, forward_only=True)
    check_env_specs(env)
    assert env.action_spec.space.low[0].tolist() == [0.0, -1.0]
    td = env.reset()
    before = env.pose.clone()
    env.step(td.set("action", torch.tensor([[-1.0, 0.0], [-1.0, 1.0], [1.0, 0.0]])))
    moved = (env.pose[:, :2] - before[:, :2]).norm(dim=-1)
    assert moved[:2].tolist() == [0.0, 0.0] and moved[2] == pytest.approx(0.022, abs=1e-5)  # a reverse command stops
    assert env.pose[1, 2] != before[1, 2]  # ... and still turns
    actor, _ = make_control_modules(env.observation_spec["observation"].shape[-1], env.action_spec)
    samples = torch.cat([actor(env.reset())["action"] for _ in range(20)])
    assert bool((samples[:, 0] >= 0).all()) and bool((samples[:, 0] < 0.5).any())  # forward speeds span [0, 1]


def box_disc_distance(points, box=BOX):
    dx = np.maximum(np.maximum(box[0] - points[:, 0], points[:, 0] - box[2]), 0)
    dy = np.maximum(np.maximum(box[1] - points[:, 1], points[:, 1] - box[3]), 0)
    return np.hypot(dx, dy)


def test_collision_flagged_exactly_when_the_disc_overlaps(box_pool):
    n = 2000
    env = small_env(box_pool, n, max_episode_steps=None)
    td = env.reset()
    g = torch.Generator().manual_seed(1)
    xy = torch.rand(n, 2, generator=g) * 2.3 - 1.15
    env.maps.assign(torch.arange(n), torch.zeros(n, dtype=torch.long))  # everyone on the box map
    env.pose = torch.cat((xy, torch.rand(n, 1, generator=g) * 6.28), dim=-1)
    td = env.step(TensorDict({"action": torch.zeros(n, 2), "goal": env.goal}, [n]))["next"]
    points = xy.numpy().astype(np.float64)
    wall = np.minimum.reduce([points[:, 0] + 1.21, 1.21 - points[:, 0], points[:, 1] + 1.21, 1.21 - points[:, 1]])
    distance = np.minimum(box_disc_distance(points), wall)
    pixel = 2.42 / 112
    # Exact up to the map's rasterisation: decided everywhere but within one pixel of the rim.
    decided = np.abs(distance - env.robot_radius) > pixel
    expected = distance < env.robot_radius
    flagged = td["collision"].squeeze(-1).numpy()
    assert decided.sum() > 1500
    assert (flagged[decided] == expected[decided]).all()
    assert flagged[expected & decided].all() and not flagged[~expected & decided].any()


def test_reward_is_the_decrease_in_goal_distance(box_pool):
    env = small_env(box_pool, 16, max_episode_steps=30)
    td = env.rollout(30, break_when_any_done=False)
    goal = td["goal"]
    before = (goal - td["position"]).norm(dim=-1)
    after = (goal - td["next", "position"]).norm(dim=-1)
    # Steps that end an episode reset the robot, so compare within episodes only (the next row is
    # the post-step state before any reset).
    assert torch.allclose(td["next", "reward"].squeeze(-1), before - after, atol=1e-5)
    assert torch.allclose(control_reward(goal[:, 0], td["position"][:, 0], td["next", "position"][:, 0]).squeeze(-1), before[:, 0] - after[:, 0])


def test_goal_reached_sets_done_only_when_it_terminates(empty_pool):
    for terminate in (True, False):
        env = small_env(empty_pool, 3, terminate_on_goal=terminate, goal_radius=0.1)
        td = env.reset()
        ahead = torch.stack((torch.cos(env.pose[:, 2]), torch.sin(env.pose[:, 2])), -1)
        goal = env.pose[:, :2] + 0.15 * ahead  # one full-speed step (0.022 m) from 0.15 m: then within 0.13
        goal[2] = env.pose[2, :2] - 1.0 * ahead[2]  # robot 2's goal is far behind it
        td.set("goal", goal)
        for _ in range(3):
            td = env.step(td.set("action", torch.tensor([[1.0, 0.0]]).expand(3, 2)))["next"]
        reached = td["goal_reached"].squeeze(-1)
        assert reached.tolist() == [True, True, False]
        assert td["terminated"].squeeze(-1).tolist() == ([True, True, False] if terminate else [False, False, False])
        assert torch.equal(td["done"], td["terminated"] | td["truncated"])
        assert torch.allclose(td["goal"], goal)


def test_truncation_after_max_episode_steps(empty_pool):
    env = small_env(empty_pool, 2, max_episode_steps=5)
    td = env.reset()
    for step in range(1, 6):
        td = env.step(td.set("action", torch.zeros(2, 2)))
        nxt = td["next"]
        assert nxt["truncated"].all() == (step == 5)
        assert not nxt["terminated"].any()
        assert torch.equal(nxt["done"], nxt["truncated"])
        td = nxt


def test_partial_reset_touches_only_the_named_robots(box_pool):
    env = small_env(box_pool, 6, max_episode_steps=None)
    td = env.reset()
    for _ in range(4):
        td = env.step(td.set("action", torch.full((6, 2), 0.3)))["next"]
    before = td.clone()
    steps_before = env.step_count.clone()
    reset = torch.tensor([False, True, False, True, False, False]).unsqueeze(-1)
    out = env.reset(td.clone().set("_reset", reset))
    keep = ~reset.squeeze(-1)
    for key in ("observation", "goal", "goal_obs", "position", "map_index", ("map", "mask"), ("map", "sdf")):
        assert torch.equal(out[key][keep], before[key][keep]), key
    assert (env.step_count[~keep] == 0).all() and torch.equal(env.step_count[keep], steps_before[keep])
    assert not torch.equal(out["position"][~keep], before["position"][~keep])


def test_start_groups_share_map_start_heading_and_goal_at_a_full_reset_only(box_pool):
    env = small_env(box_pool, 8, start_groups=4, max_episode_steps=None)
    td = env.reset()
    for key in ("position", "goal", "map_index", "observation"):
        first, second = td[key].reshape(2, 4, -1).unbind(0)
        assert (first == first[:1]).all() and (second == second[:1]).all(), key
    assert not torch.equal(td["position"][0], td["position"][4])
    torch.testing.assert_close(env.pose[:4], env.pose[:1].expand(4, 3), rtol=0, atol=0)
    # a partial reset draws for each robot it touches
    out = env.reset(td.clone().set("_reset", torch.tensor([True, True, False, False, False, False, False, False]).unsqueeze(-1)))
    assert not torch.equal(out["position"][0], out["position"][1])
    # one per robot (the default) draws the same stream as before groups existed
    torch.testing.assert_close(small_env(box_pool, 8, start_groups=1).reset()["position"], small_env(box_pool, 8).reset()["position"])
    for bad in (0, 3, 2.5, True, "two", None):
        with pytest.raises(ValueError, match="start_groups"):
            small_env(box_pool, 8, start_groups=bad)


def test_goal_given_at_reset_or_between_steps_is_used(box_pool):
    env = small_env(box_pool, 4)
    goal = torch.tensor([[-0.8, 0.8], [-0.8, -0.8], [0.9, 0.9], [-0.5, 0.0]])
    td = env.reset(TensorDict({"goal": goal}, [4]), set_state=True)
    assert torch.equal(td["goal"], goal)
    assert torch.allclose(td["goal_obs"], goal_in_robot_frame(goal, env.pose[:, :2], env.pose[:, 2]))
    new_goal = goal.flip(0)
    td = env.step(td.set("goal", new_goal).set("action", torch.zeros(4, 2)))["next"]
    assert torch.equal(td["goal"], new_goal)
    assert torch.allclose(td["goal_obs"], env.relative_goal(new_goal))
    # the relative goal: x ahead of the robot, y to its left
    rel = env.relative_goal(env.pose[:, :2] + torch.stack((torch.cos(env.pose[:, 2]), torch.sin(env.pose[:, 2])), -1))
    assert torch.allclose(rel, torch.tensor([[1.0, 0.0]]).expand(4, 2), atol=1e-5)
    with pytest.raises(ValueError, match="goal must be"):
        env.relative_goal(torch.zeros(3, 2))
    # A plain reset uses a goal that changes the robot's current one, and draws a goal otherwise
    # (torchrl carries the last goal into partial resets).
    current = env.goal.clone()
    mixed = current.clone()
    mixed[0] = torch.tensor([0.9, -0.9])
    out = env.reset(TensorDict({"goal": mixed}, [4]))
    assert torch.equal(out["goal"][0], mixed[0])
    assert not torch.equal(out["goal"][1:], current[1:])


def test_seeded_runs_are_reproducible(box_pool):
    def run(seed):
        env = small_env(box_pool, 8, seed=seed, actuation_noise=0.1, odometry_noise=0.01, range_noise=0.01, max_episode_steps=10)
        g = torch.Generator().manual_seed(3)
        td = env.reset()
        rows = [td["observation"].clone()]
        for _ in range(25):
            td.set("action", torch.rand(8, 2, generator=g) * 2 - 1)
            td = env.step_and_maybe_reset(td)[1]
            rows.append(td["observation"].clone())
        return torch.stack(rows)

    assert torch.equal(run(7), run(7))
    assert not torch.equal(run(7), run(8))


def test_noise_makes_the_dynamics_stochastic(empty_pool):
    env = small_env(empty_pool, 2, actuation_noise=0.2)
    td = env.reset()
    pose = env.pose.clone()
    pose[1] = pose[0]
    env.pose = pose
    env.step(td.set("action", torch.tensor([[0.5, 0.5]]).expand(2, 2)))
    assert not torch.allclose(env.pose[0], env.pose[1])
    quiet = small_env(empty_pool, 2)
    td = quiet.reset()
    pose = quiet.pose.clone()
    pose[1] = pose[0]
    quiet.pose = pose
    quiet.step(td.set("action", torch.tensor([[0.5, 0.5]]).expand(2, 2)))
    assert torch.equal(quiet.pose[0], quiet.pose[1])


def test_a_proportional_controller_reaches_goals(box_pool):
    n = 64
    env = small_env(make_pool([np.zeros((112, 112), bool)]), n, terminate_on_goal=False, max_episode_steps=None, min_goal_distance=0.8)
    td = env.reset()
    reached = torch.zeros(n, dtype=torch.bool)
    for _ in range(250):
        ahead, left = td["goal_obs"].unbind(-1)
        bearing = torch.atan2(left, ahead)
        angular = (2.0 * bearing).clamp(-1, 1)
        linear = (ahead.clamp(min=0) * 3.0).clamp(0, 1) * torch.cos(bearing).clamp(min=0)
        td = env.step(td.set("action", torch.stack((linear, angular), -1)))["next"]
        reached |= td["goal_reached"].squeeze(-1)
        assert not td["collision"].any()
    assert reached.all(), f"{int((~reached).sum())} of {n} robots never reached their goal"


def test_bad_arguments_raise_clear_errors(box_pool):
    with pytest.raises(ValueError, match="num_envs"):
        TurtleBotEnv(num_envs=0, map_pool=box_pool)
    with pytest.raises(ValueError, match="model must be one of"):
        TurtleBotEnv(num_envs=1, map_pool=box_pool, model="kobuki")
    with pytest.raises(ValueError, match="num_beams"):
        TurtleBotEnv(num_envs=1, map_pool=box_pool, num_beams=7)
    with pytest.raises(ValueError, match="goal_radius"):
        TurtleBotEnv(num_envs=1, map_pool=box_pool, goal_radius=-0.1)
    with pytest.raises(ValueError, match="max_episode_steps"):
        TurtleBotEnv(num_envs=1, map_pool=box_pool, max_episode_steps=0)
    with pytest.raises(ValueError, match="map_pool"):
        TurtleBotEnv(num_envs=1, map_pool=object())


def test_free_space_sampler_keeps_the_clearance_and_covers_the_free_space(box_pool):
    from dscrl.envs.common import FreeSpaceSampler

    sampler = FreeSpaceSampler(box_pool.sdf, box_pool.extent, clearance=0.15)
    index = torch.zeros(4000, dtype=torch.long)
    points = sampler.sample(index, torch.Generator().manual_seed(0))
    p = points.numpy().astype(np.float64)
    exact = np.minimum(box_disc_distance(p), np.minimum.reduce([p[:, 0] + 1.21, 1.21 - p[:, 0], p[:, 1] + 1.21, 1.21 - p[:, 1]]))
    assert exact.min() >= 0.15 - 2.42 / 112  # the pool's SDF is exact to about a pixel
    # Uniform: the four quadrants get shares close to their free areas.
    quadrant = (points[:, 0] > 0).long() * 2 + (points[:, 1] > 0).long()
    shares = torch.bincount(quadrant, minlength=4).float() / len(points)
    assert shares.min() > 0.15 and shares.max() < 0.35
    with pytest.raises(ValueError, match="no free cell"):
        FreeSpaceSampler(box_pool.sdf, box_pool.extent, clearance=5.0)


def test_torchrl_collector_drives_the_env_with_partial_resets(box_pool):
    from torchrl.collectors import Collector

    env = small_env(box_pool, 8, include_map=False, max_episode_steps=12)
    collector = Collector(env, None, frames_per_batch=8 * 30, total_frames=8 * 30)
    batch = next(iter(collector))
    collector.shutdown()
    assert batch.shape == (8, 30)
    assert batch["next", "truncated"].sum() >= 8  # every robot timed out at least once
    # eq. 10 holds on every transition, across the partial resets the collector triggered
    decrease = (batch["goal"] - batch["position"]).norm(dim=-1) - (batch["goal"] - batch["next", "position"]).norm(dim=-1)
    assert torch.allclose(batch["next", "reward"].squeeze(-1), decrease, atol=1e-5)
    # after a done, the next row starts a fresh episode on a freshly drawn start
    done = batch["next", "done"].squeeze(-1)[:, :-1]
    moved = (batch["position"][:, 1:] - batch["next", "position"][:, :-1]).norm(dim=-1)
    assert (moved[done] > 0).all() and torch.allclose(moved[~done], torch.zeros(()), atol=1e-6)


def test_lidar_block_locates_the_normalised_ranges_in_the_observation():
    env = TurtleBotEnv(num_envs=3, num_maps=2, seed=0)
    td = env.reset()
    block, max_range = env.lidar_block
    torch.testing.assert_close(td["observation"][:, block] * max_range, env.lidar_ranges())
