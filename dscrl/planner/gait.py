"""A trot gait prior for the Doggo and the goal-conditioned PPO policy that commands it.

The paper's Doggo control policy pi^l(o_t | g) (section 4-B, 74-D observation, 12-D joint
action) is trained with PPO from scratch. Learning a gait and navigation at once is what makes
that expensive; here the policy acts through a fixed central pattern generator (CPG), a trot,
whose direction of travel it sets at every step through a velocity command (and, optionally, a
residual on every joint):

* :class:`TrotGait` is a torchrl :class:`~torchrl.envs.Transform` that turns the policy's command
  ``u`` in ``[-1, 1]`` (3-D: forward, left, turn; 15-D with the residual) into the env's 12 joint
  commands. The trot's phase ``phi`` advances by ``2 pi f dt`` per control step (``f = 2 Hz``,
  ``dt`` the env's control period, 0.1 s: five steps a cycle); diagonal legs (fl + br, fr + bl)
  are half a cycle apart, ``phi_i = phi + pi d_i`` with ``d = (0, 1, 1, 0)``. The command mixes
  three stride patterns into one stride per leg, ``A = clip(u_0 F + u_1 L + u_2 R, -1, 1)`` with
  ``F = (1, -1, 1, -1)``, ``L = (-1, -1, 1, 1)``, ``R = (-1, -1, -1, -1)`` (legs fl, fr, bl, br), and::

      hip azimuth_i   = A_i sin(phi_i)   + epsilon r_i
      hip elevation_i = E cos(phi_i)     + epsilon r_{4+i}      (E = 0.5)
      ankle_i         = K sin(phi_i)     + epsilon r_{8+i}      (K = 1)

  clipped to ``[-1, 1]`` (``epsilon = 0``: no residual, by default). Open loop from rest,
  ``u = (1, 0, 0)`` walks forward at about 0.25-0.3 m/s, ``(0, 1, 0)`` left at 0.14 m/s, ``(0, 0, 1)``
  turns on the spot at about 0.87 rad/s counter-clockwise, ``u = 0`` treads in place; no robot falls under
  uniformly random commands (``python examples/train_doggo_controller.py --gait-table`` prints
  these figures). The phase is part of the state: the transform writes ``"gait_phase" = (sin phi,
  cos phi)`` into the observation and reads it back at the next step (it keeps no state of its
  own, so it works in batched and parallel envs); a reset starts it at 0.
* :class:`ObservationScaler` standardises the 74-D observation with per-entry statistics fitted
  once from a gait rollout (buffers: they travel with the weights).
* :class:`GoalSeekingPrior` is a fixed command that walks at the subgoal, turns towards it and
  steers away from what the LiDAR sees within 0.5 m (a potential field); :class:`ResidualOverPrior`
  makes the actor's mean that command plus a learned residual (a residual policy over the prior).
* :func:`make_gait_modules` builds the actor (a torchrl ``ProbabilisticActor``, ``TanhNormal`` on the
  command) and the critic (``ValueOperator``) reading ``"observation"``, the subgoal in the robot
  frame ``"goal_obs"`` and ``"gait_phase"``, for ``ClipPPOLoss`` + ``GAE`` on the control reward of
  eq. 10.

``docs/doggo_controller.md`` describes the design and the trained policy.
"""

from __future__ import annotations

import math

import torch
from tensordict import TensorDictBase
from tensordict.nn import NormalParamExtractor, TensorDictModule
from torch import nn
from torchrl.data import Bounded
from torchrl.envs import Transform
from torchrl.modules import ProbabilisticActor, TanhNormal, ValueOperator

from dscrl.planner.control import GoalConditionedMLP, NearRangeLidar

__all__ = ["TrotGait", "ObservationScaler", "GoalSeekingPrior", "ResidualOverPrior", "make_gait_modules",
           "VELOCITY_DIM", "LEG_PHASE_OFFSETS", "STRIDE_PATTERNS"]

#: The velocity command: forward, left, turn.
VELOCITY_DIM = 3
JOINTS = 12
#: Phase offsets of the legs (fl, fr, bl, br) in the trot, in half cycles: diagonal pairs together.
LEG_PHASE_OFFSETS = (0.0, 1.0, 1.0, 0.0)
#: Per-leg stride signs (fl, fr, bl, br) of the three command entries: forward, left, turn.
STRIDE_PATTERNS = ((1.0, -1.0, 1.0, -1.0), (-1.0, -1.0, 1.0, 1.0), (-1.0, -1.0, -1.0, -1.0))


