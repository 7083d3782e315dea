"""Plan-then-follow data collection (paper section 4-C).

The planning policy turns each new (map, start) into a path of subgoals; the goal-conditioned
control policy follows it in a batched env. This module owns that loop and nothing else:

* :class:`PlanFollowTransform` is a torchrl :class:`~torchrl.envs.Transform`. At every (partial)
  reset it asks the planner for a plan on the robots' new maps and starts, feeds the current
  subgoal to the env as its ``"goal"`` (and the one after it, ``"next_goal_obs"``, in the robot
  frame), advances to the next subgoal on ``"goal_reached"``, ends an episode when the last
  subgoal is reached (terminated), when a subgoal's step budget runs out (truncated) or on a
  collision, and writes one plan-level record per finished episode **into the step's
  tensordict**: a fixed-size per-robot slot ``"plan_record"`` whose ``"ended"`` flag marks the
  robots whose episode ended at that step. The records travel with the data, so the transform
  works inside the workers of torchrl's ``SerialEnv`` / ``ParallelEnv`` / ``MultiSyncCollector``
  / ``RayCollector`` and over a ``SerialEnv`` / ``ParallelEnv`` alike.
* :class:`RobotFrame` is the small worker-side transform that writes each robot's true heading
  (and, on request, its clearance margin) from the robot env's public methods, so a
  :class:`PlanFollowTransform` placed over a batched env of several workers can still put
  subgoals in each robot's frame.
* :func:`step_records` reads the finished episodes out of a collected batch and attaches their
  maps from a map pool given at construction (never from the env object).
* :class:`PlanFollowCollector` runs the transformed env under torchrl's
  :class:`~torchrl.collectors.Collector` and yields, per batch, the control transitions (what PPO
  trains on) and the plan-level records of the episodes that ended in the batch (what the planner
  losses train on). :func:`dscrl.collectors.make_plan_follow_collector` builds the same interface
  over torchrl's ``MultiSyncCollector`` or ``RayCollector``.

Samples are counted as env transitions, the paper's unit.

The plan-level reward is r_h = -(control steps to reach g_T) (eq. 4). An episode that fails
(collision or a stuck subgoal) gets ``-(steps + budget * subgoals_left)``: the steps it would have
needed had every remaining subgoal used its whole budget, so failure always scores below any
success and an earlier failure scores lower than a later one.
"""

from __future__ import annotations

from contextlib import nullcontext
from typing import Callable

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.collectors import Collector
from torchrl.data import Bounded, Composite, Unbounded
from torchrl.envs import Compose, EnvBase, ExcludeTransform, Transform, TransformedEnv
from torchrl.envs.utils import ExplorationType, set_exploration_type

from dscrl.envs.common import goal_in_robot_frame

MAP_KEYS = (("map", "mask"), ("map", "sdf"), ("map", "extent"))
RECORD = "plan_record"
# the entries of a record slot besides the plan tensors: name -> dtype
_RECORD_SCALARS = {
    "ended": torch.bool, "plan_log_prob": torch.float32, "robustness": torch.float32,
    "plan_sampled": torch.bool, "map_index": torch.int64, "env_index": torch.int64,
    "reward_h": torch.float32, "success": torch.bool, "collision": torch.bool, "steps": torch.int64,
    "subgoals_reached": torch.int64, "has_pretanh": torch.bool,
}


def encode_pool_maps(planner, masks: torch.Tensor, chunk: int = 64) -> torch.Tensor:
    """The frozen encoder's embedding of each of ``masks [M, H, W]``, ``[M, N, C]``, in chunks."""
    out = []
    with torch.no_grad():
        for part in masks.split(chunk):
            embedding = planner.encode_maps(part)
            # encode_maps returns one row when every mask of the chunk is the same map
            out.append(embedding.expand(part.shape[0], *embedding.shape[1:]))
    return torch.cat(out)


def _reset_rows(tensordict: TensorDictBase | None, batch_size: int, device) -> torch.Tensor:
    """Indices (into the flattened batch) of the robots a (partial) reset touches."""
    reset = None if tensordict is None else tensordict.get("_reset", None)
    if reset is None:
        return torch.arange(batch_size, device=device)
    return reset.reshape(batch_size, -1).any(-1).nonzero().squeeze(-1)


def _flat(tensordict: TensorDictBase, key) -> torch.Tensor:
    """Entry ``key`` with the batch dims flattened into one: ``[B, *feature]``."""
    value = tensordict.get(key)
    return value.reshape(-1, *value.shape[tensordict.batch_dims:])


def _set_flat(tensordict: TensorDictBase, key, value: torch.Tensor) -> None:
    """Set ``value [B, *feature]`` under ``key`` in the tensordict's own batch shape."""
    tensordict.set(key, value.reshape(*tensordict.batch_size, *value.shape[1:]).to(tensordict.device))


