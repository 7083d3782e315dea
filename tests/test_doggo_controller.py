"""The Doggo controller: the trot gait prior (dscrl/planner/gait.py) and examples/train_doggo_controller.py."""

import importlib.util
import math
from pathlib import Path

import pytest
import torch
from tensordict import TensorDict
from torchrl.envs import TransformedEnv
from torchrl.envs.utils import check_env_specs
from torchrl.modules import ProbabilisticActor

from dscrl.envs.doggo import DoggoEnv
from dscrl.maps import LayoutGenerator, MapPool
from dscrl.planner.gait import VELOCITY_DIM, TrotGait, make_gait_modules

ROOT = Path(__file__).resolve().parents[1]


def _script():
    spec = importlib.util.spec_from_file_location("train_doggo_controller", ROOT / "examples" / "train_doggo_controller.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.fixture(scope="module")
def pool():
    return MapPool.generate(LayoutGenerator.from_preset("doggo"), num_maps=2, resolution=48, seed=0)


@pytest.fixture(scope="module")
def script():
    return _script()


def test_gait_env_specs_phase_and_the_trot_pattern(pool):
    env = TransformedEnv(DoggoEnv(num_envs=3, map_pool=pool, seed=0, include_map=False), TrotGait())
    check_env_specs(env)
    assert env.action_spec.shape == (3, VELOCITY_DIM)
    assert env.base_env.action_spec.shape == (3, 12)
    td = env.reset()
    assert torch.equal(td["gait_phase"], torch.tensor([[0.0, 1.0]] * 3))
    td = env.step(td.set("action", torch.zeros(3, VELOCITY_DIM)))["next"]
    step = 2 * math.pi * 2.0 * 0.1  # 2 Hz, 0.1 s per step
    assert torch.allclose(td["gait_phase"], torch.tensor([[math.sin(step), math.cos(step)]] * 3), atol=1e-6)
    gait = env.transform
    # at phi = pi/2 legs fl and br (offset 0) have sin = 1, fr and bl (offset pi) sin = -1
    quarter = torch.tensor([1.0, 0.0])
    forward = gait.joint_commands(torch.tensor([1.0, 0.0, 0.0]), quarter)
    assert torch.allclose(forward[0:4], torch.tensor([1.0, 1.0, -1.0, -1.0]), atol=1e-6)  # F_i sin(phi_i)
    assert torch.allclose(forward[4:8], torch.zeros(4), atol=1e-6)  # E cos(phi_i) = 0 at the quarter cycle
    assert torch.allclose(forward[8:12], torch.tensor([1.0, -1.0, -1.0, 1.0]), atol=1e-6)  # K sin(phi_i)
    # strides mix the three patterns and clip: forward + left = (0, -2, 2, 0) -> (0, -1, 1, 0)
    mixed = gait.joint_commands(torch.tensor([1.0, 1.0, 0.0]), quarter)
    assert torch.allclose(mixed[0:4], torch.tensor([0.0, 1.0, -1.0, 0.0]), atol=1e-6)  # times sin(phi_i)
    # with a residual, the command has 15 entries and each residual adds residual_scale to its joint
    residual = TrotGait(residual_scale=0.2, control_period=0.1)
    assert residual.command_dim == 15
    command = torch.cat([torch.zeros(3), torch.ones(12)])
    assert torch.allclose(residual.joint_commands(command, quarter)[4:8], torch.full((4,), 0.2), atol=1e-6)


def test_the_command_directions_move_the_robot_that_way():
    from dscrl.maps.layout import Circle, Layout

    open_floor = MapPool.from_layouts([Layout((-1.5, -1.5, 1.5, 1.5), (Circle((1.4, 1.4), 0.02),), start=(-1.0, -1.0))],
                                      resolution=48)
    env = TransformedEnv(DoggoEnv(num_envs=3, map_pool=open_floor, seed=0, include_map=False, max_episode_steps=None),
                         TrotGait())
    env.reset()
    env.base_env.place([0, 1, 2], torch.zeros(3, 2))
    td = env.reset(TensorDict({"_reset": torch.zeros(3, 1, dtype=torch.bool)}, [3]))
    yaw = 0.0
    for _ in range(10):  # 1 s
        before = env.base_env._heading[2].item()
        td = env.step(td.set("action", torch.tensor([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]])))["next"]
        yaw += math.remainder(env.base_env._heading[2].item() - before, 2 * math.pi)
    moved = td["position"]
    assert moved[0, 0] > 0.15 and abs(moved[0, 1]) < 0.05  # forward
    assert moved[1, 1] > 0.05 and abs(moved[1, 0]) < 0.05  # left
    assert yaw > 0.4 and moved[2].norm() < 0.05  # counter-clockwise on the spot