def _check_finite(name: str, value: torch.Tensor) -> None:
    if not torch.isfinite(value).all():
        raise ValueError(f"{name} contains NaN or infinite values")


class TrotGait(Transform):
    """The trot CPG between the policy's velocity command and the Doggo's 12 joint commands (module docstring).

    Args:
        frequency: trot frequency (Hz).
        control_period: seconds per env step; default: the parent env's ``control_period``
            (0.1 s for ``DoggoEnv``), read at the first step.
        elevation: amplitude ``E`` of the hip elevation's lift (servo units, 1 = 0.3 rad).
        ankle: amplitude ``K`` of the ankle's swing (servo units, 1 = 0.2 rad).
        residual_scale: ``epsilon``, the weight of 12 residual joint commands appended to the
            command (0: none, the command is 3-D).
        phase_key: the observation entry ``(sin phi, cos phi)``.

    The outer env's action is the command (``Bounded(-1, 1)``, last dimension :attr:`command_dim`);
    the base env receives the joint commands. A command with NaN or infinite entries is refused
    before the base env steps, naming the problem.
    """

    def __init__(self, frequency: float = 2.0, control_period: float | None = None, elevation: float = 0.5,
                 ankle: float = 1.0, residual_scale: float = 0.0, phase_key: str = "gait_phase"):
        super().__init__(in_keys=[], out_keys=[phase_key], in_keys_inv=["action"], out_keys_inv=["action"])
        for name, value in (("frequency", frequency), ("elevation", elevation)):
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"{name} must be a positive finite number, got {value!r}")
        for name, value in (("ankle", ankle), ("residual_scale", residual_scale)):
            if not (math.isfinite(value) and value >= 0):
                raise ValueError(f"{name} must be a finite number >= 0, got {value!r}")
        if control_period is not None and not (math.isfinite(control_period) and control_period > 0):
            raise ValueError(f"control_period must be a positive number of seconds, got {control_period!r}")
        self.frequency, self.elevation, self.ankle = float(frequency), float(elevation), float(ankle)
        self.residual_scale = float(residual_scale)
        self._control_period = None if control_period is None else float(control_period)
        self.phase_key = phase_key
        self.register_buffer("leg_offsets", torch.tensor(LEG_PHASE_OFFSETS) * math.pi)
        self.register_buffer("patterns", torch.tensor(STRIDE_PATTERNS))

    @property
    def command_dim(self) -> int:
        """Size of the command: 3 (forward, left, turn), plus 12 residuals when ``residual_scale > 0``."""
        return VELOCITY_DIM + (JOINTS if self.residual_scale > 0 else 0)

    # ------------------------------------------------------------------ the pattern
    @property
    def control_period(self) -> float:
        if self._control_period is None:
            parent = self.parent
            period = getattr(getattr(parent, "base_env", None), "control_period", None) if parent is not None else None
            self._control_period = float(period) if period is not None else 0.1
        return self._control_period

    @property
    def phase_step(self) -> float:
        """Radians the phase advances per control step."""
        return 2.0 * math.pi * self.frequency * self.control_period

    def joint_commands(self, command: torch.Tensor, phase: torch.Tensor) -> torch.Tensor:
        """Joint commands ``[..., 12]`` (4 hip azimuths, 4 hip elevations, 4 ankles) from ``command
        [..., command_dim]`` and ``phase [..., 2]`` = (sin phi, cos phi)."""
        if command.shape[-1] != self.command_dim:
            raise ValueError(f"the gait command must have {self.command_dim} entries (forward, left, turn"
                             f"{', 12 residuals' if self.residual_scale > 0 else ''}), got shape {tuple(command.shape)}")
        _check_finite("the gait command (action)", command)
        command = command.clamp(-1.0, 1.0)
        angle = torch.atan2(phase[..., :1], phase[..., 1:2]) + self.leg_offsets.to(command)
        sin, cos = torch.sin(angle), torch.cos(angle)
        stride = (command[..., :VELOCITY_DIM] @ self.patterns.to(command)).clamp(-1.0, 1.0)
        joints = torch.cat([stride * sin, self.elevation * cos, self.ankle * sin], dim=-1)
        if self.residual_scale > 0:
            joints = joints + self.residual_scale * command[..., VELOCITY_DIM:]
        return joints.clamp(-1.0, 1.0)

    def _advance(self, phase: torch.Tensor) -> torch.Tensor:
        angle = torch.atan2(phase[..., :1], phase[..., 1:2]) + self.phase_step
        return torch.cat([torch.sin(angle), torch.cos(angle)], dim=-1)

    # ------------------------------------------------------------------ torchrl hooks
    def _inv_call(self, tensordict: TensorDictBase) -> TensorDictBase:
        command = tensordict.get("action")
        phase = tensordict.get(self.phase_key, None)
        if phase is None:
            raise KeyError(f"TrotGait needs the phase {self.phase_key!r} in the step input (written at reset)")
        tensordict.set("action", self.joint_commands(command, phase.to(command)))
        return tensordict

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        next_tensordict.set(self.phase_key, self._advance(tensordict.get(self.phase_key)))
        return next_tensordict

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        shape = (*tensordict_reset.batch_size, 2)
        start = torch.zeros(shape, device=tensordict_reset.device)
        start[..., 1] = 1.0  # phi = 0
        previous = None if tensordict is None else tensordict.get(self.phase_key, None)
        reset = None if tensordict is None else tensordict.get("_reset", None)
        if previous is not None and reset is not None:  # a partial reset: the others keep their phase
            reset = reset.reshape(*tensordict_reset.batch_size, -1).any(-1, keepdim=True)
            start = torch.where(reset, start, previous.to(start))
        tensordict_reset.set(self.phase_key, start)
        return tensordict_reset

    def transform_observation_spec(self, observation_spec):
        observation_spec[self.phase_key] = Bounded(-1.0, 1.0, shape=(*observation_spec.shape, 2),
                                                   dtype=torch.float32, device=observation_spec.device)
        return observation_spec

    def transform_action_spec(self, action_spec):
        return Bounded(-1.0, 1.0, shape=(*action_spec.shape[:-1], self.command_dim), dtype=action_spec.dtype,
                       device=action_spec.device)

    def transform_input_spec(self, input_spec):
        input_spec = input_spec.clone()
        action = input_spec["full_action_spec", "action"]
        input_spec["full_action_spec", "action"] = self.transform_action_spec(action)
        return input_spec


