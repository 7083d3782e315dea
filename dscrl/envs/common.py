"""Goal-conditioned pieces shared by the TurtleBot3 and Doggo environments.

What both robots have in common lives here, once:

* the torchrl spec entries of the goal, the map and the episode flags (the key table of
  ``docs/architecture.md``, section ``dscrl.envs``): :func:`goal_conditioned_observation_spec`,
  :func:`goal_state_spec`;
* the control reward, the paper's eq. (10): :func:`control_reward`;
* the goal relative to the robot, in the robot frame (``"goal_obs"``): :func:`goal_in_robot_frame`;
* the episode flags (``goal_reached``, ``collision``, ``terminated``, ``truncated``, ``done``):
  :func:`episode_flags`;
* the per-robot map bookkeeping (which map of a ``MapPool`` each robot is on, and the
  ``("map", ...)`` entries written into the tensordict): :class:`RobotMaps`;
* start and goal sampling in free space of a ``MapPool``: :class:`FreeSpaceSampler`, :func:`sample_start_and_goal`.

A ``MapPool`` here is anything with ``mask [M, H, W]``, ``sdf [M, H, W]`` (metres, negative inside
obstacles) and ``extent [M, 4]``, as ``dscrl.maps.MapPool`` provides.
"""

from __future__ import annotations

import math

import torch
from torchrl.data import Bounded, Composite, Unbounded

__all__ = [
    "control_reward",
    "goal_in_robot_frame",
    "episode_flags",
    "goal_conditioned_observation_spec",
    "goal_state_spec",
    "RobotMaps",
    "FreeSpaceSampler",
    "sample_start_and_goal",
    "draw_reset_rows",
    "check_positive",
    "as_input_tensor",
    "require_finite",
]


def check_positive(name: str, value, allow_zero: bool = False) -> float:
    """Return ``float(value)`` or raise ``ValueError`` naming ``name`` when it is not (strictly) positive."""
    try:
        number = float(value)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{name} must be a number, got {value!r}") from exc
    if not math.isfinite(number) or number < 0 or (number == 0 and not allow_zero):
        expected = ">= 0" if allow_zero else "> 0"
        raise ValueError(f"{name} must be finite and {expected}, got {value!r}")
    return number


def as_input_tensor(value, name: str, shape: tuple[int, ...], dtype: torch.dtype, device, what: str = "") -> torch.Tensor:
    """``value`` as a ``dtype`` tensor of ``shape`` on ``device``, or one clear error naming ``name``.

    Real numbers of another dtype (float64, float16, integers) are cast to ``dtype`` (the spec's);
    a bool or complex tensor, or something that is not numbers, is a ``TypeError``; a wrong shape is a
    ``ValueError`` (``what`` describes the entries in it, e.g. ``"world coordinates"``). Finiteness is checked separately, by :func:`require_finite` (one host sync for all
    of a step's inputs). Costs nothing beyond a shape compare when ``value`` is already right.
    """
    if not isinstance(value, torch.Tensor):
        try:
            value = torch.as_tensor(value)
        except (TypeError, ValueError, RuntimeError):
            raise TypeError(f"{name} must be numbers of shape {list(shape)}, got {value!r:.80}") from None
    if value.dtype != dtype:
        if value.dtype == torch.bool or value.is_complex() or not (value.is_floating_point() or value.dtype in _INTEGER_DTYPES):
            raise TypeError(f"{name} must be real numbers (cast to {dtype}), got dtype {value.dtype}")
        value = value.to(dtype)
    if tuple(value.shape) != tuple(shape):
        raise ValueError(f"{name} must be {list(shape)}{' ' + what if what else ''}, got shape {tuple(value.shape)}")
    if value.device != device:
        value = value.to(device)
    return value


_INTEGER_DTYPES = (torch.uint8, torch.int8, torch.int16, torch.int32, torch.int64)


