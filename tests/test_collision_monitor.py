"""The LiDAR collision monitor: the speed it allows, and what it does to a robot driving blind."""

import math

import pytest
import torch
from torchrl.envs import TransformedEnv

from dscrl.envs import TurtleBotEnv
from dscrl.envs.collision_monitor import CollisionMonitor, safe_command, safe_speed_scale
from dscrl.envs.turtlebot import unicycle_step

BEAMS, MAX_RANGE, DT, KEEP = 36, 3.5, 0.1, 0.125
V_MAX, W_MAX = 0.22, 2.84


def ranges_with(hits: dict) -> torch.Tensor:
    """One robot's scan: nothing in range except ``{beam: metres}``."""
    ranges = torch.full((1, BEAMS), MAX_RANGE)
    for beam, metres in hits.items():
        ranges[0, beam] = metres
    return ranges


def scale_for(ranges, linear, angular=0.0):
    return safe_speed_scale(ranges, torch.tensor([linear]), torch.tensor([angular]), DT, KEEP, MAX_RANGE).item()


def test_the_speed_towards_a_wall_is_the_largest_level_that_keeps_the_margin():
    ahead = ranges_with({0: 0.13})  # a hit point 13 cm straight ahead; 0.22 m/s drives 2.2 cm per step
    scale = scale_for(ahead, 0.22)
    # level 1/8 leaves 0.13 - 0.00275 >= 0.125; level 2/8 would leave 0.1245
    assert scale == pytest.approx(0.125)
    assert 0.13 - scale * 0.22 * DT >= KEEP and 0.13 - (scale + 0.125) * 0.22 * DT < KEEP