class ObservationScaler(nn.Module):
    """``(observation - loc) / scale`` per entry, the statistics kept as buffers (``fit`` sets them).

    Entries that do not vary (``std`` below ``min_scale``) are only centred.
    """

    def __init__(self, dim: int, min_scale: float = 1e-2):
        super().__init__()
        self.min_scale = float(min_scale)
        self.register_buffer("loc", torch.zeros(dim))
        self.register_buffer("scale", torch.ones(dim))

    @torch.no_grad()
    def fit(self, observations: torch.Tensor) -> "ObservationScaler":
        flat = observations.reshape(-1, self.loc.shape[0]).double()
        _check_finite("observations to fit the scaler on", flat)
        self.loc.copy_(flat.mean(0))
        self.scale.copy_(flat.std(0).clamp(min=self.min_scale))
        return self

    def forward(self, observation: torch.Tensor) -> torch.Tensor:
        return (observation - self.loc) / self.scale


class _Features(nn.Module):
    """The scaled observation, plus :class:`NearRangeLidar`'s proximity feature when one is given."""

    def __init__(self, scaler: ObservationScaler, near: NearRangeLidar | None):
        super().__init__()
        self.scaler, self.near = scaler, near

    def forward(self, observation: torch.Tensor) -> torch.Tensor:
        scaled = self.scaler(observation)
        if self.near is None:
            return scaled
        return torch.cat([scaled, self.near(observation)[..., observation.shape[-1]:]], dim=-1)