def _map_tensors(map_pool, device=None) -> dict:
    """``{"mask", "sdf", "extent"}`` tensors of a ``MapPool``-like object (mask [M, H, W] ...)."""
    for name in ("mask", "sdf", "extent"):
        if not hasattr(map_pool, name):
            raise TypeError(f"map_pool must have mask [M, H, W], sdf [M, H, W] and extent [M, 4] "
                            f"(a dscrl.maps.MapPool); {type(map_pool).__name__} has no {name!r}")
    return {"mask": torch.as_tensor(map_pool.mask, device=device),
            "sdf": torch.as_tensor(map_pool.sdf, device=device, dtype=torch.float32),
            "extent": torch.as_tensor(map_pool.extent, device=device).float()}


class PlanSource(torch.nn.Module):
    """The planner a :class:`PlanFollowTransform` plans with and its deployed-plans switch.

    The switch is a buffer (``deployed``, a bool scalar), so the planner's weights and the switch
    travel together with torchrl's weight synchronisation when a :class:`PlanFollowPolicy` holds
    this module: a worker process plans with the learner's current planner.
    """

    def __init__(self, planner, deployed: bool = False):
        super().__init__()
        self.planner = planner  # a module registers as a submodule; a plain callable stays an attribute
        self.register_buffer("deployed", torch.tensor(bool(deployed)))

    def forward(self, planner_input: TensorDictBase) -> TensorDictBase:
        mode = set_exploration_type(ExplorationType.DETERMINISTIC) if bool(self.deployed) else nullcontext()
        with torch.no_grad(), mode:
            return self.planner(planner_input)


class RobotFrame(Transform):
    """Writes each robot's true heading ``"heading"`` (rad) from the robot env's public
    ``relative_goal``; with ``margin=True`` also ``"margin"``, its clearance beyond its radius
    (``clearance(position) - robot_radius``, metres; TurtleBotEnv has both).

    Put it on the robot env itself (inside each worker): a :class:`PlanFollowTransform` over a
    ``SerialEnv`` / ``ParallelEnv`` of such envs reads these entries instead of calling the env.
    """

    def __init__(self, margin: bool = False):
        super().__init__(in_keys=[], out_keys=["heading", "margin"] if margin else ["heading"])
        self.margin = bool(margin)

    def transform_observation_spec(self, observation_spec):
        for key in self.out_keys:
            observation_spec[key] = Unbounded(shape=observation_spec.shape, dtype=torch.float32,
                                              device=observation_spec.device)
        return observation_spec

    def _call(self, tensordict: TensorDictBase) -> TensorDictBase:
        base = self.parent.base_env
        position = tensordict.get("position")
        ahead = base.relative_goal(position + torch.tensor([1.0, 0.0], device=position.device))  # (cos, -sin)
        tensordict.set("heading", torch.atan2(-ahead[..., 1], ahead[..., 0]).to(torch.float32))
        if self.margin:
            if not callable(getattr(base, "clearance", None)) or not hasattr(base, "robot_radius"):
                raise TypeError(f"RobotFrame(margin=True) needs a robot env with clearance(position) and "
                                f"robot_radius (TurtleBotEnv has them), got {type(base).__name__}")
            tensordict.set("margin", (base.clearance(position) - base.robot_radius).to(torch.float32))
        return tensordict

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        return self._call(tensordict_reset)


class RandomSubgoals(torch.nn.Module):
    """Random goals for the control policy: a random walk of subgoals through free space.

    Each step draws ``candidates`` deviations ``tanh(u) * delta_g`` (``u ~ N(0, 1)`` per
    coordinate: the shape of the planning policy's eq. 6 before any training) and keeps the first
    whose subgoal has at least ``clearance`` metres to the nearest obstacle on the robot's map (the
    one farthest from obstacles when none has). With ``segment_checks = n > 1`` the clearance is
    asked of ``n`` evenly spaced points of the segment from the previous subgoal (its end included),
    as a planner's plans keep clearance along each segment, not only at its ends. It writes a planning policy's keys, so
    :class:`PlanFollowTransform` feeds these subgoals exactly as it feeds a plan: this is the
    paper's "control policy trained on random goals", with goals at the spacing a planner uses.
    """

    def __init__(self, horizon: int, delta_g: float = 0.2, clearance: float = 0.15, candidates: int = 8,
                 generator: torch.Generator | None = None, segment_checks: int = 1):
        super().__init__()
        if horizon < 1 or delta_g <= 0 or candidates < 1 or segment_checks < 1:
            raise ValueError(f"need horizon >= 1, delta_g > 0, candidates >= 1 and segment_checks >= 1, got "
                             f"horizon={horizon}, delta_g={delta_g}, candidates={candidates}, "
                             f"segment_checks={segment_checks}")
        self.horizon, self.delta_g, self.clearance = int(horizon), float(delta_g), float(clearance)
        self.candidates, self.generator, self.segment_checks = int(candidates), generator, int(segment_checks)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        from dscrl.maps import SignedDistanceField

        x0 = tensordict.get("x0")
        sdf = SignedDistanceField.from_field(tensordict.get(("map", "sdf")), tensordict.get(("map", "extent")))
        batch = x0.shape[0]
        rows = torch.arange(batch)
        plan = [x0]
        # the segment's inner points, as fractions of the step (its end is the candidate itself)
        inner = (torch.arange(1, self.segment_checks, dtype=x0.dtype, device=x0.device) / self.segment_checks)
        for _ in range(self.horizon):
            noise = torch.randn(batch, self.candidates, 2, generator=self.generator).to(x0)
            step = torch.tanh(noise) * self.delta_g
            candidates = plan[-1].unsqueeze(1) + step
            # every checked point of every candidate in one look-up: [B, C, checks, 2]
            points = torch.cat([candidates.unsqueeze(2),
                                plan[-1][:, None, None] + step.unsqueeze(2) * inner.view(1, 1, -1, 1)], 2)
            clearance = sdf(points.reshape(batch, -1, 2)).view(batch, self.candidates, -1).amin(-1)
            free = clearance >= self.clearance
            # first free candidate, else the one with the most clearance
            pick = torch.where(free.any(1), free.float().argmax(1), clearance.argmax(1))
            plan.append(candidates[rows, pick])
        plan = torch.stack(plan, 1)
        tensordict.set("plan", plan)
        tensordict.set("plan_noise", torch.zeros(batch, self.horizon, 2).to(x0))
        tensordict.set("plan_log_prob", torch.zeros(batch).to(x0))
        return tensordict