def test_open_space_turning_and_backing_away_are_never_cut():
    assert scale_for(ranges_with({}), 0.22) == 1.0  # nothing in range
    ahead = ranges_with({0: 0.11})  # already inside the band
    assert scale_for(ahead, 0.22) == 0.0  # forward: stop
    assert scale_for(ahead, -0.22) == 1.0  # backing out of the band is allowed
    assert scale_for(ahead, 0.0, 2.84) == 1.0  # turning in place keeps the footprint
    behind = ranges_with({BEAMS // 2: 0.11})
    assert scale_for(behind, 0.22) == 1.0  # the obstacle is behind the robot
    # a batch in which only some robots are near an obstacle: each gets its own scale
    batch = torch.cat([ranges_with({}), ahead, ranges_with({0: 0.13})])
    scales = safe_speed_scale(batch, torch.full((3,), 0.22), torch.zeros(3), DT, KEEP, MAX_RANGE)
    assert scales.tolist() == [1.0, 0.0, 0.125]


def test_a_hit_point_beside_the_arc_is_checked_where_the_arc_ends():
    # turning left at full rate, the robot's chord points ~8 degrees left: a hit point at 20 degrees
    # left, 12.9 cm away, gets closer than straight ahead would bring it
    left = ranges_with({2: 0.129})
    straight, turning = scale_for(left, 0.22), scale_for(left, 0.22, 2.84)
    assert turning < 1.0 and turning <= straight
    chord = turning * 0.22 * DT * math.sin(math.pi * 0.284 / 2) / (math.pi * 0.284 / 2)
    moved = torch.tensor([chord * math.cos(0.142), chord * math.sin(0.142)])
    hit = 0.129 * torch.tensor([math.cos(math.radians(20)), math.sin(math.radians(20))])
    assert torch.linalg.vector_norm(hit - moved) >= KEEP - 1e-6


def command_for(ranges, linear, angular=0.0):
    v, w = safe_command(ranges, torch.tensor([linear]), torch.tensor([angular]), DT, KEEP, MAX_RANGE, V_MAX, W_MAX)
    return round(v.item(), 6), round(w.item(), 6)


def test_steering_keeps_the_command_where_it_is_safe_and_never_does_worse_than_stopping():
    assert command_for(ranges_with({}), 0.22, 1.0) == (0.22, 1.0)  # nothing near: unchanged
    ahead = ranges_with({0: 0.13})
    v, w = command_for(ahead, 0.22)
    # the closest admissible command: at least as close to (0.22, 0) as the speed-only answer
    cost = ((v - 0.22) / V_MAX) ** 2 + (w / W_MAX) ** 2
    assert cost <= (1 - scale_for(ahead, 0.22)) ** 2 + 1e-9
    end = unicycle_step(torch.zeros(1, 3), torch.tensor([v]), torch.tensor([w]), DT)[0, :2]
    assert torch.linalg.vector_norm(end - torch.tensor([0.13, 0.0])) >= KEEP - 1e-6
    # backing out of the band and turning in place stay as commanded
    inside = ranges_with({0: 0.11})
    assert command_for(inside, -0.22) == (-0.22, 0.0)
    assert command_for(inside, 0.0, 2.0) == (0.0, 2.0)


def test_a_held_robot_turns_toward_a_heading_it_can_drive_on():
    # an obstacle 70 degrees left, inside the band: every forward arc this step brings it closer
    # (one step turns 16 degrees at most), so the speed-only filter holds the robot still for good
    scan = ranges_with({7: 0.115})
    assert scale_for(scan, 0.22) == 0.0
    # from 90 degrees off (the nearest such heading on the 10-degree grid) full speed is admissible:
    # 20 degrees away, more than one step turns, so the robot turns in place at full rate, away
    assert scale_for(ranges_with({9: 0.115}), 0.22) == 1.0 and scale_for(ranges_with({8: 0.115}), 0.22) < 1.0
    assert command_for(scan, 0.22) == (0.0, -W_MAX)
    assert command_for(ranges_with({BEAMS - 7: 0.115}), 0.22) == (0.0, W_MAX)  # mirrored: turns left


def test_steering_reads_the_scan_as_a_surface_which_is_exact_for_straight_walls():
    from dscrl.envs.collision_monitor import _admissible

    # random straight walls 11-14 cm away in every direction, random commands: is the arc's end
    # as far from the wall as the rule asks (the wall itself, not the beams' hit points on it)?
    generator = torch.Generator().manual_seed(0)
    n = 4000
    distance = 0.11 + 0.03 * torch.rand(n, generator=generator)
    normal_angle = 2 * math.pi * torch.rand(n, generator=generator)
    beam = torch.arange(BEAMS) * 2 * math.pi / BEAMS
    facing = torch.cos(beam - normal_angle.unsqueeze(-1))
    scan = torch.where(facing > 0.05, distance.unsqueeze(-1) / facing.clamp_min(1e-6), MAX_RANGE).clamp(max=MAX_RANGE)
    v = V_MAX * (2 * torch.rand(n, 1, generator=generator) - 1)
    w = W_MAX * (2 * torch.rand(n, 1, generator=generator) - 1)
    end = unicycle_step(torch.zeros(n, 3), v[:, 0], w[:, 0], DT)[:, :2]
    after = distance - (end * torch.stack([normal_angle.cos(), normal_angle.sin()], -1)).sum(-1)
    truly = after >= torch.minimum(distance, torch.full_like(distance, KEEP)) - 1e-6
    surface = _admissible(scan, v, w, DT, KEEP, MAX_RANGE, surface=True)[:, 0]
    points = _admissible(scan, v, w, DT, KEEP, MAX_RANGE)[:, 0]
    assert torch.equal(surface, truly)
    assert not torch.equal(points, truly)  # hit points alone get some of them wrong, both ways


def drive_blind(monitor: bool, steps: int = 200, robots: int = 64, steer: bool = False):
    """Robots that drive forward at 50-100% speed with random turns: how many touch an obstacle."""
    base = TurtleBotEnv(num_envs=robots, num_maps=8, seed=0, max_episode_steps=None, terminate_on_goal=False)
    env = TransformedEnv(base, CollisionMonitor(steer=steer)) if monitor else base
    generator = torch.Generator().manual_seed(0)
    td = env.reset()
    collided = torch.zeros(robots, dtype=torch.bool)
    for _ in range(steps):
        action = torch.rand(robots, 2, generator=generator) * 2 - 1
        action[:, 0] = action[:, 0].abs() * 0.5 + 0.5
        td["action"] = action
        td = env.step(td)
        assert torch.equal(td["action"], action)  # the data keeps the policy's action
        collided |= td["next", "collision"].squeeze(-1)
        td = td["next"].clone()
    return collided.float().mean().item(), env


def test_robots_driving_blind_collide_with_the_monitor_off_and_almost_never_with_it_on():
    off, _ = drive_blind(False)
    on, env = drive_blind(True)
    assert off > 0.5
    assert on <= 0.05  # a corner between two beams; 1-2 of 64 here
    assert 0 < env.transform.interventions < env.transform.steps
    steered, env = drive_blind(True, steer=True)
    assert steered <= 0.05 and 0 < env.transform.interventions < env.transform.steps


def test_bad_arguments_and_envs_without_a_lidar_are_named():
    with pytest.raises(ValueError, match="margin"):
        CollisionMonitor(margin=-0.1)
    with pytest.raises(ValueError, match="levels"):
        CollisionMonitor(levels=1)
    with pytest.raises(ValueError, match="turns"):
        CollisionMonitor(steer=True, turns=0)
    with pytest.raises(TypeError, match="differential-drive env with a LiDAR"):
        CollisionMonitor()._inv_call(None)  # not attached to an env


def test_the_recipe_wraps_the_turtlebot_only_and_old_checkpoints_run_without_it():
    from dscrl.maps import LayoutGenerator, MapPool
    from dscrl.recipes.colearn import Config, config_from_checkpoint, make_env

    pool = MapPool.generate(LayoutGenerator.from_preset("turtlebot3"), num_maps=2, resolution=64, seed=0)
    env = make_env(Config(collision_monitor=True, collision_monitor_margin=0.03), pool, 2, seed=0)
    assert isinstance(env.transform, CollisionMonitor) and env.transform.margin == 0.03
    assert not env.transform.steer
    assert make_env(Config(collision_monitor=True, collision_monitor_steer=True), pool, 2, seed=0).transform.steer
    assert not isinstance(make_env(Config(), pool, 2, seed=0), TransformedEnv)
    with pytest.raises(ValueError, match="forward speed"):
        make_env(Config(robot="doggo", collision_monitor=True), pool, 2, seed=0)
    forward = make_env(Config(collision_monitor=True, forward_only=True), pool, 2, seed=0)
    assert forward.base_env.forward_only and forward.action_spec.space.low[0, 0] == 0.0
    with pytest.raises(ValueError, match="forward speed"):
        make_env(Config(robot="doggo", forward_only=True), pool, 2, seed=0)
    new = ("collision_monitor", "forward_only", "collision_monitor_steer")
    old = {key: value for key, value in vars(Config()).items() if key not in new}
    assert not any(getattr(config_from_checkpoint({"config": old}), key) for key in new)