def test_a_nan_command_is_refused_before_the_robot_moves(pool):
    env = TransformedEnv(DoggoEnv(num_envs=2, map_pool=pool, seed=0, include_map=False), TrotGait())
    td = env.reset()
    state = env.base_env._state.copy()
    command = torch.zeros(2, VELOCITY_DIM)
    command[1, 2] = float("nan")
    with pytest.raises(ValueError, match="gait command.*NaN"):
        env.step(td.set("action", command))
    assert (env.base_env._state == state).all()
    with pytest.raises(ValueError, match="3 entries"):
        env.transform.joint_commands(torch.zeros(12), torch.tensor([0.0, 1.0]))


def test_gait_actor_and_critic_shapes_and_bounds():
    actor, critic, scaler = make_gait_modules(command_dim=VELOCITY_DIM, lidar=(slice(58, 74), 3.0), near_range=0.5)
    assert isinstance(actor, ProbabilisticActor)
    observation = torch.randn(64, 74) * 5
    scaler.fit(observation)
    td = TensorDict({"observation": observation, "goal_obs": torch.randn(64, 2), "gait_phase": torch.randn(64, 2)}, [64])
    actor(td)
    critic(td)
    assert td["action"].shape == (64, VELOCITY_DIM) and td["action"].abs().max() <= 1.0
    assert td["action_log_prob"].shape == (64,) and torch.isfinite(td["action_log_prob"]).all()
    assert td["state_value"].shape == (64, 1)
    # the scaler's statistics travel with the actor's weights
    assert any(key.endswith("scaler.loc") for key in actor.state_dict())
    assert torch.allclose(scaler(observation).std(0), torch.ones(74), atol=1e-4)


def test_the_residual_policy_starts_at_the_goal_seeking_command():
    from torchrl.envs.utils import ExplorationType, set_exploration_type

    actor, _, _ = make_gait_modules(lidar=(slice(58, 74), 3.0))
    goal = torch.tensor([[1.0, 0.0], [0.0, 2.0], [-0.3, 0.0], [0.2, 0.2]])
    observation = torch.randn(4, 74)
    observation[:, 58:74] = 1.0  # nothing within the LiDAR's range
    td = TensorDict({"observation": observation, "goal_obs": goal, "gait_phase": torch.randn(4, 2)}, [4])
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        command = actor(td)["action"]
    bearing = torch.atan2(goal[:, 1:], goal[:, :1])
    expected = 0.95 * torch.cat([goal / goal.norm(dim=1, keepdim=True), (0.5 * bearing).clamp(-1, 1)], 1)
    assert (command - expected).abs().max() < 0.1  # the residual network starts small
    # an obstacle 0.2 m straight ahead (beam 0) pushes the forward command back
    observation[:, 58] = 0.2 / 3.0
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        pushed = actor(td.set("observation", observation))["action"]
    ahead = [0, 1, 3]  # the goal behind already commands full speed backwards
    assert (pushed[ahead, 0] < command[ahead, 0] - 0.1).all()
    with pytest.raises(ValueError, match="initial_scale"):
        make_gait_modules(near_range=0.0, initial_scale=0.0)


def test_zero_residual_leaves_the_prior_command_alone():
    from torchrl.envs.utils import ExplorationType, set_exploration_type

    from dscrl.planner.gait import ResidualOverPrior

    actor, _, _ = make_gait_modules(lidar=(slice(58, 74), 3.0))
    residual = next(m for m in actor.modules() if isinstance(m, ResidualOverPrior))
    for parameter in residual.net.parameters():  # a "trained" residual far from zero
        torch.nn.init.normal_(parameter, std=0.5)
    td = TensorDict({"observation": torch.randn(5, 74).abs(), "goal_obs": torch.randn(5, 2),
                     "gait_phase": torch.randn(5, 2)}, [5])
    prior = residual.prior(td["goal_obs"], td["observation"])
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        trained = actor(td.clone())["action"]
        residual.zero_residual()
        alone = actor(td.clone())["action"]
    torch.testing.assert_close(alone, 0.95 * prior, atol=1e-5, rtol=1e-5)
    assert (trained - alone).abs().max() > 0.05