class PlanFollowTransform(Transform):
    """Feeds a planner's subgoals to a goal-conditioned env and records each plan's outcome.

    Args:
        planner: a :class:`~dscrl.planner.PlanningPolicy` (or any TensorDict module reading
            ``("map", "mask")``, ``("map", "extent")`` and ``"x0"`` and writing ``"plan"``,
            ``"plan_noise"`` and ``"plan_log_prob"``), or a :class:`PlanSource` holding one. Its
            weights are read, never changed.
        subgoal_budget: control steps allowed per subgoal before the episode counts as stuck.
        robustness_fn: optional ``(plan [R, T+1, 2], sdf_field [R, H, W], extent [R, 4]) -> [R]``,
            the exact robustness phi(tau) written to each record (``dscrl.tasks.Task`` gives one).
        record: keep plan-level records (turn off when only control transitions are wanted).
        collision_penalty: subtracted from the control reward of a step that ends in a collision
            (default 0: eq. 10 alone). Eq. 10 rewards progress only, so a collision costs the
            controller just the progress it forgoes; a penalty teaches it to keep clear of
            obstacles near which the plan passes.
        stuck_penalty: the same for a step that spends a subgoal's budget (default 0). With a
            collision penalty alone, stalling near an obstacle until the budget runs out costs less
            than trying to pass it; this makes both failures cost alike.
        step_penalty: charged on every step (default 0). r_h = -(steps to reach g_T) is the
            return of -1 per step; eq. 10 pays only progress, so reaching a subgoal sooner earns
            the controller almost nothing (the discount alone), while a collision penalty makes
            caution pay. This pays the controller for time, in the planner's own unit.
        proximity_penalty, proximity_range: with ``proximity_penalty > 0``, every step is charged
            ``proximity_penalty * max(0, 1 - margin / proximity_range)``, ``margin`` the robot's
            distance beyond its radius to the nearest obstacle (the base env's ``clearance``,
            exact from the map's SDF; a training signal, not an observation). A collision is
            charged once, when it is too late; this is charged on the way in, so the controller
            learns to keep a margin where the plan leaves room (default 0: off; 0.05 m band).
        deployed_plans: plan with the planner's deterministic (deployed) mode instead of the
            exploration mode in force (a collector samples). Settable between batches
            (``transform.deployed_plans = True``); each record says which it got
            (``"plan_sampled"``), since only sampled plans carry a policy-gradient signal.
        map_pool: the maps the robots are on (a ``dscrl.maps.MapPool``: ``mask``, ``sdf``,
            ``extent``), looked up by the tensordict's ``"map_index"`` when the env does not write
            the ``("map", ...)`` entries. Picklable, so it travels to worker processes. Default:
            the ``("map", ...)`` entries of the tensordict, else (a single in-process robot env
            only) that env's ``map_pool``.
        horizon: subgoals per plan T (default: ``planner.horizon``); it sizes the record slot.

    Where it reads the robot's state: ``"heading"`` from the tensordict when present (a
    :class:`RobotFrame` inside each worker writes it), else the wrapped robot env's public
    ``relative_goal`` (a single robot env). ``"margin"`` (for ``proximity_penalty``) likewise,
    else the env's ``clearance`` and ``robot_radius``.

    Records: every step's output carries ``("plan_record", key)`` for every robot; the rows whose
    ``("plan_record", "ended")`` is set are the episodes that ended at that step, with ``x0``,
    ``plan``, ``plan_noise``, ``plan_pretanh`` (zeros unless ``has_pretanh``), ``plan_log_prob``,
    ``robustness``, ``plan_sampled``, ``map_index``, ``env_index`` (the robot's row in the
    flattened batch of this transform), ``reward_h`` (eq. 4), ``success``, ``collision``,
    ``steps`` and ``subgoals_reached``. :func:`step_records` turns a batch of such steps into one
    record per ended episode. In a loop of your own, :meth:`pop_records` returns the records of the
    steps since its last call.

    The base env must expose the keys of ``docs/architecture.md`` and should be built with
    ``terminate_on_goal=False``: reaching a subgoal is not the end of a plan.
    """

    def __init__(
        self,
        planner: Callable[[TensorDictBase], TensorDictBase],
        subgoal_budget: int = 40,
        robustness_fn: Callable | None = None,
        record: bool = True,
        collision_penalty: float = 0.0,
        deployed_plans: bool = False,
        stuck_penalty: float = 0.0,
        proximity_penalty: float = 0.0,
        proximity_range: float = 0.05,
        step_penalty: float = 0.0,
        map_pool=None,
        horizon: int | None = None,
    ):
        super().__init__(in_keys=[], out_keys=["subgoal_index"])
        if subgoal_budget < 1:
            raise ValueError(f"subgoal_budget must be a positive number of steps, got {subgoal_budget}")
        if not collision_penalty >= 0:
            raise ValueError(f"collision_penalty must be >= 0, got {collision_penalty!r}")
        if not stuck_penalty >= 0:
            raise ValueError(f"stuck_penalty must be >= 0, got {stuck_penalty!r}")
        if not step_penalty >= 0:
            raise ValueError(f"step_penalty must be >= 0, got {step_penalty!r}")
        if not proximity_penalty >= 0 or not proximity_range > 0:
            raise ValueError(f"need proximity_penalty >= 0 and proximity_range > 0 metres, got "
                             f"{proximity_penalty!r} and {proximity_range!r}")
        source = planner if isinstance(planner, PlanSource) else PlanSource(planner, deployed_plans)
        horizon = horizon if horizon is not None else getattr(source.planner, "horizon", None)
        if horizon is not None and (int(horizon) != horizon or horizon < 1):
            raise ValueError(f"horizon must be a positive number of subgoals T, got {horizon!r}")
        if map_pool is not None:
            _map_tensors(map_pool)  # checked now, before any state
        self.collision_penalty = float(collision_penalty)
        self.stuck_penalty = float(stuck_penalty)
        self.step_penalty = float(step_penalty)
        self.proximity_penalty, self.proximity_range = float(proximity_penalty), float(proximity_range)
        self.source = source
        if isinstance(planner, PlanSource) and deployed_plans:
            self.deployed_plans = True
        # sizes the record slot; unknown (a planner without a horizon attribute), it is read off the
        # first plan and the env's specs are rebuilt (a collector needs it before: see require_horizon)
        self.horizon = None if horizon is None else int(horizon)
        self.subgoal_budget = int(subgoal_budget)
        self.robustness_fn = robustness_fn
        self.record = record
        self.map_pool = map_pool
        self._maps_cache: dict | None = None
        self._pending: list[TensorDict] = []
        self.keep_pending = True  # pop_records' copy; a collector reads the batches instead and turns it off
        self._state: TensorDict | None = None
        self._embedding_cache: dict | None = None

    @property
    def planner(self):
        return self.source.planner

    @property
    def deployed_plans(self) -> bool:
        return bool(self.source.deployed)

    @deployed_plans.setter
    def deployed_plans(self, value: bool) -> None:
        self.source.deployed.fill_(bool(value))

    # ------------------------------------------------------------------ specs
    def transform_observation_spec(self, observation_spec):
        shape, device = observation_spec.shape, observation_spec.device
        observation_spec["subgoal_index"] = Unbounded(shape=shape, dtype=torch.int64, device=device)
        observation_spec["next_goal_obs"] = observation_spec["goal_obs"].clone()
        observation_spec["subgoal_time"] = Bounded(low=0.0, high=1.0, shape=(*shape, 1),
                                                   dtype=torch.float32, device=device)
        if self.record and self.horizon is not None:
            horizon = self.horizon
            entries = {name: Unbounded(shape=shape, dtype=dtype, device=device) for name, dtype in _RECORD_SCALARS.items()}
            entries["x0"] = Unbounded(shape=(*shape, 2), dtype=torch.float32, device=device)
            entries["plan"] = Unbounded(shape=(*shape, horizon + 1, 2), dtype=torch.float32, device=device)
            for name in ("plan_noise", "plan_pretanh"):
                entries[name] = Unbounded(shape=(*shape, horizon, 2), dtype=torch.float32, device=device)
            observation_spec[RECORD] = Composite(entries, shape=shape, device=device)
        return observation_spec

    # ------------------------------------------------------------ env hooks
    def _pool(self):
        """The map pool's tensors (the one given at construction, else a single robot env's)."""
        if self._maps_cache is None:
            pool = self.map_pool
            if pool is None:
                pool = getattr(self.parent.base_env, "map_pool", None) if self.parent is not None else None
                if pool is None or not hasattr(pool, "mask"):
                    raise ValueError(
                        "PlanFollowTransform needs the robots' maps: the env writes no ('map', ...) entries, so pass "
                        f"map_pool= (the env's MapPool); the wrapped env {type(self.parent.base_env).__name__} has none "
                        "it can use (a SerialEnv/ParallelEnv holds one per worker)")
            self._maps_cache = _map_tensors(pool)
        return self._maps_cache

    def _maps(self, tensordict: TensorDictBase, rows: torch.Tensor) -> dict:
        """The ``("map", ...)`` entries of robots ``rows``: from the tensordict when the env writes
        them, else from the map pool by ``"map_index"``."""
        if ("map", "mask") in tensordict.keys(True):
            return {key: _flat(tensordict, key)[rows] for key in MAP_KEYS}
        pool = self._pool()
        index = _flat(tensordict, "map_index")[rows].to(pool["mask"].device)
        return {("map", "mask"): pool["mask"][index], ("map", "sdf"): pool["sdf"][index],
                ("map", "extent"): pool["extent"][index]}

    def _embedding(self, tensordict: TensorDictBase, rows: torch.Tensor):
        """The frozen encoder's map embeddings of robots ``rows``, computed once per map of the
        pool and cached (None when the encoder is trainable or the maps come in the tensordict)."""
        encoder = getattr(self.planner, "encoder", None)
        if encoder is None or not getattr(encoder, "frozen", False) or ("map", "mask") in tensordict.keys(True):
            return None
        pool = self._pool()
        index = _flat(tensordict, "map_index")[rows].cpu()
        if self._embedding_cache is None:
            self._embedding_cache = {}
        missing = sorted({int(i) for i in index.tolist()} - self._embedding_cache.keys())
        for chunk in torch.tensor(missing, dtype=torch.int64).split(64):
            self._embedding_cache.update(zip(chunk.tolist(), encode_pool_maps(self.planner, pool["mask"][chunk])))
        return torch.stack([self._embedding_cache[int(i)] for i in index.tolist()])

    def _plan(self, tensordict_reset: TensorDictBase, rows: torch.Tensor) -> tuple[TensorDictBase, dict]:
        maps = self._maps(tensordict_reset, rows)
        planner_input = TensorDict(
            {**maps, "x0": _flat(tensordict_reset, "position")[rows]}, batch_size=[rows.numel()]
        )
        embedding = self._embedding(tensordict_reset, rows)
        if embedding is not None:
            planner_input.set(("map", "embedding"), embedding)
        return self.source(planner_input), maps

    def _new_state(self, num_envs: int, device) -> TensorDict:
        horizon = self.horizon
        return TensorDict(
            {
                "plan": torch.zeros(num_envs, horizon + 1, 2, device=device),
                "plan_noise": torch.zeros(num_envs, horizon, 2, device=device),
                # the sampled deviations themselves: a followed plan may be their projection
                # (PlanningPolicy(project_samples=True)), so they cannot be read back from it
                "plan_pretanh": torch.zeros(num_envs, horizon, 2, device=device),
                "has_pretanh": torch.zeros(num_envs, dtype=torch.bool, device=device),
                "plan_log_prob": torch.zeros(num_envs, device=device),
                "robustness": torch.zeros(num_envs, device=device),
                "x0": torch.zeros(num_envs, 2, device=device),
                "map_index": torch.zeros(num_envs, dtype=torch.int64, device=device),
                "subgoal_index": torch.ones(num_envs, dtype=torch.int64, device=device),
                "subgoal_steps": torch.zeros(num_envs, dtype=torch.int64, device=device),
                "steps": torch.zeros(num_envs, dtype=torch.int64, device=device),
                # an episode writes one record; a robot stepped on after its end writes none
                "active": torch.zeros(num_envs, dtype=torch.bool, device=device),
            },
            batch_size=[num_envs],
        )

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        num_envs = tensordict_reset.batch_size.numel()
        device = tensordict_reset.device
        rows = _reset_rows(tensordict, num_envs, device)
        fresh = self._state is None or self._state.batch_size[0] != num_envs
        if fresh:
            rows = torch.arange(num_envs, device=device)
        if rows.numel():
            planned, maps = self._plan(tensordict_reset, rows)
            plan = planned.get("plan")
            if self.horizon is None:
                self.horizon = plan.shape[1] - 1
                if self.parent is not None:
                    self.parent.empty_cache()  # the specs gain the record slot
            if fresh:
                self._state = self._new_state(num_envs, device)
            state = self._state
            if plan.shape[1:] != (self.horizon + 1, 2):
                raise ValueError(f"the planner wrote plans of shape {tuple(plan.shape[1:])}, expected "
                                 f"(T + 1, 2) = ({self.horizon + 1}, 2) for horizon={self.horizon}")
            state["plan"][rows] = plan.to(device)
            state["plan_noise"][rows] = planned.get("plan_noise").to(device)
            pretanh = planned.get("plan_pretanh", None)
            state["has_pretanh"][rows] = pretanh is not None
            state["plan_pretanh"][rows] = 0.0 if pretanh is None else pretanh.to(device)
            state["plan_log_prob"][rows] = planned.get("plan_log_prob").to(device)
            state["x0"][rows] = plan[:, 0].to(device)
            if "map_index" in tensordict_reset.keys():
                state["map_index"][rows] = _flat(tensordict_reset, "map_index")[rows].to(device)
            if self.robustness_fn is not None:
                with torch.no_grad():
                    state["robustness"][rows] = self.robustness_fn(
                        plan, maps[("map", "sdf")], maps[("map", "extent")]
                    ).to(device)
            state["subgoal_index"][rows] = 1
            state["subgoal_steps"][rows] = 0
            state["steps"][rows] = 0
            state["active"][rows] = True
        if self.record:
            self._write_slot(tensordict_reset, torch.zeros(num_envs, dtype=torch.bool, device=device))
        self._feed_subgoal(tensordict_reset)
        return tensordict_reset

    def require_horizon(self) -> int:
        """The plan horizon T, or a ValueError when neither ``horizon=`` nor ``planner.horizon`` gave it."""
        if self.horizon is None:
            raise ValueError(f"a collector sizes its record slot before the first plan: pass horizon= (subgoals per "
                             f"plan T) or give the planner a horizon attribute ({type(self.planner).__name__} has none)")
        return self.horizon

    def _current_subgoal(self, ahead: int = 0) -> torch.Tensor:
        """The current subgoal of every robot (``ahead=1``: the one after it; the last repeats)."""
        state = self._state
        horizon = state["plan"].shape[1] - 1
        index = (state["subgoal_index"] + ahead).clamp(max=horizon)
        return state["plan"].gather(1, index.view(-1, 1, 1).expand(-1, 1, 2)).squeeze(1)

    def _relative(self, tensordict: TensorDictBase, goal: torch.Tensor) -> torch.Tensor:
        """World-frame ``goal [B, 2]`` in each robot's frame: from ``"heading"`` and ``"position"``
        in the tensordict, else from the robot env's ``relative_goal``."""
        if "heading" in tensordict.keys():
            return goal_in_robot_frame(goal, _flat(tensordict, "position"), _flat(tensordict, "heading"))
        base = self.parent.base_env if self.parent is not None else None
        relative_goal = getattr(base, "relative_goal", None)
        if relative_goal is None or tensordict.batch_dims != 1:
            raise TypeError(
                "PlanFollowTransform puts subgoals in each robot's frame: it needs a 'heading' entry (wrap each "
                "worker's robot env in dscrl.collectors.RobotFrame()) or a single robot env with relative_goal; got "
                f"{type(base).__name__} with batch {tuple(tensordict.batch_size)}")
        return relative_goal(goal)

    def _feed_subgoal(self, tensordict: TensorDictBase) -> None:
        goal = self._current_subgoal()
        _set_flat(tensordict, "goal", goal)
        _set_flat(tensordict, "goal_obs", self._relative(tensordict, goal))
        _set_flat(tensordict, "next_goal_obs", self._relative(tensordict, self._current_subgoal(ahead=1)))
        _set_flat(tensordict, "subgoal_index", self._state["subgoal_index"].clone())
        # the share of the current subgoal's budget spent: part of the state under a per-subgoal time limit
        spent = self._state["subgoal_steps"].to(torch.float32) / self.subgoal_budget
        _set_flat(tensordict, "subgoal_time", spent.unsqueeze(-1))

    def _inv_call(self, tensordict: TensorDictBase) -> TensorDictBase:
        # The env always steps toward the transform's current subgoal, whatever the input carried.
        if self._state is not None:
            _set_flat(tensordict, "goal", self._current_subgoal())
        return tensordict

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        state = self._state
        horizon = state["plan"].shape[1] - 1
        state["steps"] += 1
        state["subgoal_steps"] += 1
        reached = next_tensordict.get("goal_reached").reshape(-1)
        state["subgoal_index"] += reached.long()
        state["subgoal_steps"][reached] = 0

        finished = state["subgoal_index"] > horizon
        stuck = (state["subgoal_steps"] >= self.subgoal_budget) & ~finished
        collision = next_tensordict.get("collision").reshape(-1)
        if self.collision_penalty or self.stuck_penalty or self.proximity_penalty or self.step_penalty:
            reward = next_tensordict.get("reward")
            penalty = (self.collision_penalty * collision.to(reward.dtype)
                       + self.stuck_penalty * (stuck & ~collision).to(reward.dtype) + self.step_penalty)
            if self.proximity_penalty:
                penalty = penalty + self.proximity_penalty * self._proximity(next_tensordict).to(reward.dtype)
            next_tensordict.set("reward", reward - penalty.view(reward.shape))
        env_truncated = next_tensordict.get("truncated").reshape(-1)
        ended = finished | stuck | collision | env_truncated

        shape = next_tensordict.get("done").shape
        terminated = next_tensordict.get("terminated").reshape(-1) | finished
        truncated = (env_truncated | stuck) & ~terminated
        next_tensordict.set("terminated", terminated.view(shape))
        next_tensordict.set("truncated", truncated.view(shape))
        next_tensordict.set("done", (terminated | truncated).view(shape))

        closing = ended & state["active"]
        state["active"] &= ~ended
        if self.record:
            self._write_slot(next_tensordict, closing, finished & ~collision, collision)
            if self.keep_pending and closing.any():
                self._pending.append(self._slot_records(next_tensordict))
        self._feed_subgoal(next_tensordict)
        return next_tensordict

    def _proximity(self, next_tensordict: TensorDictBase) -> torch.Tensor:
        """``max(0, 1 - margin / proximity_range)`` per robot, ``margin`` = clearance - robot radius."""
        if "margin" in next_tensordict.keys():
            margin = _flat(next_tensordict, "margin")
        else:
            base = self.parent.base_env
            clearance = getattr(base, "clearance", None)
            if not callable(clearance) or not hasattr(base, "robot_radius") or next_tensordict.batch_dims != 1:
                raise TypeError(f"proximity_penalty needs a 'margin' entry (RobotFrame(margin=True) in each worker) "
                                f"or a robot env with clearance(position) and robot_radius (TurtleBotEnv has them), "
                                f"got {type(base).__name__}")
            margin = clearance(next_tensordict.get("position").reshape(-1, 2)) - base.robot_radius
        return (1.0 - margin / self.proximity_range).clamp(0.0, 1.0)

    def _write_slot(self, tensordict, ended, success=None, collision=None) -> None:
        """Write the per-robot record slot ``("plan_record", ...)``; ``ended`` marks the real records."""
        state = self._state
        num_envs = ended.numel()
        horizon = self.horizon
        false = torch.zeros(num_envs, dtype=torch.bool, device=ended.device)
        subgoals_left = (horizon + 1 - state["subgoal_index"]).clamp(min=0)
        slot = {
            "ended": ended,
            "x0": state["x0"],
            "plan": state["plan"],
            "plan_noise": state["plan_noise"],
            "plan_pretanh": state["plan_pretanh"],
            "has_pretanh": state["has_pretanh"],
            "plan_log_prob": state["plan_log_prob"],
            "robustness": state["robustness"],
            # a plan is a sample unless the noise that made it is zero (deterministic mode)
            "plan_sampled": state["plan_noise"].flatten(1).abs().sum(1) > 0,
            "map_index": state["map_index"],
            "env_index": torch.arange(num_envs, device=ended.device),
            "reward_h": -(state["steps"] + self.subgoal_budget * subgoals_left).to(torch.float32),
            "success": false if success is None else success,
            "collision": false if collision is None else collision,
            "steps": state["steps"],
            "subgoals_reached": (state["subgoal_index"] - 1).clamp(max=horizon),
        }
        for name, value in slot.items():
            _set_flat(tensordict, (RECORD, name), value.clone())

    def _slot_records(self, tensordict: TensorDictBase) -> TensorDict:
        """The records of the robots whose episode ended in this step's slot, with their maps."""
        slot = tensordict.get(RECORD).reshape(-1)
        records = slot[slot.get("ended")]
        return attach_maps(records, self._maps(tensordict, records.get("env_index")),
                           self._embedding(tensordict, records.get("env_index")))

    def pop_records(self) -> TensorDict | None:
        """The plan-level records of the episodes that ended since the last call (or None), read
        from the record slots of the steps this transform wrote (for a step loop of your own in
        this process; a collector reads them from its batches with :func:`step_records`)."""
        if not self._pending:
            return None
        records = torch.cat(self._pending, 0)
        self._pending = []
        return records


