"""A LiDAR collision monitor for a differential-drive robot: a safety filter on the commanded velocity.

ROS 2's Nav2 stack ships a ``collision_monitor`` node between the controller and the motors: it
reads the laser scan and slows or stops the robot before its footprint would touch an obstacle.
:class:`CollisionMonitor` is that filter as a torchrl transform. The control policy's action is
stored as the policy chose it (PPO's log-probabilities stay the policy's); the env executes the
filtered one. By default only the forward speed is scaled: a disc-shaped robot that turns in place
keeps its footprint, so stopping is always a safe choice and the policy can still steer away. With
``steer=True`` the filter keeps the admissible command closest to the policy's, turning it too
(:func:`safe_command`).
"""

from __future__ import annotations

import math

import torch
from tensordict import TensorDictBase
from torchrl.envs import Transform

from dscrl.envs.turtlebot import unicycle_step

__all__ = ["CollisionMonitor", "safe_command", "safe_speed_scale"]

# neighbouring LiDAR hits closer than this (metres) are one surface: shorter than any gap a
# TurtleBot3 (0.21 m across) passes through, so joining them never closes a way out
_SURFACE_JOIN = 0.1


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
    out = torch.ones_like(linear)
    near = _near(ranges, linear, dt, keep)
    if near.numel():
        scale = torch.linspace(0.0, 1.0, levels, device=ranges.device, dtype=ranges.dtype)  # [S]
        v = linear[near].unsqueeze(-1) * scale
        ok = _admissible(ranges[near], v, angular[near].unsqueeze(-1).expand_as(v), dt, keep, max_range)
        # the largest admissible level (level 0 always is)
        out[near] = scale[(ok * torch.arange(1, levels + 1, device=ranges.device)).argmax(-1)]
    return out


def safe_command(ranges: torch.Tensor, linear: torch.Tensor, angular: torch.Tensor, dt: float, keep: float,
                 max_range: float, max_linear: float, max_angular: float, levels: int = 9,
                 turns: int = 9) -> tuple[torch.Tensor, torch.Tensor]:
    """The admissible command closest to ``(v, w)``: a minimum-change safety filter that may also steer.

    Candidates are ``(s v, w + d)`` for ``s`` in ``levels`` scales from 0 to 1 and ``d`` in ``turns``
    offsets spread evenly over ``[-max_angular, max_angular]`` (``w + d`` clipped to the robot's
    range); admissible as in :func:`safe_speed_scale`. The kept one minimises
    ``((s v - v) / max_linear)^2 + ((w + d - w) / max_angular)^2``. Why steer: a robot beside a
    wall that the controller points a little into is stopped by :func:`safe_speed_scale` (which
    keeps ``w``), and a deterministic controller held still sends the same command again; turning
    a little away keeps it moving. ``(0, w)`` is always admissible, so it never does worse than
    stopping. A robot that no candidate moves (one step turns it 16 degrees at most on a TurtleBot3)
    turns in place toward the nearest heading, on a 10-degree grid within +-90 degrees, from which
    its command is admissible. Distances are measured to the scan's surface (neighbouring hits less
    than 10 cm apart joined), and a command admissible as it is passes unchanged.
    Returns ``(linear, angular) [N]``.
    """
    _check_turns(turns)
    out_v, out_w = linear.clone(), angular.clone()
    near = _near(ranges, linear, dt, keep, surface=True)
    if near.numel():  # a command that is admissible as it is stays (it is its own closest)
        as_is = _admissible(ranges[near], linear[near].unsqueeze(-1), angular[near].unsqueeze(-1), dt, keep,
                            max_range, surface=True)[:, 0]
        near = near[~as_is]
    if near.numel():
        scale = torch.linspace(0.0, 1.0, levels, device=ranges.device, dtype=ranges.dtype)
        offset = torch.linspace(-max_angular, max_angular, turns, device=ranges.device, dtype=ranges.dtype) \
            if turns > 1 else torch.zeros(1, device=ranges.device, dtype=ranges.dtype)
        v0, w0 = linear[near], angular[near]
        v = (v0.view(-1, 1, 1) * scale.view(1, -1, 1)).expand(-1, levels, len(offset)).reshape(len(near), -1)
        w = (w0.view(-1, 1, 1) + offset.view(1, 1, -1)).clamp(-max_angular, max_angular) \
            .expand(-1, levels, len(offset)).reshape(len(near), -1)
        ok = _admissible(ranges[near], v, w, dt, keep, max_range, surface=True)
        cost = ((v - v0.unsqueeze(-1)) / max_linear) ** 2 + ((w - w0.unsqueeze(-1)) / max_angular) ** 2
        best = cost.masked_fill(~ok, math.inf).argmin(-1, keepdim=True)
        v_out, w_out = v.gather(-1, best).squeeze(-1), w.gather(-1, best).squeeze(-1)
        # held: no speed is admissible this step, however it turns (one step turns 16 degrees at
        # most); turn in place toward the nearest heading from which the command is admissible
        held = ((v_out == 0) & (v0 != 0)).nonzero().squeeze(-1)
        if held.numel():
            heading = torch.linspace(-math.pi / 2, math.pi / 2, 19, device=ranges.device, dtype=ranges.dtype)
            v_h = v0[held].unsqueeze(-1).expand(-1, len(heading))
            w_h = w0[held].unsqueeze(-1).expand(-1, len(heading))
            ok_h = _admissible(ranges[near][held], v_h, w_h, dt, keep, max_range, heading=heading.expand_as(v_h),
                               surface=True)
            free = ok_h.any(-1)
            nearest = heading[heading.abs().masked_fill(~ok_h, math.inf).argmin(-1)]
            turn = (nearest / dt).clamp(-max_angular, max_angular)
            w_out[held] = torch.where(free, turn, w_out[held])
        out_v[near], out_w[near] = v_out, w_out
    return out_v, out_w


