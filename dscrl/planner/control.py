"""Modules of the goal-conditioned control policy pi^l(o_t | g) (paper section 4-B).

Owns :func:`make_control_modules`: the actor (torchrl ``ProbabilisticActor`` with a ``TanhNormal``
bounded by the env's action spec) and the critic (``ValueOperator``), both reading the robot
observation and the goal relative to the robot (``"observation"``, ``"goal_obs"``), ready for
torchrl's ``ClipPPOLoss`` trained on the control reward (eq. 10) towards the objective (eq. 11-12).
Two options beyond the paper's inputs: the subgoal after the current one (``"next_goal_obs"``,
written by the plan-following transform) and a near-range LiDAR feature
(:class:`NearRangeLidar`). The reward and the training loop are not here.
"""

from __future__ import annotations

import torch
from tensordict.nn import NormalParamExtractor, TensorDictModule
from torch import nn
from torchrl.modules import MLP, ProbabilisticActor, TanhNormal, ValueOperator

__all__ = ["make_control_modules", "GoalConditionedMLP", "NearRangeLidar"]


class NearRangeLidar(nn.Module):
    """Appends ``1 - min(r, near_range) / near_range`` per LiDAR beam to the observation.

    The paper's observation normalises the ranges by the LiDAR's maximum range (3.5 m on the
    TurtleBot3), so the last centimetres before a contact move an input by ~0.003; this feature
    spans [0, 1] over the first ``near_range`` metres (1 at the sensor, 0 from ``near_range`` on).

    Args:
        lidar_slice: where the normalised ranges sit in the observation's last dimension.
        max_range: the range that normalised them (metres).
        near_range: the distance the feature covers (metres).
    """

    def __init__(self, lidar_slice: slice, max_range: float, near_range: float = 0.5):
        super().__init__()
        if not (max_range > 0 and near_range > 0):
            raise ValueError(f"max_range and near_range must be > 0 metres, got {max_range!r}, {near_range!r}")
        self.lidar_slice, self.max_range, self.near_range = lidar_slice, float(max_range), float(near_range)

    def extra_features(self, observation_dim: int) -> int:
        """How many features it appends to an observation of ``observation_dim``."""
        return len(range(observation_dim)[self.lidar_slice])

    def forward(self, observation: torch.Tensor) -> torch.Tensor:
        ranges = observation[..., self.lidar_slice] * self.max_range
        return torch.cat([observation, 1.0 - ranges.clamp(0.0, self.near_range) / self.near_range], dim=-1)


class GoalConditionedMLP(nn.Module):
    """``MLP(concat(features(observation), goal, ...))``: a goal-conditioned network (universal value function)."""

    def __init__(self, in_features: int, out_features: int, num_cells=(256, 256), activation=nn.Tanh,
                 output_module: nn.Module | None = None, features: nn.Module | None = None):
        super().__init__()
        self.mlp = MLP(in_features=in_features, out_features=out_features, num_cells=list(num_cells),
                       activation_class=activation)
        self.output_module = output_module if output_module is not None else nn.Identity()
        self.features = features if features is not None else nn.Identity()

    def forward(self, observation: torch.Tensor, *goals: torch.Tensor):
        return self.output_module(self.mlp(torch.cat([self.features(observation), *goals], dim=-1)))