def require_finite(**inputs: torch.Tensor) -> None:
    """Raise ``ValueError`` naming the first input (and its robots) that holds NaN or inf.

    One ``torch.isfinite(...).all()`` per input, reduced together, so a step pays a single host sync;
    the rows are looked up only when something is wrong. Call it before any state changes.
    """
    ok = None
    for value in inputs.values():
        finite = torch.isfinite(value).all()
        ok = finite if ok is None else ok & finite
    if ok is None or bool(ok):
        return
    for name, value in inputs.items():
        bad = ~torch.isfinite(value)
        if bad.any():
            rows = bad.reshape(bad.shape[0], -1).any(-1).nonzero(as_tuple=True)[0].tolist() if bad.ndim else []
            kind = "NaN" if torch.isnan(value).any() else "inf"
            raise ValueError(
                f"{name} contains {kind} (robots {rows[:10]}{' ...' if len(rows) > 10 else ''}): expected finite "
                "numbers; refused before any state change"
            )


def check_start_groups(start_groups, num_envs: int) -> int:
    """``int(start_groups)``, or a ``ValueError`` unless it is a positive integer dividing ``num_envs``."""
    try:
        whole = not isinstance(start_groups, bool) and int(start_groups) == start_groups
    except (TypeError, ValueError):
        whole = False
    if not whole or start_groups < 1 or num_envs % int(start_groups):
        raise ValueError(f"start_groups must be a positive integer dividing num_envs={num_envs} (robots that "
                         f"share a map and start), got {start_groups!r}")
    return int(start_groups)


def control_reward(goal: torch.Tensor, position_before: torch.Tensor, position_after: torch.Tensor) -> torch.Tensor:
    """Eq. (10), the control reward: ``r = ||g - pos(o_t)|| - ||g - pos(o_{t+1})||``.

    Positive if and only if the step brought the robot closer to the goal.

    Args:
        goal: ``[N, 2]`` world-frame goal ``g``.
        position_before: ``[N, 2]`` robot position before the step.
        position_after: ``[N, 2]`` robot position after the step.

    Returns:
        ``[N, 1]`` reward.

    Example:
        >>> g = torch.tensor([[1.0, 0.0]])
        >>> control_reward(g, torch.zeros(1, 2), torch.tensor([[0.25, 0.0]]))
        tensor([[0.2500]])
    """
    before = torch.linalg.vector_norm(goal - position_before, dim=-1, keepdim=True)
    after = torch.linalg.vector_norm(goal - position_after, dim=-1, keepdim=True)
    return before - after


def goal_in_robot_frame(goal: torch.Tensor, position: torch.Tensor, heading: torch.Tensor) -> torch.Tensor:
    """The world-frame ``goal [N, 2]`` seen from a robot at ``position [N, 2]`` with ``heading [N]`` (rad).

    Returns ``[N, 2]`` metres in the robot frame: first entry ahead of the robot, second to its left.

    Example:
        >>> rel = goal_in_robot_frame(torch.tensor([[0.0, 1.0]]), torch.zeros(1, 2), torch.tensor([math.pi / 2]))
        >>> rel.round(decimals=4).abs()                  # facing +y, the goal at (0, 1) is straight ahead
        tensor([[1., 0.]])
    """
    delta = goal - position
    cos, sin = torch.cos(heading), torch.sin(heading)
    ahead = cos * delta[..., 0] + sin * delta[..., 1]
    left = -sin * delta[..., 0] + cos * delta[..., 1]
    return torch.stack((ahead, left), dim=-1)