TINY_RUN = ["--num-envs", "4", "--steps", "16", "--num-maps", "2", "--resolution", "48", "--minibatch", "32",
            "--ppo-epochs", "1", "--num-cells", "32", "32", "--scaler-steps", "5", "--horizon", "5", "--no-progress"]


def test_a_tiny_training_run_checkpoints_and_resumes_exactly(script, tmp_path):
    straight, split = tmp_path / "straight", tmp_path / "split"
    script.main(["--out", str(straight), "--frames", "192"] + TINY_RUN)  # 3 iterations of 64 frames
    script.main(["--out", str(split), "--frames", "128"] + TINY_RUN)  # 2 iterations, then interrupted
    assert (split / "checkpoint.pt").exists() and (split / "checkpoint.prev.pt").exists()
    assert torch.load(split / "checkpoint.prev.pt", weights_only=True)["counters"]["iteration"] == 1
    report = script.main(["--out", str(split), "--frames", "192", "--resume"] + TINY_RUN)
    assert report["counters"]["iteration"] == 3 and report["counters"]["frames"] == 192
    a = torch.load(straight / "checkpoint.pt", weights_only=False)
    b = torch.load(split / "checkpoint.pt", weights_only=False)
    for part in ("actor", "critic"):
        for key in a[part]:
            assert torch.equal(a[part][key], b[part][key]), f"{part}.{key} differs after resuming"
    assert torch.equal(a["torch_rng"], b["torch_rng"])
    assert (split / "logs" / "scalars" / "ppo" / "loss_objective.csv").read_text().count("\n") == 3
    assert (split / "controller.pt").stat().st_size < 5_000_000


def test_a_run_folder_with_a_checkpoint_or_in_use_is_refused_before_anything_changes(script, tmp_path):
    from run_locks import locked_by_another_process

    run = tmp_path / "run"
    script.main(["--out", str(run), "--frames", "64"] + TINY_RUN)
    saved = (run / "checkpoint.pt").read_bytes()
    with pytest.raises(SystemExit, match="holds a training run's checkpoint: add --resume"):
        script.main(["--out", str(run), "--frames", "128"] + TINY_RUN)  # a new run would overwrite it
    assert (run / "checkpoint.pt").read_bytes() == saved
    other = tmp_path / "other"
    with locked_by_another_process(other) as holder:
        with pytest.raises(SystemExit, match=f"--out {other} is in use by another training process \\(pid {holder}\\)"):
            script.main(["--out", str(other), "--frames", "64"] + TINY_RUN)
        assert sorted(p.name for p in other.iterdir()) == [".lock"]


def test_summary_counts_falls_and_collisions_as_failures(script):
    records = TensorDict({
        "subgoals_reached": torch.tensor([10, 6, 3, 0]),
        "collision": torch.tensor([False, True, False, True]),
        "success": torch.tensor([True, False, False, False]),
        "steps": torch.tensor([50, 20, 40, 1]),
    }, [4])
    summary = script.summarize_subgoal_episodes(records, horizon=10)
    # complete, collided after 6 (the last, maybe reached in the collision step, not credited), stuck after 3
    assert summary["subgoal_reach_rate"] == pytest.approx((10 + 5 + 3 + 0) / 40)
    assert summary["episode_success_rate"] == 0.25 and summary["collision_rate"] == 0.5 and summary["stuck_rate"] == 0.25


def test_evaluation_of_robots_that_fall_reaches_no_subgoal(script):
    model = {"num_cells": [16], "near_range": 0.5, "gait_frequency": 2.0, "gait_elevation": 0.5, "gait_ankle": 1.0,
             "residual_scale": 0.0}
    actor, _, _ = script.make_modules(model)
    # a fall height above the standing torso (0.187 m): every robot has fallen at its first step
    result = script.evaluate(actor, model, episodes=3, horizon=4, resolution=48, progress=False, fall_height=0.25)
    assert result["episodes"] == 3 and result["collision_rate"] == 1.0
    assert result["subgoal_reach_rate"] == 0.0 and result["episode_success_rate"] == 0.0
