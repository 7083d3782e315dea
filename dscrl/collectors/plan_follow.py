"""Plan-then-follow data collection (paper section 4-C).

The planning policy turns each new (map, start) into a path of subgoals; the goal-conditioned
control policy follows it in a batched env. This module owns that loop and nothing else:

* :class:`PlanFollowTransform` is a torchrl :class:`~torchrl.envs.Transform`. At every (partial)
  reset it asks the planner for a plan on the robots' new maps and starts, feeds the current
  subgoal to the env as its ``"goal"`` (and the one after it, ``"next_goal_obs"``, in the robot
  frame), advances to the next subgoal on ``"goal_reached"``, ends an episode when the last
  subgoal is reached (terminated), when a subgoal's step budget runs out (truncated) or on a
  collision, and writes one plan-level record per finished episode.
* :class:`PlanFollowCollector` runs that transformed env under torchrl's
  :class:`~torchrl.collectors.Collector` and yields, per batch, the control transitions (what PPO
  trains on) and the plan-level records of the episodes that ended in the batch (what the planner
  losses train on).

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
from torchrl.data import Bounded, Unbounded
from torchrl.envs import Compose, EnvBase, ExcludeTransform, Transform, TransformedEnv
from torchrl.envs.utils import ExplorationType, set_exploration_type

MAP_KEYS = (("map", "mask"), ("map", "sdf"), ("map", "extent"))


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
    """Indices of the robots a (partial) reset touches."""
    reset = None if tensordict is None else tensordict.get("_reset", None)
    if reset is None:
        return torch.arange(batch_size, device=device)
    return reset.reshape(batch_size, -1).any(-1).nonzero().squeeze(-1)


class RandomSubgoals(torch.nn.Module):
    """Random goals for the control policy: a random walk of subgoals through free space.

    Each step draws ``candidates`` deviations ``tanh(u) * delta_g`` (``u ~ N(0, 1)`` per
    coordinate: the shape of the planning policy's eq. 6 before any training) and keeps the first
    whose subgoal has at least ``clearance`` metres to the nearest obstacle on the robot's map (the
    one farthest from obstacles when none has). It writes a planning policy's keys, so
    :class:`PlanFollowTransform` feeds these subgoals exactly as it feeds a plan: this is the
    paper's "control policy trained on random goals", with goals at the spacing a planner uses.
    """

    def __init__(self, horizon: int, delta_g: float = 0.2, clearance: float = 0.15, candidates: int = 8,
                 generator: torch.Generator | None = None):
        super().__init__()
        if horizon < 1 or delta_g <= 0 or candidates < 1:
            raise ValueError(f"need horizon >= 1, delta_g > 0 and candidates >= 1, got "
                             f"horizon={horizon}, delta_g={delta_g}, candidates={candidates}")
        self.horizon, self.delta_g, self.clearance = int(horizon), float(delta_g), float(clearance)
        self.candidates, self.generator = int(candidates), generator

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        from dscrl.maps import SignedDistanceField

        x0 = tensordict.get("x0")
        sdf = SignedDistanceField.from_field(tensordict.get(("map", "sdf")), tensordict.get(("map", "extent")))
        batch = x0.shape[0]
        rows = torch.arange(batch)
        plan = [x0]
        for _ in range(self.horizon):
            noise = torch.randn(batch, self.candidates, 2, generator=self.generator).to(x0)
            candidates = plan[-1].unsqueeze(1) + torch.tanh(noise) * self.delta_g
            clearance = sdf(candidates)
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
            ``"plan_noise"`` and ``"plan_log_prob"``). Its weights are read, never changed.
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

    The base env must expose ``relative_goal(goal)`` and the keys of ``docs/architecture.md``,
    and should be built with ``terminate_on_goal=False``: reaching a subgoal is not the end of a
    plan.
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
        self.collision_penalty = float(collision_penalty)
        self.stuck_penalty = float(stuck_penalty)
        self.step_penalty = float(step_penalty)
        self.proximity_penalty, self.proximity_range = float(proximity_penalty), float(proximity_range)
        self.deployed_plans = bool(deployed_plans)
        self.planner = planner
        self.subgoal_budget = int(subgoal_budget)
        self.robustness_fn = robustness_fn
        self.record = record
        self._records: list[TensorDict] = []
        self._state: TensorDict | None = None
        self._embedding_cache: dict | None = None
        self._embedding_cache_pool = None

    # ------------------------------------------------------------------ specs
    def transform_observation_spec(self, observation_spec):
        observation_spec["subgoal_index"] = Unbounded(
            shape=observation_spec.shape, dtype=torch.int64, device=observation_spec.device
        )
        observation_spec["next_goal_obs"] = observation_spec["goal_obs"].clone()
        observation_spec["subgoal_time"] = Bounded(low=0.0, high=1.0, shape=(*observation_spec.shape, 1),
                                                   dtype=torch.float32, device=observation_spec.device)
        return observation_spec

    # ------------------------------------------------------------ env hooks
    def _maps(self, tensordict: TensorDictBase, rows: torch.Tensor) -> dict:
        """The ``("map", ...)`` entries of robots ``rows``: from the env's map pool by
        ``"map_index"`` when it has one (so the env need not copy maps into every step), else
        from the tensordict."""
        pool = getattr(self.parent.base_env, "map_pool", None)
        if pool is None:
            return {key: tensordict.get(key)[rows] for key in MAP_KEYS}
        index = tensordict.get("map_index")[rows].to(pool.mask.device)
        return {("map", "mask"): pool.mask[index], ("map", "sdf"): pool.sdf[index],
                ("map", "extent"): pool.extent[index].float()}

    def _embedding(self, tensordict: TensorDictBase, rows: torch.Tensor):
        """The frozen encoder's map embeddings of robots ``rows``, computed once per map of the
        pool and cached (None when the encoder is trainable or the env has no pool)."""
        encoder = getattr(self.planner, "encoder", None)
        pool = getattr(self.parent.base_env, "map_pool", None)
        if pool is None or encoder is None or not getattr(encoder, "frozen", False):
            return None
        index = tensordict.get("map_index")[rows].cpu()
        if self._embedding_cache is None or self._embedding_cache_pool is not pool:
            self._embedding_cache, self._embedding_cache_pool = {}, pool
        missing = sorted({int(i) for i in index.tolist()} - self._embedding_cache.keys())
        for chunk in torch.tensor(missing, dtype=torch.int64).split(64):
            self._embedding_cache.update(zip(chunk.tolist(), encode_pool_maps(self.planner, pool.mask[chunk])))
        return torch.stack([self._embedding_cache[int(i)] for i in index.tolist()])

    def _plan(self, tensordict_reset: TensorDictBase, rows: torch.Tensor) -> tuple[TensorDictBase, dict]:
        maps = self._maps(tensordict_reset, rows)
        planner_input = TensorDict(
            {**maps, "x0": tensordict_reset.get("position")[rows]}, batch_size=[rows.numel()]
        )
        embedding = self._embedding(tensordict_reset, rows)
        if embedding is not None:
            planner_input.set(("map", "embedding"), embedding)
        mode = set_exploration_type(ExplorationType.DETERMINISTIC) if self.deployed_plans else nullcontext()
        with torch.no_grad(), mode:
            return self.planner(planner_input), maps

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        num_envs = tensordict_reset.batch_size[0]
        device = tensordict_reset.device
        rows = _reset_rows(tensordict, num_envs, device)
        planned, maps = self._plan(tensordict_reset, rows)
        plan = planned.get("plan")
        if self._state is None or self._state.batch_size[0] != num_envs:
            horizon = plan.shape[1] - 1
            self._state = TensorDict(
                {
                    "plan": torch.zeros(num_envs, horizon + 1, 2, device=device),
                    "plan_noise": torch.zeros(num_envs, horizon, 2, device=device),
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
            if "plan_pretanh" in planned.keys():
                # the sampled deviations themselves: a followed plan may be their projection
                # (PlanningPolicy(project_samples=True)), so they cannot be read back from it
                self._state["plan_pretanh"] = torch.zeros(num_envs, horizon, 2, device=device)
        state = self._state
        state["plan"][rows] = plan.to(device)
        state["plan_noise"][rows] = planned.get("plan_noise").to(device)
        if "plan_pretanh" in state.keys():
            state["plan_pretanh"][rows] = planned.get("plan_pretanh").to(device)
        state["plan_log_prob"][rows] = planned.get("plan_log_prob").to(device)
        state["x0"][rows] = plan[:, 0].to(device)
        if "map_index" in tensordict_reset.keys():
            state["map_index"][rows] = tensordict_reset.get("map_index")[rows]
        if self.robustness_fn is not None:
            with torch.no_grad():
                state["robustness"][rows] = self.robustness_fn(
                    plan, maps[("map", "sdf")], maps[("map", "extent")]
                ).to(device)
        state["subgoal_index"][rows] = 1
        state["subgoal_steps"][rows] = 0
        state["steps"][rows] = 0
        state["active"][rows] = True
        self._feed_subgoal(tensordict_reset)
        return tensordict_reset

    def _current_subgoal(self, ahead: int = 0) -> torch.Tensor:
        """The current subgoal of every robot (``ahead=1``: the one after it; the last repeats)."""
        state = self._state
        horizon = state["plan"].shape[1] - 1
        index = (state["subgoal_index"] + ahead).clamp(max=horizon)
        return state["plan"].gather(1, index.view(-1, 1, 1).expand(-1, 1, 2)).squeeze(1)

    def _feed_subgoal(self, tensordict: TensorDictBase) -> None:
        goal = self._current_subgoal()
        relative_goal = self.parent.base_env.relative_goal
        tensordict.set("goal", goal)
        tensordict.set("goal_obs", relative_goal(goal).to(tensordict.device))
        tensordict.set("next_goal_obs", relative_goal(self._current_subgoal(ahead=1)).to(tensordict.device))
        tensordict.set("subgoal_index", self._state["subgoal_index"].clone())
        # the share of the current subgoal's budget spent: part of the state under a per-subgoal time limit
        spent = self._state["subgoal_steps"].to(torch.float32) / self.subgoal_budget
        tensordict.set("subgoal_time", spent.unsqueeze(-1).to(tensordict.device))

    def _inv_call(self, tensordict: TensorDictBase) -> TensorDictBase:
        # The env always steps toward the transform's current subgoal, whatever the input carried.
        if self._state is not None:
            tensordict.set("goal", self._current_subgoal())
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
        if self.record and closing.any():
            self._write_records(next_tensordict, closing, finished & ~collision, collision)
        self._feed_subgoal(next_tensordict)
        return next_tensordict

    def _proximity(self, next_tensordict: TensorDictBase) -> torch.Tensor:
        """``max(0, 1 - margin / proximity_range)`` per robot, ``margin`` = clearance - robot radius."""
        base = self.parent.base_env
        clearance = getattr(base, "clearance", None)
        if not callable(clearance) or not hasattr(base, "robot_radius"):
            raise TypeError(f"proximity_penalty needs a base env with clearance(position) and robot_radius "
                            f"(TurtleBotEnv has them), got {type(base).__name__}")
        margin = clearance(next_tensordict.get("position").reshape(-1, 2)) - base.robot_radius
        return (1.0 - margin / self.proximity_range).clamp(0.0, 1.0)

    def _write_records(self, next_tensordict, ended, success, collision) -> None:
        state = self._state
        rows = ended.nonzero().squeeze(-1)
        horizon = state["plan"].shape[1] - 1
        steps = state["steps"][rows]
        subgoals_left = (horizon + 1 - state["subgoal_index"][rows]).clamp(min=0)
        reward_h = -(steps + self.subgoal_budget * subgoals_left).to(torch.float32)
        record = TensorDict(
            {
                "x0": state["x0"][rows],
                "plan": state["plan"][rows],
                "plan_noise": state["plan_noise"][rows],
                "plan_log_prob": state["plan_log_prob"][rows],
                "robustness": state["robustness"][rows],
                # a plan is a sample unless the noise that made it is zero (deterministic mode)
                "plan_sampled": state["plan_noise"][rows].flatten(1).abs().sum(1) > 0,
                "map_index": state["map_index"][rows],
                "env_index": rows,
                "reward_h": reward_h,
                "success": success[rows],
                "collision": collision[rows],
                "steps": steps,
                "subgoals_reached": (state["subgoal_index"][rows] - 1).clamp(max=horizon),
                **self._maps(next_tensordict, rows),
            },
            batch_size=[rows.numel()],
        )
        if "plan_pretanh" in state.keys():
            record.set("plan_pretanh", state["plan_pretanh"][rows])
        embedding = self._embedding(next_tensordict, rows)
        if embedding is not None:  # lets a planner loss skip the frozen encoder
            record.set(("map", "embedding"), embedding)
        self._records.append(record)

    def pop_records(self) -> TensorDict | None:
        """The plan-level records of the episodes that ended since the last call (or None)."""
        if not self._records:
            return None
        records = torch.cat(self._records, 0)
        self._records = []
        return records


class PlanFollowCollector:
    """Yields ``(control_transitions, plan_records)`` per batch (paper section 4-C).

    Built on torchrl's :class:`~torchrl.collectors.Collector`: the env is the user's batched
    robot env wrapped in a :class:`PlanFollowTransform`; the policy is the control actor.
    ``control_transitions`` is the collector's ``[num_envs, steps]`` batch (goal in the
    observation, eq. 10 reward toward the current subgoal); ``plan_records`` holds one row per
    episode that ended in the batch, with the keys of ``docs/architecture.md`` (or is ``None``
    when no episode ended).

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
        **collector_kwargs,
    ):
        self.transform = PlanFollowTransform(planner, subgoal_budget, robustness_fn,
                                             collision_penalty=collision_penalty, stuck_penalty=stuck_penalty,
                                             proximity_penalty=proximity_penalty, proximity_range=proximity_range,
                                             step_penalty=step_penalty)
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

    def __iter__(self):
        for control in self.collector:
            self.frames += control.numel()
            yield control, self.transform.pop_records()

    def shutdown(self) -> None:
        self.collector.shutdown()