def attach_maps(records: TensorDict, maps: dict, embedding: torch.Tensor | None = None) -> TensorDict:
    """``records`` without the slot bookkeeping (``ended``, ``has_pretanh``; ``plan_pretanh`` kept
    only when every row has one), with the ``("map", ...)`` entries ``maps`` and the frozen
    encoder's ``("map", "embedding")`` (lets a planner loss skip the encoder) when given."""
    keep_pretanh = bool(records.get("has_pretanh").all()) if records.batch_size[0] else False
    records = records.exclude("ended", "has_pretanh", *(() if keep_pretanh else ("plan_pretanh",)))
    for key, value in maps.items():
        records.set(key, value)
    if embedding is not None:
        records.set(("map", "embedding"), embedding)
    return records


class MapLookup:
    """The ``("map", ...)`` entries (and frozen-encoder embeddings) of records by their
    ``"map_index"``, from a map pool given at construction; embeddings are computed once per map."""

    def __init__(self, map_pool, planner=None):
        self.maps = _map_tensors(map_pool)
        self.planner = planner
        self._embeddings: dict[int, torch.Tensor] = {}

    def __call__(self, map_index: torch.Tensor) -> tuple[dict, torch.Tensor | None]:
        index = map_index.to(self.maps["mask"].device)
        maps = {("map", "mask"): self.maps["mask"][index], ("map", "sdf"): self.maps["sdf"][index],
                ("map", "extent"): self.maps["extent"][index]}
        encoder = getattr(self.planner, "encoder", None)
        if encoder is None or not getattr(encoder, "frozen", False):
            return maps, None
        missing = sorted({int(i) for i in index.tolist()} - self._embeddings.keys())
        for chunk in torch.tensor(missing, dtype=torch.int64).split(64):
            self._embeddings.update(zip(chunk.tolist(), encode_pool_maps(self.planner, self.maps["mask"][chunk])))
        if not index.numel():
            return maps, None
        return maps, torch.stack([self._embeddings[int(i)] for i in index.tolist()])