def episode_flags(
    goal_distance: torch.Tensor,
    goal_radius: float,
    collision: torch.Tensor,
    step_count: torch.Tensor,
    max_episode_steps: int | None,
    terminate_on_goal: bool,
) -> dict[str, torch.Tensor]:
    """The flags written under ``"next"`` after a step, each ``[N, 1]`` bool.

    ``goal_reached`` = goal within ``goal_radius``; a collision always terminates, so does
    ``goal_reached`` when ``terminate_on_goal``; ``truncated`` = ``step_count >= max_episode_steps``
    on a robot that did not terminate; ``done = terminated | truncated``.
    """
    goal_reached = (goal_distance <= goal_radius).reshape(-1, 1)
    collision = collision.reshape(-1, 1)
    terminated = collision | goal_reached if terminate_on_goal else collision.clone()
    if max_episode_steps is None:
        truncated = torch.zeros_like(terminated)
    else:
        truncated = (step_count.reshape(-1, 1) >= max_episode_steps) & ~terminated
    return {
        "goal_reached": goal_reached,
        "collision": collision,
        "terminated": terminated,
        "truncated": truncated,
        "done": terminated | truncated,
    }


def goal_conditioned_observation_spec(
    num_envs: int,
    map_shape: tuple[int, int],
    num_maps: int,
    device: torch.device | str | None = None,
    include_map: bool = True,
) -> Composite:
    """Spec entries every goal-conditioned dscrl env outputs besides its ``"observation"``.

    ``"goal"`` (world frame; also a state entry, see :func:`goal_state_spec`), ``"goal_obs"`` (robot
    frame), ``"position"``, ``"map_index"``, the ``goal_reached`` / ``collision`` flags and, when
    ``include_map``, ``("map", "mask" | "sdf" | "extent")``. Merge it into the env's observation spec.
    """
    n = int(num_envs)
    height, width = map_shape
    entries = {
        "goal": Unbounded(shape=(n, 2), dtype=torch.float32, device=device),
        "goal_obs": Unbounded(shape=(n, 2), dtype=torch.float32, device=device),
        "position": Unbounded(shape=(n, 2), dtype=torch.float32, device=device),
        "map_index": Bounded(low=0, high=max(num_maps - 1, 0), shape=(n,), dtype=torch.int64, device=device),
        "goal_reached": Unbounded(shape=(n, 1), dtype=torch.bool, device=device),
        "collision": Unbounded(shape=(n, 1), dtype=torch.bool, device=device),
    }
    spec = Composite(entries, shape=(n,), device=device)
    if include_map:
        spec["map"] = Composite(
            mask=Unbounded(shape=(n, height, width), dtype=torch.bool, device=device),
            sdf=Unbounded(shape=(n, height, width), dtype=torch.float32, device=device),
            extent=Unbounded(shape=(n, 4), dtype=torch.float32, device=device),
            shape=(n,),
            device=device,
        )
    return spec


def goal_state_spec(num_envs: int, device: torch.device | str | None = None) -> Composite:
    """The state (input) entry ``"goal" [N, 2]``: a goal set in the reset or step input is used."""
    n = int(num_envs)
    return Composite(goal=Unbounded(shape=(n, 2), dtype=torch.float32, device=device), shape=(n,), device=device)


def _pool_tensor(pool, name: str, device, dtype=None) -> torch.Tensor:
    if not hasattr(pool, name):
        raise ValueError(
            f"map_pool {type(pool).__name__} has no attribute {name!r}: expected a dscrl.maps.MapPool "
            "(mask [M, H, W], sdf [M, H, W], extent [M, 4], sample_free_points)"
        )
    value = getattr(pool, name)
    return torch.as_tensor(value, device=device, dtype=dtype)