class GoalSeekingPrior(nn.Module):
    """The velocity command that walks at the goal and away from what the LiDAR sees close by.

    From the goal in the robot frame ``g`` and the LiDAR ranges ``r_k`` (beam ``k`` at angle
    ``2 pi k / B`` in the robot frame, unit vector ``e_k``): the translation is ``v = g / |g| -
    repulsion * sum_k max(0, 1 / r_k - 1 / repulsion_range) e_k`` (a potential field), scaled to norm
    at most 1, as (forward, left); the turn is ``clip(turn_gain * atan2(g_y, g_x), -1, 1)``.

    Args:
        turn_gain: turn command per radian of goal bearing (0: never turns).
        repulsion, repulsion_range: weight and range (metres) of the obstacle term (0: off).
        lidar: ``(slice, max_range)`` of the normalised LiDAR ranges in the observation.
    """

    def __init__(self, turn_gain: float = 0.0, repulsion: float = 0.0, repulsion_range: float = 0.45,
                 lidar: tuple[slice, float] | None = None):
        super().__init__()
        if repulsion and lidar is None:
            raise ValueError("repulsion needs lidar=(slice, max_range): where the observation's LiDAR ranges are")
        if not (repulsion >= 0 and repulsion_range > 0):
            raise ValueError(f"need repulsion >= 0 and repulsion_range > 0 metres, got {repulsion!r}, {repulsion_range!r}")
        self.turn_gain, self.repulsion, self.repulsion_range = float(turn_gain), float(repulsion), float(repulsion_range)
        self.lidar = lidar
        if lidar is not None:
            beams = len(range(lidar[0].stop)[lidar[0]])
            angles = 2.0 * math.pi * torch.arange(beams) / beams
            self.register_buffer("beams", torch.stack([torch.cos(angles), torch.sin(angles)], -1))

    def forward(self, goal: torch.Tensor, observation: torch.Tensor | None = None) -> torch.Tensor:
        move = goal / torch.linalg.vector_norm(goal, dim=-1, keepdim=True).clamp(min=1e-6)
        if self.repulsion and observation is not None:
            ranges = observation[..., self.lidar[0]] * self.lidar[1]
            push = (1.0 / ranges.clamp(min=0.05) - 1.0 / self.repulsion_range).clamp(min=0.0)
            move = move - self.repulsion * (push.unsqueeze(-1) * self.beams.to(push)).sum(-2)
            move = move / torch.linalg.vector_norm(move, dim=-1, keepdim=True).clamp(min=1.0)
        turn = (self.turn_gain * torch.atan2(goal[..., 1:2], goal[..., 0:1])).clamp(-1.0, 1.0)
        return torch.cat([move, turn], dim=-1)


class ResidualOverPrior(nn.Module):
    """``loc = atanh(0.95 prior(goal)) + net_loc``, ``scale = net_scale``: the policy's mean starts at
    the goal-seeking command (``TanhNormal`` maps ``loc`` back through tanh) and the network learns
    what to add to it; the residual's output layer starts at a tenth of its default weights."""

    def __init__(self, net: nn.Module, prior: GoalSeekingPrior, command_dim: int, goal_index: int = 1,
                 observation_index: int = 0):
        super().__init__()
        self.net, self.prior, self.command_dim = net, prior, int(command_dim)
        self.goal_index, self.observation_index = int(goal_index), int(observation_index)
        last = self._output_layer()
        with torch.no_grad():
            last.weight.mul_(0.1)
            last.bias.zero_()

    def _output_layer(self) -> nn.Linear:
        """The residual network's last linear layer (its outputs: the loc residual, then the scale)."""
        return [m for m in self.net.modules() if isinstance(m, nn.Linear)][-1]

    @torch.no_grad()
    def zero_residual(self) -> None:
        """Sets the residual's mean output to 0 (its scale is kept): the policy's deterministic
        action is then the prior's command, e.g. to measure what the learned residual adds."""
        last = self._output_layer()
        last.weight[: self.command_dim].zero_()
        last.bias[: self.command_dim].zero_()

    def forward(self, *inputs: torch.Tensor):
        loc, scale = self.net(*inputs)
        prior = self.prior(inputs[self.goal_index], inputs[self.observation_index])
        base = torch.atanh(0.95 * prior)
        if self.command_dim > base.shape[-1]:  # residual joint commands: no prior
            base = torch.cat([base, torch.zeros(*base.shape[:-1], self.command_dim - base.shape[-1]).to(base)], -1)
        return base + loc, scale