def step_records(batch: TensorDictBase, lookup: MapLookup) -> TensorDict | None:
    """One plan-level record per episode that ended in ``batch`` (``[..., steps]`` of collected
    transitions carrying ``("next", "plan_record", ...)``), in the order the episodes ended
    (step by step, robot by robot), or None when none ended. ``"env_index"`` is the robot's row in
    the batch's env dims flattened (worker-major under a multi-process collector)."""
    slot = batch.get(("next", RECORD))
    steps = slot.batch_size[-1]
    slot = slot.reshape(-1, steps)
    ended = slot.get("ended")
    if not bool(ended.any()):
        return None
    env_rows, times = ended.nonzero(as_tuple=True)
    order = (times * ended.shape[0] + env_rows).argsort()
    env_rows, times = env_rows[order], times[order]
    records = slot[env_rows, times]
    records.set("env_index", env_rows)
    maps, embedding = lookup(records.get("map_index"))
    return attach_maps(records, maps, embedding)


def batch_bytes(batch: TensorDictBase) -> int:
    """Bytes of every tensor of a collected batch (record slots included): what a worker sends."""
    return sum(value.numel() * value.element_size() for value in batch.values(True, True))


def strip_records(batch: TensorDictBase) -> TensorDictBase:
    """The control batch without the record slots (what PPO trains on)."""
    return batch.exclude(RECORD, ("next", RECORD))