class RobotMaps:
    """Which map of a ``MapPool`` each of ``num_envs`` robots is on, and the ``("map", ...)`` entries.

    The pool's ``mask``, ``sdf`` and ``extent`` are moved to ``device`` once. When ``include_map`` the
    per-robot ``[N, H, W]`` copies are kept and replaced out of place on :meth:`assign`, so a
    tensordict returned earlier never changes under the user's feet.
    """

    def __init__(self, pool, num_envs: int, device, include_map: bool = True):
        self.pool = pool
        self.device = torch.device(device) if device is not None else torch.device("cpu")
        self.mask = _pool_tensor(pool, "mask", self.device, torch.bool)
        self.sdf = _pool_tensor(pool, "sdf", self.device, torch.float32)
        self.extent = _pool_tensor(pool, "extent", self.device, torch.float32)
        if self.mask.ndim != 3 or self.sdf.shape != self.mask.shape or self.extent.shape != (self.mask.shape[0], 4):
            raise ValueError(
                f"map_pool shapes do not agree: mask {tuple(self.mask.shape)}, sdf {tuple(self.sdf.shape)}, "
                f"extent {tuple(self.extent.shape)}; expected [M, H, W], [M, H, W], [M, 4]"
            )
        if self.mask.shape[0] == 0:
            raise ValueError("map_pool holds no map: expected at least one")
        from dscrl.maps.transforms import check_extent

        check_extent(self.extent, "map_pool.extent")
        if not bool(torch.isfinite(self.sdf).all()):
            raise ValueError("map_pool.sdf holds NaN or inf: expected finite signed distances in metres")
        self.num_envs = int(num_envs)
        self.include_map = include_map
        self.map_index = torch.zeros(self.num_envs, dtype=torch.int64, device=self.device)
        self.robot_extent = self.extent[self.map_index]
        self.robot_mask = self.mask[self.map_index] if include_map else None
        self.robot_sdf = self.sdf[self.map_index] if include_map else None

    @property
    def num_maps(self) -> int:
        return int(self.mask.shape[0])

    @property
    def map_shape(self) -> tuple[int, int]:
        return int(self.mask.shape[1]), int(self.mask.shape[2])

    def draw(self, count: int, generator: torch.Generator | None) -> torch.Tensor:
        """``count`` map indices drawn uniformly from the pool."""
        return torch.randint(self.num_maps, (count,), generator=generator).to(self.device)

    def assign(self, env_ids: torch.Tensor, map_index: torch.Tensor) -> None:
        """Put the robots ``env_ids`` on the maps ``map_index`` (both ``[n]`` int64)."""
        self.map_index = self.map_index.index_copy(0, env_ids, map_index)
        self.robot_extent = self.robot_extent.index_copy(0, env_ids, self.extent[map_index])
        if self.include_map:
            self.robot_mask = self.robot_mask.index_copy(0, env_ids, self.mask[map_index])
            self.robot_sdf = self.robot_sdf.index_copy(0, env_ids, self.sdf[map_index])

    def write(self, tensordict) -> None:
        """Write ``"map_index"`` and, when ``include_map``, the ``("map", ...)`` entries into ``tensordict``."""
        tensordict.set("map_index", self.map_index)
        if self.include_map:
            tensordict.set(("map", "mask"), self.robot_mask)
            tensordict.set(("map", "sdf"), self.robot_sdf)
            tensordict.set(("map", "extent"), self.robot_extent)


