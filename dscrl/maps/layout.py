"""Map layouts: obstacle shapes, the paper's presets, and a seeded random layout generator.

Section 5 of the paper trains and evaluates on random maps: 10 obstacles in a 2.42 x 2.42 m
arena for TurtleBot3 and 15 obstacles in a 3 x 3 m arena for Doggo. A :class:`Layout` is such a
map in world coordinates (metres, x right, y up, centred on the origin): its extent, its
obstacles (circles, rotated rectangles, irregular polygons) and a start position. It rasterises to
the obstacle mask M of section 4-A-3 (``True`` = obstacle) and renders to a noisy RGB map image.

:class:`LayoutGenerator` samples layouts that keep the start and every task region
(``keep_free``) obstacle-free and mutually reachable for a robot of the preset's radius: the free
space eroded by the robot radius is checked for connectivity with ``cv2.connectedComponents``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from functools import cached_property
from typing import Iterable, Sequence, Union

import cv2
import numpy as np

from .sdf import precise_distance_transform
from .transforms import check_extent, pixel_centres, world_to_pixel

__all__ = [
    "Circle",
    "RotatedRectangle",
    "Polygon",
    "Obstacle",
    "Layout",
    "Preset",
    "PRESETS",
    "LayoutGenerator",
    "box_interior_distance",
]


def box_interior_distance(points: np.ndarray, extent) -> np.ndarray:
    """Signed distance to the arena wall: positive inside the extent, negative outside (metres)."""
    xmin, ymin, xmax, ymax = (float(v) for v in extent)
    x, y = points[..., 0], points[..., 1]
    inside = np.minimum(np.minimum(x - xmin, xmax - x), np.minimum(y - ymin, ymax - y))
    dx = np.maximum(np.maximum(xmin - x, x - xmax), 0.0)
    dy = np.maximum(np.maximum(ymin - y, y - ymax), 0.0)
    return np.where(inside >= 0, inside, -np.hypot(dx, dy))


def _polyline(vertices: np.ndarray, count: int) -> np.ndarray:
    """The vertices plus evenly spread points along the closed polygon's edges."""
    a = vertices
    b = np.concatenate((vertices[1:], vertices[:1]))
    per_edge = max(1, count // len(a))
    t = np.arange(per_edge) / per_edge
    return (a[:, None] + t[None, :, None] * (b - a)[:, None]).reshape(-1, 2)


def _gap(a, outline_a: np.ndarray, b, outline_b: np.ndarray) -> float:
    """Distance between two obstacles (negative when they overlap), from each one's outline
    against the other's exact signed distance; exact at the vertices, within a fraction of a
    percent of the radius along curved sides."""
    return float(min(b.signed_distance(outline_a).min(), a.signed_distance(outline_b).min()))


@dataclass(frozen=True)
class Circle:
    """A disc obstacle of ``radius`` metres around ``center``."""

    center: tuple[float, float]
    radius: float

    @property
    def bounding_radius(self) -> float:
        return float(self.radius)

    def outline(self, count: int = 32) -> np.ndarray:
        """``[count, 2]`` points on the boundary."""
        t = np.linspace(0, 2 * math.pi, count, endpoint=False)
        return np.stack([self.center[0] + self.radius * np.cos(t), self.center[1] + self.radius * np.sin(t)], -1)

    def translated(self, offset) -> "Circle":
        return Circle((self.center[0] + float(offset[0]), self.center[1] + float(offset[1])), self.radius)

    def signed_distance(self, points: np.ndarray) -> np.ndarray:
        """Exact signed distance, negative inside (eq. 7 for this one shape)."""
        p = np.asarray(points, dtype=np.float64)
        return np.hypot(p[..., 0] - self.center[0], p[..., 1] - self.center[1]) - self.radius


@dataclass(frozen=True)
class RotatedRectangle:
    """A rectangle of half-sizes ``half_size = (hx, hy)`` around ``center``, turned by ``angle`` radians."""

    center: tuple[float, float]
    half_size: tuple[float, float]
    angle: float = 0.0

    @property
    def bounding_radius(self) -> float:
        return float(math.hypot(*self.half_size))

    def outline(self, count: int = 32) -> np.ndarray:
        return _polyline(self.vertices(), count)

    def translated(self, offset) -> "RotatedRectangle":
        centre = (self.center[0] + float(offset[0]), self.center[1] + float(offset[1]))
        return RotatedRectangle(centre, self.half_size, self.angle)

    def signed_distance(self, points: np.ndarray) -> np.ndarray:
        p = np.asarray(points, dtype=np.float64)
        c, s = math.cos(self.angle), math.sin(self.angle)
        dx, dy = p[..., 0] - self.center[0], p[..., 1] - self.center[1]
        # Into the rectangle's own frame, then the exact box distance.
        qx = np.abs(c * dx + s * dy) - self.half_size[0]
        qy = np.abs(-s * dx + c * dy) - self.half_size[1]
        outside = np.hypot(np.maximum(qx, 0.0), np.maximum(qy, 0.0))
        inside = np.minimum(np.maximum(qx, qy), 0.0)
        return outside + inside

    def vertices(self) -> np.ndarray:
        c, s = math.cos(self.angle), math.sin(self.angle)
        hx, hy = self.half_size
        local = np.array([[-hx, -hy], [hx, -hy], [hx, hy], [-hx, hy]])
        rot = np.array([[c, -s], [s, c]])
        return local @ rot.T + np.asarray(self.center)


@dataclass(frozen=True)
class Polygon:
    """A simple (non-self-intersecting) polygon obstacle given by its ``vertices`` ``[K, 2]`` in order."""

    vertices: tuple[tuple[float, float], ...]

    @cached_property
    def center(self) -> tuple[float, float]:
        v = np.asarray(self.vertices)
        return (float(v[:, 0].mean()), float(v[:, 1].mean()))

    @cached_property
    def bounding_radius(self) -> float:
        v = np.asarray(self.vertices)
        return float(np.max(np.hypot(v[:, 0] - self.center[0], v[:, 1] - self.center[1])))

    def outline(self, count: int = 32) -> np.ndarray:
        return _polyline(np.asarray(self.vertices, dtype=np.float64), count)

    def translated(self, offset) -> "Polygon":
        return Polygon(tuple((x + float(offset[0]), y + float(offset[1])) for x, y in self.vertices))

    def signed_distance(self, points: np.ndarray) -> np.ndarray:
        p = np.asarray(points, dtype=np.float64)[..., None, :]  # [..., 1, 2]
        a = np.asarray(self.vertices, dtype=np.float64)
        b = np.concatenate((a[1:], a[:1]))
        edge = b - a  # [K, 2]
        rel = p - a  # [..., K, 2]
        t = np.clip((rel * edge).sum(-1) / (edge * edge).sum(-1), 0.0, 1.0)
        nearest = rel - t[..., None] * edge
        dist = np.sqrt((nearest**2).sum(-1)).min(-1)
        return np.where(self.contains(points), -dist, dist)

    def contains(self, points: np.ndarray) -> np.ndarray:
        """Even-odd crossing test: True where a point lies inside the polygon."""
        p = np.asarray(points, dtype=np.float64)[..., None, :]
        a = np.asarray(self.vertices, dtype=np.float64)
        b = np.concatenate((a[1:], a[:1]))
        py = p[..., 1]
        dy = b[:, 1] - a[:, 1]
        crosses = ((a[:, 1] > py) != (b[:, 1] > py)) & (
            p[..., 0] < a[:, 0] + (py - a[:, 1]) * (b[:, 0] - a[:, 0]) / np.where(dy == 0, 1e-300, dy)
        )
        return np.count_nonzero(crosses, axis=-1) % 2 == 1


Obstacle = Union[Circle, RotatedRectangle, Polygon]


def _pixel_window(obstacle, extent, shape):
    """Pixel rows/cols ``[(r0, c0), (r1, c1))`` covering the obstacle's bounding square."""

    cx, cy = obstacle.center
    r = obstacle.bounding_radius
    corners = world_to_pixel(np.array([[cx - r, cy + r], [cx + r, cy - r]]), extent, shape)
    lo = np.clip(np.floor(corners[0]).astype(int), 0, None)
    hi = np.minimum(np.ceil(corners[1]).astype(int) + 1, np.array(shape))
    return (int(lo[0]), int(lo[1])), (int(hi[0]), int(hi[1]))


@dataclass(frozen=True)
class Layout:
    """A map in world coordinates: ``extent`` (xmin, ymin, xmax, ymax), ``obstacles`` and a ``start``.

    Everything outside the extent counts as obstacle (the arena wall).

    Example:
        >>> layout = Layout((-1.0, -1.0, 1.0, 1.0), (Circle((0.0, 0.0), 0.3),), start=(-0.7, -0.7))
        >>> mask = layout.rasterize(64)
        >>> mask.shape, bool(mask[32, 32]), bool(mask[0, 0])
        ((64, 64), True, False)
    """

    extent: tuple[float, float, float, float]
    obstacles: tuple[Obstacle, ...] = ()
    start: tuple[float, float] = (0.0, 0.0)
    robot_radius: float = 0.105

    def __post_init__(self):
        check_extent(self.extent)
        object.__setattr__(self, "extent", tuple(float(v) for v in self.extent))
        object.__setattr__(self, "obstacles", tuple(self.obstacles))
        object.__setattr__(self, "start", (float(self.start[0]), float(self.start[1])))

    @property
    def size(self) -> tuple[float, float]:
        return (self.extent[2] - self.extent[0], self.extent[3] - self.extent[1])

    def shape_for(self, resolution: Union[int, Sequence[int]]) -> tuple[int, int]:
        """``(H, W)`` for ``resolution``: an int is the number of pixels along the longer side."""
        if isinstance(resolution, (int, np.integer)):
            if resolution <= 0:
                raise ValueError(f"resolution must be a positive number of pixels, got {resolution}")
            w, h = self.size
            if math.isclose(w, h):
                return (int(resolution), int(resolution))
            scale = int(resolution) / max(w, h)
            return (max(1, round(h * scale)), max(1, round(w * scale)))
        height, width = (int(v) for v in resolution)
        if height <= 0 or width <= 0:
            raise ValueError(f"resolution must be positive (H, W), got {tuple(resolution)}")
        return (height, width)

    def signed_distance(self, points: np.ndarray, include_wall: bool = True) -> np.ndarray:
        """Analytic signed distance (metres) to the nearest obstacle (and the arena wall).

        Exact wherever obstacles do not overlap; the generator keeps them apart.
        """
        p = np.asarray(points, dtype=np.float64)
        dist = box_interior_distance(p, self.extent) if include_wall else np.full(p.shape[:-1], np.inf)
        for obstacle in self.obstacles:
            dist = np.minimum(dist, obstacle.signed_distance(p))
        return dist

    def rasterize(self, resolution: Union[int, Sequence[int]] = 224) -> np.ndarray:
        """Obstacle mask M, ``np.bool_ [H, W]`` covering exactly the extent; a pixel is an obstacle
        when its centre lies inside an obstacle."""
        shape = self.shape_for(resolution)
        centres = pixel_centres(self.extent, shape)
        mask = np.zeros(shape, dtype=bool)
        for obstacle in self.obstacles:
            # Only the pixels of the obstacle's bounding square need testing.
            (r0, c0), (r1, c1) = _pixel_window(obstacle, self.extent, shape)
            if r1 <= r0 or c1 <= c0:
                continue
            window = centres[r0:r1, c0:c1]
            inside = obstacle.contains(window) if hasattr(obstacle, "contains") else obstacle.signed_distance(window) <= 0.0
            mask[r0:r1, c0:c1] |= inside
        return mask

    def render_image(self, resolution: Union[int, Sequence[int]] = 224, rng=None, **kwargs) -> np.ndarray:
        """RGB map image ``np.uint8 [H, W, 3]`` with lighting gradients, texture and noise.

        See :func:`dscrl.maps.image.render_map_image` for the keyword arguments.
        """
        from .image import render_map_image

        return render_map_image(self.rasterize(resolution), rng=rng, **kwargs)

    def with_start(self, start) -> "Layout":
        return replace(self, start=(float(start[0]), float(start[1])))

    def to_dict(self) -> dict:
        """Plain lists and numbers (safe for ``torch.load(weights_only=True)``, JSON and YAML)."""
        obstacles = []
        for o in self.obstacles:
            if isinstance(o, Circle):
                obstacles.append({"kind": "circle", "center": list(o.center), "radius": o.radius})
            elif isinstance(o, RotatedRectangle):
                obstacles.append({"kind": "rectangle", "center": list(o.center), "half_size": list(o.half_size), "angle": o.angle})
            else:
                obstacles.append({"kind": "polygon", "vertices": [list(v) for v in o.vertices]})
        return {"extent": list(self.extent), "obstacles": obstacles, "start": list(self.start), "robot_radius": self.robot_radius}

    @classmethod
    def from_dict(cls, data: dict) -> "Layout":
        """Inverse of :meth:`to_dict`."""
        obstacles = []
        for o in data["obstacles"]:
            kind = o.get("kind")
            if kind == "circle":
                obstacles.append(Circle(tuple(o["center"]), float(o["radius"])))
            elif kind == "rectangle":
                obstacles.append(RotatedRectangle(tuple(o["center"]), tuple(o["half_size"]), float(o["angle"])))
            elif kind == "polygon":
                obstacles.append(Polygon(tuple(tuple(v) for v in o["vertices"])))
            else:
                raise ValueError(f"unknown obstacle kind {kind!r}: expected circle, rectangle or polygon")
        return cls(tuple(data["extent"]), tuple(obstacles), tuple(data["start"]), float(data.get("robot_radius", 0.105)))


@dataclass(frozen=True)
class Preset:
    """The paper's map settings for one robot (section 5)."""

    name: str
    extent: tuple[float, float, float, float]
    num_obstacles: int
    robot_radius: float
    obstacle_size: tuple[float, float]


PRESETS: dict[str, Preset] = {
    "turtlebot3": Preset("turtlebot3", (-1.21, -1.21, 1.21, 1.21), 10, 0.105, (0.08, 0.2)),
    "doggo": Preset("doggo", (-1.5, -1.5, 1.5, 1.5), 15, 0.15, (0.06, 0.15)),
}


def _free_components(layout: Layout, robot_radius: float, resolution: int):
    """Label the free space eroded by ``robot_radius`` (robot centres that touch nothing)."""
    shape = layout.shape_for(resolution)
    mask = layout.rasterize(shape)
    free = np.pad(~mask, 1, constant_values=False).astype(np.uint8)  # the wall is obstacle
    dist = precise_distance_transform(free)[1:-1, 1:-1]  # the same bits every call (IPP's do not)
    cell = layout.size[0] / shape[1]
    reachable = (dist * cell - 0.5 * cell) > robot_radius
    _, labels = cv2.connectedComponents(reachable.astype(np.uint8), connectivity=8)
    return labels, shape


class LayoutGenerator:
    """Seeded random layouts with the start and task regions free and mutually reachable.

    Args:
        extent: arena ``(xmin, ymin, xmax, ymax)`` in metres.
        num_obstacles: obstacles per layout.
        robot_radius: radius of the robot; the start and ``keep_free`` regions must be reachable by it.
        obstacle_size: ``(min, max)`` of an obstacle's characteristic half-size (circle radius,
            rectangle half-side, polygon mean radius) in metres.
        shapes: any of ``"circle"``, ``"rectangle"``, ``"polygon"``.
        keep_free: ``[(center (x, y), radius), ...]`` discs that must stay obstacle-free (task regions).
        min_clearance: minimal gap between two obstacles and between an obstacle and the wall, in
            metres (default: the robot's diameter, so the robot fits through every gap).
        start_clearance: minimal distance of the start to any obstacle or the wall (default: 1.5 robot radii).
        wall_clearance: minimal gap between an obstacle and the wall (default: half a robot radius, so
            no sliver of free space thinner than a few pixels opens along the wall; such pockets are
            not reachable and the connectivity check keeps the start and regions out of them).
        check_resolution: pixels per side of the connectivity check.
        max_tries: rejection-sampling budget before a ``RuntimeError``.

    Example:
        >>> gen = LayoutGenerator.from_preset("turtlebot3", keep_free=[((0.8, 0.8), 0.2)])
        >>> layout = gen.sample(np.random.default_rng(0))
        >>> len(layout.obstacles), layout.extent
        (10, (-1.21, -1.21, 1.21, 1.21))
    """

    def __init__(
        self,
        extent,
        num_obstacles: int,
        robot_radius: float = 0.105,
        obstacle_size: tuple[float, float] = (0.08, 0.2),
        shapes: Iterable[str] = ("circle", "rectangle", "polygon"),
        keep_free: Sequence = (),
        min_clearance: float | None = None,
        start_clearance: float | None = None,
        wall_clearance: float | None = None,
        check_resolution: int = 128,
        max_tries: int = 200,
    ):
        self.extent = tuple(float(v) for v in check_extent(extent))
        if int(num_obstacles) < 0:
            raise ValueError(f"num_obstacles must be >= 0, got {num_obstacles}")
        self.num_obstacles = int(num_obstacles)
        if robot_radius < 0:
            raise ValueError(f"robot_radius must be >= 0, got {robot_radius}")
        self.robot_radius = float(robot_radius)
        lo, hi = (float(v) for v in obstacle_size)
        if not 0 < lo <= hi:
            raise ValueError(f"obstacle_size must be (min, max) with 0 < min <= max, got {obstacle_size}")
        self.obstacle_size = (lo, hi)
        self.shapes = tuple(shapes)
        unknown = set(self.shapes) - {"circle", "rectangle", "polygon"}
        if not self.shapes or unknown:
            raise ValueError(f"shapes must be a non-empty subset of circle, rectangle, polygon; got {self.shapes}")
        self.keep_free = [((float(c[0]), float(c[1])), float(r)) for c, r in keep_free]
        for center, radius in self.keep_free:
            if box_interior_distance(np.asarray(center), self.extent) < radius:
                raise ValueError(f"keep_free region {center}, radius {radius} is not inside the extent {self.extent}")
        self.min_clearance = 2.0 * self.robot_radius if min_clearance is None else float(min_clearance)
        self.start_clearance = 1.5 * self.robot_radius if start_clearance is None else float(start_clearance)
        self.wall_clearance = 0.5 * self.robot_radius if wall_clearance is None else float(wall_clearance)
        self.check_resolution = int(check_resolution)
        self.max_tries = int(max_tries)

    @classmethod
    def from_preset(cls, name: str, keep_free: Sequence = (), **overrides) -> "LayoutGenerator":
        """Generator of the paper's maps for ``name`` in :data:`PRESETS` (``"turtlebot3"`` or ``"doggo"``)."""
        if name not in PRESETS:
            raise ValueError(f"unknown preset {name!r}; expected one of {sorted(PRESETS)}")
        preset = PRESETS[name]
        kwargs = dict(
            extent=preset.extent,
            num_obstacles=preset.num_obstacles,
            robot_radius=preset.robot_radius,
            obstacle_size=preset.obstacle_size,
            keep_free=keep_free,
        )
        kwargs.update(overrides)
        return cls(**kwargs)

    def _random_obstacle(self, rng: np.random.Generator, center) -> Obstacle:
        kind = self.shapes[rng.integers(len(self.shapes))]
        size = rng.uniform(*self.obstacle_size)
        if kind == "circle":
            return Circle((float(center[0]), float(center[1])), float(size))
        if kind == "rectangle":
            aspect = rng.uniform(0.5, 1.0)
            half = (float(size), float(size * aspect)) if rng.random() < 0.5 else (float(size * aspect), float(size))
            return RotatedRectangle((float(center[0]), float(center[1])), half, float(rng.uniform(0, math.pi)))
        # Irregular polygon: a star-shaped ring of vertices with jittered radii and angles.
        k = int(rng.integers(5, 9))
        angles = np.sort(rng.uniform(0, 2 * math.pi / k, size=k) + np.arange(k) * 2 * math.pi / k)
        radii = size * rng.uniform(0.6, 1.25, size=k)
        verts = np.stack([center[0] + radii * np.cos(angles), center[1] + radii * np.sin(angles)], axis=-1)
        return Polygon(tuple((float(x), float(y)) for x, y in verts))

    def _place_obstacles(self, rng: np.random.Generator) -> list[Obstacle] | None:
        placed: list[Obstacle] = []
        outlines: list[np.ndarray] = []
        lo, hi = np.array(self.extent[:2]), np.array(self.extent[2:])
        keep_c = np.array([c for c, _ in self.keep_free]).reshape(-1, 2)
        keep_r = np.array([r for _, r in self.keep_free])
        for _ in range(30 * max(1, self.num_obstacles)):
            if len(placed) == self.num_obstacles:
                return placed
            shape = self._random_obstacle(rng, (0.0, 0.0))
            outline = shape.outline() - np.asarray(shape.center)
            shape = shape.translated(-np.asarray(shape.center))  # centred on the origin
            # Inside the arena, at least wall_clearance from the wall: narrower gaps would be slivers
            # of free space thinner than a pixel, and closed gaps are fine (reachability decides).
            low = lo + self.wall_clearance - outline.min(0)
            high = hi - self.wall_clearance - outline.max(0)
            if np.any(high <= low):
                continue
            cand = rng.uniform(low, high, size=(32, 2))
            ok = np.ones(len(cand), dtype=bool)
            if len(keep_r):
                # The task regions stay free: the obstacle's distance to each disc centre >= its radius.
                ok &= (shape.signed_distance(keep_c[None] - cand[:, None]) >= keep_r[None]).all(axis=1)
            r = shape.bounding_radius
            for index in np.flatnonzero(ok):
                c = cand[index]
                near = [j for j, o in enumerate(placed)
                        if math.dist(c, o.center) < r + o.bounding_radius + self.min_clearance]
                if not near:
                    break
                moved = shape.translated(c)
                if all(_gap(moved, outline + c, placed[j], outlines[j]) >= self.min_clearance for j in near):
                    break
            else:
                continue
            obstacle = shape.translated(c)
            placed.append(obstacle)
            outlines.append(outline + c)
        return placed if len(placed) == self.num_obstacles else None

    def _connected_start(self, rng: np.random.Generator, layout: Layout) -> tuple[float, float] | None:
        """A start in free space, reachable from every ``keep_free`` centre, or None when there is none.

        Reachability: the free space shrunk by the robot radius (where the robot's centre may be) is
        labelled by ``cv2.connectedComponents``; the keep-free centres must share one component and
        the start is drawn in it (the largest component when there are no regions).
        """
        labels, shape = _free_components(layout, self.robot_radius, self.check_resolution)
        if self.keep_free:
            centres = np.array([c for c, _ in self.keep_free], dtype=np.float64)
            ij = np.clip(np.rint(world_to_pixel(centres, layout.extent, shape)).astype(int), 0, np.array(shape) - 1)
            ids = labels[ij[:, 0], ij[:, 1]]
            if ids[0] == 0 or np.any(ids != ids[0]):
                return None
            component = ids[0]
        else:
            counts = np.bincount(labels.ravel())
            if len(counts) < 2:
                return None
            component = 1 + int(np.argmax(counts[1:]))
        xmin, ymin, xmax, ymax = self.extent
        candidates = rng.uniform((xmin, ymin), (xmax, ymax), size=(512, 2))
        ok = layout.signed_distance(candidates) >= self.start_clearance
        for kc, kr in self.keep_free:
            ok &= np.hypot(candidates[:, 0] - kc[0], candidates[:, 1] - kc[1]) > kr
        ij = np.clip(np.rint(world_to_pixel(candidates, layout.extent, shape)).astype(int), 0, np.array(shape) - 1)
        ok &= labels[ij[:, 0], ij[:, 1]] == component
        if not ok.any():
            return None
        x, y = candidates[np.argmax(ok)]
        return (float(x), float(y))

    def sample(self, rng: np.random.Generator | int | None = None) -> Layout:
        """One random :class:`Layout`; the same ``rng`` state gives the same layout."""
        rng = np.random.default_rng(rng) if not isinstance(rng, np.random.Generator) else rng
        for _ in range(self.max_tries):
            obstacles = self._place_obstacles(rng)
            if obstacles is None:
                continue
            layout = Layout(self.extent, tuple(obstacles), robot_radius=self.robot_radius)
            start = self._connected_start(rng, layout)
            if start is not None:
                return layout.with_start(start)
        raise RuntimeError(
            f"could not place {self.num_obstacles} obstacles of size {self.obstacle_size} with clearance "
            f"{self.min_clearance} in {self.extent} keeping {len(self.keep_free)} regions free after "
            f"{self.max_tries} tries; use fewer or smaller obstacles or a smaller clearance"
        )