class PlanFollowCollector:
    """Yields ``(control_transitions, plan_records)`` per batch (paper section 4-C).

    Built on torchrl's :class:`~torchrl.collectors.Collector`: the env is the user's batched
    robot env wrapped in a :class:`PlanFollowTransform`; the policy is the control actor.
    ``control_transitions`` is the collector's ``[num_envs, steps]`` batch (goal in the
    observation, eq. 10 reward toward the current subgoal); ``plan_records`` holds one row per
    episode that ended in the batch, with the keys of ``docs/architecture.md`` (or is ``None``
    when no episode ended). The records travel in the batch (``("next", "plan_record")``) and
    get their maps from ``map_pool`` (default: the env's ``map_pool``, read once here).

    Example:
        >>> from dscrl.envs import TurtleBotEnv
        >>> from dscrl.planner import PlanningPolicy, make_control_modules
        >>> env = TurtleBotEnv(num_envs=8, terminate_on_goal=False)
        >>> planner = PlanningPolicy(horizon=10)
        >>> actor, _ = make_control_modules(env.observation_spec["observation"].shape[-1], env.action_spec)
        >>> collector = PlanFollowCollector(env, planner, actor, frames_per_batch=8 * 50, total_frames=800)
        >>> for control, plans in collector:
        ...     print(control.batch_size, plans is None or plans.batch_size[0] > 0)
        torch.Size([8, 50]) True
        torch.Size([8, 50]) True
        >>> collector.shutdown()
    """

    def __init__(
        self,
        env: EnvBase,
        planner,
        policy,
        frames_per_batch: int,
        total_frames: int = -1,
        subgoal_budget: int = 40,
        robustness_fn: Callable | None = None,
        exploration_type=None,
        collision_penalty: float = 0.0,
        stuck_penalty: float = 0.0,
        proximity_penalty: float = 0.0,
        proximity_range: float = 0.05,
        step_penalty: float = 0.0,
        map_pool=None,
        horizon: int | None = None,
        **collector_kwargs,
    ):
        map_pool = map_pool if map_pool is not None else _env_map_pool(env)
        self.transform = PlanFollowTransform(planner, subgoal_budget, robustness_fn,
                                             collision_penalty=collision_penalty, stuck_penalty=stuck_penalty,
                                             proximity_penalty=proximity_penalty, proximity_range=proximity_range,
                                             step_penalty=step_penalty, map_pool=map_pool, horizon=horizon)
        self.transform.require_horizon()
        self.transform.keep_pending = False  # the batches carry the records
        self.lookup = MapLookup(map_pool, self.transform.planner)
        # The per-robot maps stay out of the control batch ([N, steps, H, W] would dwarf the rest);
        # the plan-level records carry each episode's map.
        has_maps = ("map", "mask") in env.observation_spec.keys(True)
        transform = Compose(self.transform, ExcludeTransform(*MAP_KEYS)) if has_maps else self.transform
        self.env = TransformedEnv(env, transform)
        kwargs = dict(frames_per_batch=frames_per_batch, total_frames=total_frames)
        if exploration_type is not None:
            kwargs["exploration_type"] = exploration_type
        collector_kwargs.setdefault("auto_register_policy_transforms", False)
        self.collector = Collector(self.env, policy, **kwargs, **collector_kwargs)
        self.frames = 0
        self.batch_bytes = 0  # of the last batch, record slots included

    def __iter__(self):
        for batch in self.collector:
            self.frames += batch.numel()
            self.batch_bytes = batch_bytes(batch)
            records = step_records(batch, self.lookup)
            yield strip_records(batch), records

    def shutdown(self) -> None:
        self.collector.shutdown()


def _env_map_pool(env):
    """The ``map_pool`` of a robot env (or of the robot env under its transforms), read once in
    this process, or None for an env that writes its maps into the tensordict."""
    pool = getattr(env, "map_pool", None)
    if pool is None and isinstance(env, TransformedEnv):
        pool = getattr(env.base_env, "map_pool", None)
    if pool is None or not hasattr(pool, "mask"):
        raise ValueError(f"pass map_pool= (the robots' dscrl.maps.MapPool): {type(env).__name__} has none to read")
    return pool