def make_control_modules(observation_dim: int, action_spec, goal_key="goal_obs", observation_key="observation",
                         goal_dim: int = 2, num_cells=(256, 256), activation=nn.Tanh,
                         scale_lb: float = 1e-4, next_goal_key: str | None = None,
                         lidar: tuple[slice, float] | None = None, near_range: float = 0.0,
                         time_key: str | None = None):
    """Build the goal-conditioned actor and critic of the control policy (section 4-B).

    Args:
        observation_dim: size of the robot observation (e.g. 40 for TurtleBot, 74 for Doggo).
        action_spec: the env's bounded action spec (``env.action_spec``); its low/high bound the
            ``TanhNormal``.
        goal_key, observation_key: the tensordict keys read by both modules.
        goal_dim: size of the goal entry (2: relative (x, y) in the robot frame).
        num_cells, activation: hidden layers of both MLPs.
        next_goal_key: also read the subgoal after the current one (``"next_goal_obs"``, same
            size as the goal), so the policy can turn towards where it goes next; ``None``: the
            paper's current subgoal only.
        lidar, near_range: ``(slice, max_range)`` of the normalised LiDAR ranges in the
            observation (``env.lidar_block``); with ``near_range > 0`` both networks also see
            :class:`NearRangeLidar` of them.
        time_key: also read the share of the current subgoal's step budget already spent
            (``"subgoal_time"`` ``[..., 1]``, written by the plan-following transform). With a
            per-subgoal budget the elapsed time is part of the state (Pardo et al., "Time limits in
            reinforcement learning", 2018), and a deterministic policy held still by a safety
            filter sees the same input every step without it: it cannot learn to try something else.

    Returns:
        ``(actor, critic)``: a ``ProbabilisticActor`` writing ``"action"`` and ``"action_log_prob"``
        (plus ``"loc"``, ``"scale"``), and a ``ValueOperator`` writing ``"state_value"``.

    Example:
        >>> from torchrl.data import Bounded
        >>> from tensordict import TensorDict
        >>> actor, critic = make_control_modules(40, Bounded(-1.0, 1.0, shape=(2,)))
        >>> td = TensorDict({"observation": torch.zeros(3, 40), "goal_obs": torch.zeros(3, 2)}, [3])
        >>> actor(td)["action"].shape, critic(td)["state_value"].shape
        (torch.Size([3, 2]), torch.Size([3, 1]))
    """
    if int(observation_dim) != observation_dim or observation_dim < 1:
        raise ValueError(f"observation_dim must be a positive integer, got {observation_dim!r}")
    shape = getattr(action_spec, "shape", None)
    if shape is None or len(shape) < 1 or not hasattr(action_spec, "space") or not hasattr(action_spec.space, "low"):
        raise ValueError(f"action_spec must be a bounded torchrl spec (e.g. Bounded), got {action_spec!r}")
    action_dim = int(shape[-1])
    in_keys = [observation_key, goal_key] + ([next_goal_key] if next_goal_key else [])
    in_features = int(observation_dim) + int(goal_dim) * (len(in_keys) - 1)
    if time_key:
        in_keys, in_features = in_keys + [time_key], in_features + 1
    features = None
    if near_range:
        if lidar is None:
            raise ValueError("near_range needs lidar=(slice, max_range): where the observation's LiDAR ranges are")
        features = NearRangeLidar(lidar[0], lidar[1], near_range)
        in_features += features.extra_features(int(observation_dim))

    # one bound per action dimension: a batched env's spec repeats it per robot, and the minibatches
    # PPO draws are not the env's batch
    low, high = (bound.reshape(-1, action_dim) for bound in (action_spec.space.low, action_spec.space.high))
    if not (bool((low == low[:1]).all()) and bool((high == high[:1]).all())):
        raise ValueError("action_spec must bound every robot's action alike")
    policy_net = GoalConditionedMLP(in_features, 2 * action_dim, num_cells, activation,
                                    output_module=NormalParamExtractor(scale_lb=scale_lb), features=features)
    actor = ProbabilisticActor(
        module=TensorDictModule(policy_net, in_keys=in_keys, out_keys=["loc", "scale"]),
        spec=action_spec,
        in_keys=["loc", "scale"],
        distribution_class=TanhNormal,
        distribution_kwargs={"low": low[0], "high": high[0]},
        return_log_prob=True,
    )
    critic = ValueOperator(GoalConditionedMLP(in_features, 1, num_cells, activation, features=features), in_keys=in_keys)
    return actor, critic
