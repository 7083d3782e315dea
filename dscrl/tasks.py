"""The paper's five navigation tasks (section 5-A) on the TurtleBot3 and Doggo arenas.

:func:`make_task` builds a :class:`Task`: the STL formula of one template of
:mod:`dscrl.stl.templates` over circular regions placed in the preset's arena, with the obstacle
constraint ``& G[0,T] avoid`` appended (eq. 8, the atom ``avoid`` left unbound), and
:meth:`Task.robustness` evaluates ``phi(tau)`` on a batch of plans with ``avoid`` bound to the
signed distance field of each plan's map (eq. 7) minus the robot radius.

Region layout and default horizons (the *why*): every region is a disc of radius 0.2 m
(TurtleBot3, arena 2.42 m) or 0.25 m (Doggo, arena 3 m) whose centre coordinates are within
+-0.6 m / +-0.75 m, so a region is at least 0.41 m from every wall and the robot always fits
around it; discs never overlap. The default horizons (60 steps TurtleBot3, 80 Doggo) are chosen so that a
plan whose consecutive subgoals are only 0.15 m apart (75% of the planner's default
``delta_g = 0.2`` per coordinate) satisfies every task from any start in the arena with room to
spare for detours around obstacles; ``tests/test_tasks.py`` builds such plans from a grid of starts
and checks they satisfy each task. The tightest constraint is the first window of Sequence
(``F[0, T/3]`` of the first region from the farthest corner).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import torch

from dscrl.stl import Atom, F, Formula, Predicate, SDFPredicate, CirclePredicate, templates

__all__ = ["TASK_NAMES", "Region", "Task", "make_task", "TASK_PRESETS"]

TASK_NAMES = ("sequence", "cover", "branch", "loop", "signal")


@dataclass(frozen=True)
class Region:
    """A circular task region: the predicate ``radius - ||x - center||`` named ``name``."""

    name: str
    center: tuple[float, float]
    radius: float

    def predicate(self) -> CirclePredicate:
        return CirclePredicate(self.center, self.radius)


@dataclass(frozen=True)
class _PresetLayout:
    extent: tuple[float, float, float, float]
    robot_radius: float
    region_radius: float
    horizon: int
    scale: float  # region centres below are for the 2.42 m TurtleBot3 arena, scaled by this


TASK_PRESETS = {
    "turtlebot3": _PresetLayout((-1.21, -1.21, 1.21, 1.21), 0.105, 0.2, 60, 1.0),
    # the Doggo's footprint: the disc its feet stay in when standing (dscrl.envs.doggo.ROBOT_RADIUS)
    "doggo": _PresetLayout((-1.5, -1.5, 1.5, 1.5), 0.2, 0.25, 80, 1.5 / 1.21),
}

# Centres in the TurtleBot3 arena (metres). Loop/Signal use the triangle A, B, C with C the
# "lower" region of the Signal task; Y is Signal's final (yellow) region. Branch has a blue
# branch (A, C) and a green branch (B, D) on the two diagonals, as in the paper's figure.
_CENTRES = {
    "sequence": {"A": (-0.45, 0.45), "B": (0.45, 0.45), "C": (0.45, -0.45)},
    "cover": {"A": (-0.45, 0.45), "B": (0.45, 0.45), "C": (0.0, -0.5)},
    "branch": {"A": (-0.5, 0.5), "B": (0.5, 0.5), "C": (0.5, -0.5), "D": (-0.5, -0.5)},
    "loop": {"A": (-0.45, 0.4), "B": (0.45, 0.4), "C": (0.0, -0.45)},
    "signal": {"A": (-0.45, 0.4), "B": (0.45, 0.4), "C": (0.0, -0.45), "Y": (0.6, -0.6)},
}


@dataclass(frozen=True)
class Task:
    """One task: its formula ``phi`` (with ``& G[0,T] avoid``), regions and a satisfying order.

    Attributes:
        name: one of :data:`TASK_NAMES`.
        preset: ``"turtlebot3"`` or ``"doggo"``.
        horizon: T, the plan has T + 1 subgoals ``g_0..g_T``.
        formula: the STL formula; region atoms are bound, ``"avoid"`` is not.
        regions: the task's :class:`Region` list.
        keep_free: ``[(center, radius)]`` discs the layout generator keeps obstacle-free (each
            region grown by the robot radius, so the robot fits inside it).
        ordered_regions: region names in a satisfying visiting order (repeats for Loop/Signal):
            a plan that visits them in this order, the first as soon as it can and the others
            spread evenly over the rest of the horizon, satisfies the task (used by the reward
            machine baseline).
        robot_radius: the preset's robot radius; ``avoid_margin`` is the margin of ``avoid``.
        extent: the arena ``(xmin, ymin, xmax, ymax)``.
    """

    name: str
    preset: str
    horizon: int
    formula: Formula
    regions: list[Region]
    keep_free: list[tuple[tuple[float, float], float]]
    ordered_regions: list[str]
    robot_radius: float
    extent: tuple[float, float, float, float]
    region_predicates: dict[str, Predicate] = field(repr=False, default_factory=dict)

    @property
    def avoid_margin(self) -> float:
        return self.robot_radius

    def avoid_predicate(self, sdf, margin: float | None = None) -> Predicate:
        """The ``avoid`` predicate for ``sdf``: ``dscrl.maps.AvoidObstacles(sdf, margin)`` for a
        ``SignedDistanceField``, ``SDFPredicate(sdf, margin)`` for any other callable
        ``[B, N, 2] -> [B, N]``, or ``sdf`` itself if it already is a predicate."""
        margin = self.robot_radius if margin is None else margin
        if isinstance(sdf, Predicate):
            return sdf
        try:  # maps is a sibling package (it imports stl); import it only when used.
            from dscrl.maps import AvoidObstacles, SignedDistanceField
        except ImportError:  # pragma: no cover - maps absent
            AvoidObstacles = SignedDistanceField = None
        if SignedDistanceField is not None and isinstance(sdf, SignedDistanceField):
            return AvoidObstacles(sdf, margin=margin)
        if not callable(sdf):
            raise ValueError(
                f"sdf must be a dscrl.maps.SignedDistanceField, a callable points [B, N, 2] -> [B, N] "
                f"or a Predicate, got {type(sdf).__name__}"
            )
        return SDFPredicate(sdf, margin=margin)

    def robustness(self, plan: torch.Tensor, sdf, semantics: str = "exact",
                   temperature: float | None = None, margin: float | None = None) -> torch.Tensor:
        """``phi(tau)`` for plans ``[B, T+1, d]`` -> ``[B]``, ``avoid`` bound to ``sdf`` minus
        ``margin`` (default the robot radius). Differentiable in ``plan``.

        Example:
            >>> import torch
            >>> task = make_task("cover", "turtlebot3", horizon=30)
            >>> free_everywhere = lambda points: torch.ones(points.shape[:2])
            >>> plan = torch.zeros(2, 31, 2)                       # staying at the origin
            >>> bool((task.robustness(plan, free_everywhere) < 0).all())   # visits no region
            True
        """
        if not isinstance(plan, torch.Tensor) or plan.dim() != 3 or plan.shape[1] != self.horizon + 1:
            shape = tuple(plan.shape) if isinstance(plan, torch.Tensor) else type(plan).__name__
            raise ValueError(
                f"plan must be [B, T+1, d] with T+1 = {self.horizon + 1} for the {self.name!r} task, got {shape}"
            )
        return self.formula.robustness(
            plan, semantics=semantics, temperature=temperature,
            predicates={"avoid": self.avoid_predicate(sdf, margin)},
        )


def make_task(name: str, preset: str = "turtlebot3", horizon: int | None = None, M: int = 2) -> Task:
    """The task ``name`` (one of :data:`TASK_NAMES`) on ``preset``'s arena.

    ``horizon`` defaults to 60 steps (TurtleBot3) / 80 (Doggo); ``M`` is the number of loops of
    Loop and Signal.

    Example:
        >>> task = make_task("loop", preset="turtlebot3", horizon=50)
        >>> str(task.formula)
        'G[0,25](F[0,25] A & F[0,25] B & F[0,25] C) & G[0,50] avoid'
        >>> [r.name for r in task.regions], task.ordered_regions[:4]
        (['A', 'B', 'C'], ['A', 'B', 'C', 'A'])
    """
    if name not in TASK_NAMES:
        raise ValueError(f"unknown task {name!r}; expected one of {TASK_NAMES}")
    if preset not in TASK_PRESETS:
        raise ValueError(f"unknown preset {preset!r}; expected one of {tuple(TASK_PRESETS)}")
    layout = TASK_PRESETS[preset]
    T = layout.horizon if horizon is None else horizon
    if isinstance(T, bool) or not isinstance(T, int) or T < 3:
        raise ValueError(f"horizon must be an integer number of plan steps >= 3, got {horizon!r}")
    if isinstance(M, bool) or not isinstance(M, int) or not 1 <= M <= T:
        raise ValueError(f"M (number of loops) must be an integer in [1, horizon], got {M!r}")

    regions = [
        Region(n, (round(c[0] * layout.scale, 4), round(c[1] * layout.scale, 4)), layout.region_radius)
        for n, c in _CENTRES[name].items()
    ]
    names = [r.name for r in regions]
    if name == "sequence":
        body = templates.sequence(names, T, avoid="avoid")
        order = names
    elif name == "cover":
        body = templates.cover(names, T, avoid="avoid")
        order = names
    elif name == "branch":
        body = templates.branch([("A", "C"), ("B", "D")], T, avoid="avoid")
        order = ["A", "C"]
    elif name == "loop":
        body = templates.loop(names, T, M, avoid="avoid")
        order = names * (M + 1)
    else:  # signal: loop among A, B, C until C has been visited twice, and visit Y.
        loop_regions = ["A", "B", "C"]
        gap = max(1, T // (2 * M))
        visited_c_twice = F(Atom("C") & F("C", gap, T), 0, T)
        body = templates.signal(loop_regions, visited_c_twice, "Y", T, M, avoid="avoid")
        order = loop_regions * M + ["Y"] + loop_regions
    predicates = {r.name: r.predicate() for r in regions}
    formula = body.bind(predicates)
    keep_free = [(r.center, r.radius + layout.robot_radius) for r in regions]
    return Task(name=name, preset=preset, horizon=T, formula=formula, regions=regions,
                keep_free=keep_free, ordered_regions=list(order), robot_radius=layout.robot_radius,
                extent=layout.extent, region_predicates=predicates)
