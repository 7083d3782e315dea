"""A LiDAR collision monitor for a differential-drive robot: a safety filter on the commanded velocity.

ROS 2's Nav2 stack ships a ``collision_monitor`` node between the controller and the motors: it
reads the laser scan and slows or stops the robot before its footprint would touch an obstacle.
:class:`CollisionMonitor` is that filter as a torchrl transform. The control policy's action is
stored as the policy chose it (PPO's log-probabilities stay the policy's); the env executes the
filtered one. Only the forward speed is scaled: a disc-shaped robot that turns in place keeps its
footprint, so stopping is always a safe choice and the policy can still steer away.
"""

from __future__ import annotations

import math

import torch
from tensordict import TensorDictBase
from torchrl.envs import Transform

from dscrl.envs.turtlebot import unicycle_step

__all__ = ["CollisionMonitor", "safe_speed_scale"]


def safe_speed_scale(ranges: torch.Tensor, linear: torch.Tensor, angular: torch.Tensor, dt: float,
                     keep: float, max_range: float, levels: int = 9) -> torch.Tensor:
    """The largest ``s`` in ``{0, 1/(levels-1), ..., 1}`` such that driving at ``(s v, w)`` for ``dt``
    keeps every LiDAR hit point at least ``keep`` metres from the robot's centre, or no closer than
    the nearest one is now (so a robot already inside the band may back out of it).

    ``ranges [N, K]`` are metric ranges of beams at ``2 pi k / K`` from the heading (a beam at
    ``max_range`` hit nothing); ``linear``, ``angular [N]`` in m/s and rad/s. The robot moves along
    the env's exact unicycle arc (:func:`~dscrl.envs.turtlebot.unicycle_step`).
    Returns ``[N]`` scales; ``s = 0`` (turning in place) is always admissible.
    """
    # a robot whose nearest hit point stays beyond `keep` after a full-length step (the arc's chord
    # is never longer than |v| dt) keeps its speed: only the others are checked
    near = (ranges.amin(-1) < keep + (linear * dt).abs() + 1e-4).nonzero().squeeze(-1)
    out = torch.ones_like(linear)
    if near.numel():
        out[near] = _checked_speed_scale(ranges[near], linear[near], angular[near], dt, keep, max_range, levels)
    return out


def _checked_speed_scale(ranges, linear, angular, dt, keep, max_range, levels) -> torch.Tensor:
    """:func:`safe_speed_scale` for robots that all need the check: every level against every hit point."""
    num_beams = ranges.shape[-1]
    beam = torch.arange(num_beams, device=ranges.device, dtype=ranges.dtype) * (2.0 * math.pi / num_beams)
    hits = torch.stack((ranges * torch.cos(beam), ranges * torch.sin(beam)), dim=-1)  # [N, K, 2], robot frame
    hit = ranges < max_range * (1.0 - 1e-4)
    scale = torch.linspace(0.0, 1.0, levels, device=ranges.device, dtype=ranges.dtype)  # [S]
    # where each speed level takes the robot, in its own frame
    speeds = (linear.unsqueeze(-1) * scale).reshape(-1)  # [N * S]
    start = torch.zeros(speeds.shape[0], 3, device=ranges.device, dtype=ranges.dtype)
    moved = unicycle_step(start, speeds, angular.repeat_interleave(levels), dt)[:, :2].reshape(-1, levels, 2)
    gap = torch.linalg.vector_norm(hits.unsqueeze(1) - moved.unsqueeze(2), dim=-1)  # [N, S, K]
    nearest = gap.masked_fill(~hit.unsqueeze(1), math.inf).amin(-1)  # [N, S]
    admissible = nearest >= torch.minimum(nearest[:, :1], torch.full_like(nearest[:, :1], keep)) - 1e-6
    # the largest admissible level (level 0 always is)
    best = (admissible * torch.arange(1, levels + 1, device=ranges.device)).argmax(-1)
    return scale[best]


class CollisionMonitor(Transform):
    """Scales the commanded forward speed so no LiDAR hit point comes within ``radius + margin``.

    For envs with the TurtleBot3's interface (``lidar_block()``, ``robot_radius``, ``control_period``
    and a ``model`` with ``max_linear_velocity`` / ``max_angular_velocity``; action = normalised
    ``(v, w)`` in [-1, 1]). The filter reads the current observation's LiDAR, so it sees what the
    robot's sensor sees (including its noise), never the map.

    Args:
        margin: metres beyond the robot radius the hit points keep (0.02: the 36 beams are 10 degrees
            apart, so a corner between two beams can sit ~1 cm closer than either hit point at 0.12 m).
        levels: how finely the speed is scaled (``levels`` values from 0 to 1).
        action_key, observation_key: the keys it reads.

    Attributes:
        interventions: number of robot-steps whose forward speed it cut since construction;
        steps: number of robot-steps it filtered.

    Example:
        >>> from torchrl.envs import TransformedEnv
        >>> from dscrl.envs import TurtleBotEnv
        >>> env = TransformedEnv(TurtleBotEnv(num_envs=4, num_maps=2, seed=0), CollisionMonitor())
        >>> td = env.reset()
        >>> td["action"] = torch.tensor([[1.0, 0.0]]).expand(4, 2)  # full speed ahead
        >>> td = env.step(td)
        >>> bool(td["action"][:, 0].eq(1.0).all())  # the policy's action is kept as it chose it
        True
    """

    def __init__(self, margin: float = 0.02, levels: int = 9, action_key="action", observation_key="observation"):
        if not margin >= 0:
            raise ValueError(f"margin must be >= 0 metres, got {margin!r}")
        if int(levels) != levels or levels < 2:
            raise ValueError(f"levels must be an integer >= 2, got {levels!r}")
        super().__init__(in_keys=[], out_keys=[], in_keys_inv=[action_key], out_keys_inv=[action_key])
        self.margin, self.levels = float(margin), int(levels)
        self.action_key, self.observation_key = action_key, observation_key
        self.interventions, self.steps = 0, 0

    def _robot(self):
        base = self.parent.base_env if self.parent is not None else None
        needed = ("lidar_block", "robot_radius", "control_period", "model")
        if base is None or not all(hasattr(base, name) for name in needed):
            raise TypeError("CollisionMonitor needs a differential-drive env with a LiDAR (TurtleBotEnv's "
                            f"{', '.join(needed)}); got {type(base).__name__}")
        return base

    def _inv_call(self, tensordict: TensorDictBase) -> TensorDictBase:
        base = self._robot()
        action = tensordict.get(self.action_key).clamp(-1.0, 1.0)
        lidar_slice, max_range = base.lidar_block
        ranges = tensordict.get(self.observation_key)[..., lidar_slice] * max_range
        model = base.model
        scale = safe_speed_scale(ranges.reshape(-1, ranges.shape[-1]),
                                 action[..., 0].reshape(-1) * model.max_linear_velocity,
                                 action[..., 1].reshape(-1) * model.max_angular_velocity,
                                 base.control_period, base.robot_radius + self.margin, max_range, self.levels)
        scale = scale.reshape(action.shape[:-1])
        self.interventions += int((scale < 1.0).sum())
        self.steps += scale.numel()
        filtered = torch.stack((action[..., 0] * scale, action[..., 1]), dim=-1)
        tensordict.set(self.action_key, filtered)
        return tensordict
