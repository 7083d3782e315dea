"""Tests of the gymnasium TurtleBot3 (dscrl/TurtleBot3-v0) and of the top-down rendering."""

import gymnasium
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import dscrl.envs  # noqa: F401  (registers the gymnasium ids)
from dscrl.envs.render import ROBOT, GOAL, render_top_down
from dscrl.envs.turtlebot import TurtleBotGymEnv


@pytest.fixture(scope="module")
def gym_env():
    return gymnasium.make("dscrl/TurtleBot3-v0", num_maps=2, lidar_resolution=56, render_mode="rgb_array")


def test_registered_env_passes_the_gymnasium_checker(gym_env):
    check_env(gym_env.unwrapped, skip_render_check=False)


def test_gym_episode_observations_rewards_and_info(gym_env):
    obs, info = gym_env.reset(seed=3)
    assert obs["observation"].shape == (40,) and obs["observation"].dtype == np.float32
    assert np.all((obs["observation"][4:] >= 0) & (obs["observation"][4:] <= 1))
    assert set(info) == {"goal_reached", "collision", "position"}
    start = info["position"]
    obs2, reward, terminated, truncated, info2 = gym_env.step(np.array([1.0, 0.0], np.float32))
    goal = obs["goal"]
    assert reward == pytest.approx(np.linalg.norm(goal - start) - np.linalg.norm(goal - info2["position"]), abs=1e-5)
    assert np.linalg.norm(info2["position"] - start) == pytest.approx(0.022, abs=1e-5)
    again, _ = gym_env.reset(seed=3)
    assert np.array_equal(again["observation"], obs["observation"])


def test_a_forward_only_gym_env_declares_its_bounds_and_passes_the_checker():
    env = TurtleBotGymEnv(num_maps=2, lidar_resolution=56, forward_only=True)
    assert env.action_space.low.tolist() == [0.0, -1.0] and env.action_space.high.tolist() == [1.0, 1.0]
    check_env(env, skip_render_check=True)


def test_gym_reset_takes_a_goal_option():
    env = TurtleBotGymEnv(num_maps=2, lidar_resolution=56)
    obs, _ = env.reset(seed=0, options={"goal": [0.5, -0.5]})
    assert np.allclose(obs["goal"], [0.5, -0.5])


def test_render_shows_the_robot_and_the_goal(gym_env):
    gym_env.reset(seed=1)
    for _ in range(5):
        gym_env.step(np.array([0.5, 0.2], np.float32))
    image = gym_env.render()
    assert image.shape == (448, 448, 3) and image.dtype == np.uint8
    env = gym_env.unwrapped.env
    x, y = env.pose[0, :2].tolist()
    col, row = int((x + 1.21) / 2.42 * 448), int((1.21 - y) / 2.42 * 448)
    assert np.abs(image[row, col].astype(int) - ROBOT).sum() < 40 or np.abs(image[row + 3, col].astype(int) - ROBOT).sum() < 40


def test_render_top_down_draws_in_the_world_convention():
    mask = np.zeros((20, 20), bool)
    mask[:10, :] = True  # top half (y > 0) is obstacle
    image = render_top_down(mask, (-1, -1, 1, 1), goal=(0.5, -0.5), goal_radius=0.1, size=200)
    assert image[20, 100].tolist() != image[180, 100].tolist()  # top vs bottom differ
    assert np.abs(image[150, 150].astype(int) - GOAL).sum() < 10  # goal at x=0.5, y=-0.5
    with pytest.raises(ValueError, match="extent"):
        render_top_down(mask, (1, 1, 0, 0))
    with pytest.raises(ValueError, match="mask"):
        render_top_down(np.zeros(5, bool), (-1, -1, 1, 1))