def make_gait_modules(observation_dim: int = 74, command_dim: int = VELOCITY_DIM, num_cells=(256, 256),
                      lidar: tuple[slice, float] | None = None, near_range: float = 0.5,
                      goal_prior: bool = True, prior_turn_gain: float = 0.5, prior_repulsion: float = 0.2,
                      prior_repulsion_range: float = 0.5, initial_scale: float = 0.5, goal_key: str = "goal_obs",
                      phase_key: str = "gait_phase",
                      observation_key: str = "observation", scale_lb: float = 1e-4):
    """Actor and critic of the Doggo's goal-conditioned control policy over :class:`TrotGait`.

    Args:
        observation_dim: size of ``"observation"`` (74 for the Doggo).
        command_dim: size of the command (``TrotGait.command_dim``: 3, or 15 with the residual).
        num_cells: hidden layers of both MLPs (tanh).
        lidar, near_range: ``(slice, max_range)`` of the LiDAR in the observation
            (``DoggoEnv.lidar_block``) and the range of :class:`NearRangeLidar`'s feature (0: off).
        goal_prior, prior_turn_gain, prior_repulsion, prior_repulsion_range: the actor's mean is
            :class:`GoalSeekingPrior`'s command (with these gains; the repulsion needs ``lidar``) plus
            the network's residual (:class:`ResidualOverPrior`); off: the network alone.
        initial_scale: the ``TanhNormal``'s scale (before tanh) when the network outputs 0.
        goal_key, phase_key, observation_key: the inputs read by both networks.

    Returns:
        ``(actor, critic, scaler)``: a ``ProbabilisticActor`` writing ``"action"`` (the gait
        command, ``TanhNormal`` in ``[-1, 1]``) and ``"action_log_prob"``, a ``ValueOperator``
        writing ``"state_value"``, and the :class:`ObservationScaler` both share (call ``fit``).

    Example:
        >>> from tensordict import TensorDict
        >>> actor, critic, _ = make_gait_modules()
        >>> td = TensorDict({"observation": torch.zeros(3, 74), "goal_obs": torch.zeros(3, 2),
        ...                  "gait_phase": torch.zeros(3, 2)}, [3])
        >>> actor(td)["action"].shape, critic(td)["state_value"].shape
        (torch.Size([3, 3]), torch.Size([3, 1]))
    """
    for name, value in (("observation_dim", observation_dim), ("command_dim", command_dim)):
        if int(value) != value or value < 1:
            raise ValueError(f"{name} must be a positive integer, got {value!r}")
    command_dim = int(command_dim)
    scaler = ObservationScaler(int(observation_dim))
    near = None
    if near_range:
        if lidar is None:
            raise ValueError("near_range needs lidar=(slice, max_range): where the observation's LiDAR ranges are")
        near = NearRangeLidar(lidar[0], lidar[1], near_range)
    extra = near.extra_features(int(observation_dim)) if near is not None else 0
    in_keys = [observation_key, goal_key, phase_key]
    in_features = int(observation_dim) + extra + 2 + 2
    if not initial_scale > 0:
        raise ValueError(f"initial_scale must be > 0, got {initial_scale!r}")
    extractor = NormalParamExtractor(scale_mapping=f"biased_softplus_{float(initial_scale)}", scale_lb=scale_lb)
    policy = GoalConditionedMLP(in_features, 2 * command_dim, num_cells, nn.Tanh, output_module=extractor,
                                features=_Features(scaler, near))
    if goal_prior:
        prior = GoalSeekingPrior(prior_turn_gain, prior_repulsion if lidar is not None else 0.0, prior_repulsion_range,
                                 lidar)
        policy = ResidualOverPrior(policy, prior, command_dim)
    spec = Bounded(-1.0, 1.0, shape=(command_dim,), dtype=torch.float32)
    actor = ProbabilisticActor(
        module=TensorDictModule(policy, in_keys=in_keys, out_keys=["loc", "scale"]),
        spec=spec, in_keys=["loc", "scale"], distribution_class=TanhNormal,
        distribution_kwargs={"low": spec.space.low, "high": spec.space.high}, return_log_prob=True,
    )
    value = GoalConditionedMLP(in_features, 1, num_cells, nn.Tanh, features=_Features(scaler, near))
    critic = ValueOperator(value, in_keys=in_keys)
    return actor, critic, scaler