def _check_turns(turns) -> int:
    if int(turns) != turns or turns < 1:
        raise ValueError(f"turns must be an integer >= 1, got {turns!r}")
    return int(turns)


def _near(ranges, linear, dt, keep, surface: bool = False) -> torch.Tensor:
    """Indices of robots whose nearest hit point could come within ``keep`` in one step: a robot
    whose nearest hit stays beyond ``keep`` after a full-length step (the arc's chord is never
    longer than ``|v| dt``) keeps its command, so only these are checked. With ``surface`` the
    scan's segments count: one sits at most half its length closer than its two hit points."""
    slack = _SURFACE_JOIN / 2 if surface else 0.0
    return (ranges.amin(-1) < keep + (linear * dt).abs() + slack + 1e-4).nonzero().squeeze(-1)


def _admissible(ranges, linear, angular, dt, keep, max_range, heading=None, surface: bool = False) -> torch.Tensor:
    """``[N, C]`` candidates ``(linear, angular)`` -> ``[N, C]``: after ``dt`` on each one's arc, every
    hit point is at least ``keep`` from the robot, or no closer than the nearest one is now.
    ``heading [N, C]``: the arcs start turned by this much (radians) from the robot's heading.
    ``surface``: distances to the scan's surface instead of its hit points: two neighbouring hits less
    than :data:`_SURFACE_JOIN` apart are joined by a segment (a wall between two beams is there too)."""
    num, num_beams = linear.shape[0], ranges.shape[-1]
    beam = torch.arange(num_beams, device=ranges.device, dtype=ranges.dtype) * (2.0 * math.pi / num_beams)
    hits = torch.stack((ranges * torch.cos(beam), ranges * torch.sin(beam)), dim=-1)  # [N, K, 2], robot frame
    hit = ranges < max_range * (1.0 - 1e-4)
    start = torch.zeros(linear.numel(), 3, device=ranges.device, dtype=ranges.dtype)
    if heading is not None:
        start[:, 2] = heading.reshape(-1)
    moved = unicycle_step(start, linear.reshape(-1), angular.reshape(-1), dt)[:, :2].reshape(num, -1, 2)
    if surface:
        # the scan's segments, once: hit k to hit k + 1 where both hit and lie close together
        a, ab = hits, hits.roll(-1, dims=1) - hits
        joined = hit & hit.roll(-1, dims=1) & (torch.linalg.vector_norm(ab, dim=-1) < _SURFACE_JOIN)
        length2 = ab.pow(2).sum(-1).clamp_min(1e-12).unsqueeze(1)

        def distance(points):  # [N, C, 2] -> [N, C]: to the nearest hit or joined segment
            t = ((points.unsqueeze(2) - a.unsqueeze(1)) * ab.unsqueeze(1)).sum(-1) / length2
            t = t.clamp(0.0, 1.0) * joined.unsqueeze(1)                      # a lone hit: its point
            foot = a.unsqueeze(1) + t.unsqueeze(-1) * ab.unsqueeze(1)       # [N, C, K, 2]
            gap = torch.linalg.vector_norm(points.unsqueeze(2) - foot, dim=-1)
            return gap.masked_fill(~hit.unsqueeze(1), math.inf).amin(-1)
        nearest = distance(moved)
        now = distance(torch.zeros_like(moved[:, :1]))
    else:
        gap = torch.linalg.vector_norm(hits.unsqueeze(1) - moved.unsqueeze(2), dim=-1)  # [N, C, K]
        nearest = gap.masked_fill(~hit.unsqueeze(1), math.inf).amin(-1)  # [N, C]
        now = torch.linalg.vector_norm(hits, dim=-1).masked_fill(~hit, math.inf).amin(-1, keepdim=True)
    return nearest >= torch.minimum(now, torch.full_like(now, keep)) - 1e-6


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
        steer: also change the angular speed where that keeps the robot moving: the admissible
            command closest to the policy's, and a held robot turns toward a heading it can drive
            on (:func:`safe_command`, ``turns`` angular offsets).
        turns: angular offsets tried with ``steer`` (spread over the robot's whole angular range).
        action_key, observation_key: the keys it reads.

    Attributes:
        interventions: number of robot-steps whose command it changed since construction;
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

    def __init__(self, margin: float = 0.02, levels: int = 9, steer: bool = False, turns: int = 9,
                 action_key="action", observation_key="observation"):
        if not margin >= 0:
            raise ValueError(f"margin must be >= 0 metres, got {margin!r}")
        if int(levels) != levels or levels < 2:
            raise ValueError(f"levels must be an integer >= 2, got {levels!r}")
        turns = _check_turns(turns)  # here too, so a bad value fails at construction, not at the first step
        super().__init__(in_keys=[], out_keys=[], in_keys_inv=[action_key], out_keys_inv=[action_key])
        self.margin, self.levels = float(margin), int(levels)
        self.steer, self.turns = bool(steer), int(turns)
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
        v = action[..., 0].reshape(-1) * model.max_linear_velocity
        w = action[..., 1].reshape(-1) * model.max_angular_velocity
        ranges, keep = ranges.reshape(-1, ranges.shape[-1]), base.robot_radius + self.margin
        if self.steer:
            v_safe, w_safe = safe_command(ranges, v, w, base.control_period, keep, max_range, model.max_linear_velocity,
                                          model.max_angular_velocity, self.levels, self.turns)
            filtered = torch.stack((v_safe / model.max_linear_velocity, w_safe / model.max_angular_velocity), dim=-1)
            filtered = filtered.reshape(action.shape)
            changed = (filtered - action).abs().amax(-1) > 1e-6  # float round trips aside
        else:
            scale = safe_speed_scale(ranges, v, w, base.control_period, keep, max_range, self.levels)
            scale = scale.reshape(action.shape[:-1])
            filtered = torch.stack((action[..., 0] * scale, action[..., 1]), dim=-1)
            changed = scale < 1.0
        self.interventions += int(changed.sum())
        self.steps += changed.numel()
        tensordict.set(self.action_key, filtered)
        return tensordict