class FreeSpaceSampler:
    """Uniform points in free space of each map of a pool: ``SDF >= clearance``, drawn in O(1) each.

    Built once per pool and clearance: the pool's cells whose SDF is at least ``clearance`` plus half
    a cell diagonal (so that any point of such a cell keeps the clearance, the SDF being 1-Lipschitz),
    listed per map. A draw picks one listed cell uniformly and a uniform point inside it, so points are
    uniform over (a conservative inner approximation of) the free space. This is what resets use at
    every step of a large batch; ``MapPool.sample_free_points`` does the same by rejection sampling.
    """

    def __init__(self, sdf: torch.Tensor, extent: torch.Tensor, clearance: float):
        sdf = torch.as_tensor(sdf, dtype=torch.float32)
        extent = torch.as_tensor(extent, dtype=torch.float32).to(sdf.device)
        num_maps, height, width = sdf.shape
        self.height, self.width = height, width
        self.extent = extent
        cell = torch.stack(((extent[:, 2] - extent[:, 0]) / width, (extent[:, 3] - extent[:, 1]) / height), -1)
        self.cell = cell
        half_diagonal = 0.5 * torch.linalg.vector_norm(cell, dim=-1)
        free = sdf >= (clearance + half_diagonal)[:, None, None]
        counts = free.reshape(num_maps, -1).sum(-1)
        if bool((counts == 0).any()):
            bad = (counts == 0).nonzero(as_tuple=True)[0].tolist()
            raise ValueError(
                f"maps {bad[:10]} have no free cell with clearance {clearance} m (plus half a cell): "
                "lower the clearance or the robot radius"
            )
        self.counts = counts
        self.offsets = torch.cumsum(counts, 0) - counts
        self.cells = free.reshape(-1).nonzero(as_tuple=True)[0]  # flat (map, row, col) indices

    def sample(self, map_index: torch.Tensor, generator: torch.Generator | None = None) -> torch.Tensor:
        """One point ``[n, 2]`` (world frame) per entry of ``map_index [n]``."""
        device = self.cells.device
        map_index = map_index.to(device)
        n = map_index.numel()
        u = torch.rand(n, 3, generator=generator).to(device)
        pick = self.offsets[map_index] + (u[:, 0] * self.counts[map_index]).long()
        pick = torch.minimum(pick, self.offsets[map_index] + self.counts[map_index] - 1)  # u may round to 1.0
        flat = self.cells[pick] - map_index * (self.height * self.width)
        row, col = flat // self.width, flat % self.width
        ext, cell = self.extent[map_index], self.cell[map_index]
        x = ext[:, 0] + (col.to(torch.float32) + u[:, 1]) * cell[:, 0]
        y = ext[:, 3] - (row.to(torch.float32) + u[:, 2]) * cell[:, 1]
        return torch.stack((x, y), -1)


def sample_start_and_goal(
    sampler: FreeSpaceSampler,
    map_index: torch.Tensor,
    generator: torch.Generator | None,
    min_goal_distance: float = 0.0,
    max_tries: int = 16,
) -> tuple[torch.Tensor, torch.Tensor]:
    """A start and a goal in free space on each map of ``map_index``, from a :class:`FreeSpaceSampler`.

    Goals closer than ``min_goal_distance`` to their start are redrawn, up to ``max_tries`` times (then
    the last draw is kept, so a cramped map cannot hang a reset).

    Returns:
        ``(start [n, 2], goal [n, 2])`` float32 world coordinates.
    """
    start = sampler.sample(map_index, generator)
    goal = sampler.sample(map_index, generator)
    if min_goal_distance > 0:
        for _ in range(max_tries):
            too_close = torch.linalg.vector_norm(goal - start, dim=-1) < min_goal_distance
            if not bool(too_close.any()):
                break
            redraw = too_close.nonzero(as_tuple=True)[0]
            goal = goal.index_copy(0, redraw, sampler.sample(map_index[redraw], generator))
    return start, goal


def draw_reset_rows(maps: "RobotMaps", sampler: FreeSpaceSampler, rows: torch.Tensor, group: int,
                    generator: torch.Generator | None, min_goal_distance: float = 0.0,
                    heading_dtype: torch.dtype = torch.float32):
    """New episodes for the robots ``rows``: a map from ``maps`` (assigned to them), a start and goal in
    its free space and a heading in [-pi, pi), one draw per ``group`` robots in a row (robots that
    share a map and start). Returns ``(map_index [n], start [n, 2], goal [n, 2], heading [n])`` for
    ``n = len(rows)``.
    """
    draws = rows.numel() // group
    map_index = maps.draw(draws, generator)
    start, goal = sample_start_and_goal(sampler, map_index, generator, min_goal_distance)
    heading = (torch.rand(draws, generator=generator, dtype=heading_dtype) * 2.0 - 1.0) * math.pi
    map_index, start, goal, heading = (x.repeat_interleave(group, 0) for x in (map_index, start, goal, heading))
    maps.assign(rows, map_index)
    return map_index, start, goal, heading
