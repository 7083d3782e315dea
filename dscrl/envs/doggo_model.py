"""The Doggo MuJoCo model: our MJCF robot plus the arena walls and a map's obstacles (section 5).

This module owns everything that turns a map into a compiled ``mujoco.MjModel``:

* :func:`load_robot_spec` reads the robot, floor and sensors from ``dscrl/envs/assets/doggo.xml``;
* :func:`obstacle_primitives` turns a map into static 2-D primitives (cylinders and boxes, each a
  footprint extruded to :data:`OBSTACLE_HEIGHT`). From a ``dscrl.maps.Layout``: a ``Circle`` is a
  cylinder and a ``RotatedRectangle`` a box, both exact; a ``Polygon`` is one thin box along each
  edge (outer face on the edge, so the boundary is exact for convex and star-shaped polygons) plus
  a cylinder inscribed at its centroid that keeps the inside solid. From an obstacle mask alone (a
  pool built from images or ROS maps), each contour of ``cv2.findContours`` is simplified by
  ``cv2.approxPolyDP`` (tolerance one pixel) and treated as a polygon the same way;
* :func:`build_model` adds the four arena walls (their inner faces on the map's extent) to the
  static body ``"obstacles"`` and each obstacle as a static child body of it (geom group 3, the
  group the LiDAR sees), then pads bodies and geoms to fixed counts with invisible padding geoms
  out of every robot's reach, so that every map's model has the same size signature and ``mjData``
  layout and ``mujoco.rollout`` can step robots on different maps in one call;
* :func:`standing_pose` finds the pose the robot settles in under the zero action, used at reset.

Nothing here imports torch; the env (``dscrl/envs/doggo.py``) does the batching.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from importlib import resources

import cv2
import mujoco
import numpy as np

__all__ = [
    "ASSET_PATH",
    "JOINT_NAMES",
    "FOOT_NAMES",
    "OBSTACLE_GROUP",
    "OBSTACLE_HEIGHT",
    "WALL_THICKNESS",
    "Primitive",
    "load_robot_spec",
    "obstacle_primitives",
    "primitives_from_layout",
    "primitives_from_mask",
    "build_model",
    "geom_slots",
    "standing_pose",
]

ASSET_PATH = str(resources.files("dscrl.envs") / "assets" / "doggo.xml")

LEGS = ("fl", "fr", "bl", "br")
#: The 12 actuated joints in actuator order: 4 hip azimuths, 4 hip elevations, 4 ankles.
JOINT_NAMES = tuple(
    [f"hip_azimuth_{leg}" for leg in LEGS] + [f"hip_elevation_{leg}" for leg in LEGS] + [f"ankle_{leg}" for leg in LEGS]
)
FOOT_NAMES = tuple(f"foot_{leg}" for leg in LEGS)

#: Geom group of walls and obstacles: the only group the LiDAR rays see.
OBSTACLE_GROUP = 3
#: Geom group of the padding slots (never drawn, never hit by a ray, never in contact).
UNUSED_GROUP = 5
#: Height of every obstacle and wall, metres (the torso rides at about 0.19 m).
OBSTACLE_HEIGHT = 0.4
WALL_THICKNESS = 0.05
#: Thickness of the boxes that trace a polygon's edges, metres.
EDGE_THICKNESS = 0.03

_OBSTACLE_RGBA = (0.35, 0.45, 0.6, 1.0)
_WALL_RGBA = (0.5, 0.5, 0.5, 1.0)


@dataclass(frozen=True)
class Primitive:
    """A static obstacle geom, as a footprint in the plane extruded to :data:`OBSTACLE_HEIGHT`.

    ``kind`` is ``"cylinder"`` (``half_size = (radius, radius)``) or ``"box"`` (half-sizes along its
    own x and y axes, turned by ``yaw`` radians about z).
    """

    kind: str
    center: tuple[float, float]
    half_size: tuple[float, float]
    yaw: float = 0.0


def load_robot_spec() -> mujoco.MjSpec:
    """A fresh ``MjSpec`` of the robot, floor and sensors (``assets/doggo.xml``), without walls or obstacles."""
    return mujoco.MjSpec.from_file(ASSET_PATH)


def _polygon_primitives(vertices: np.ndarray) -> list[Primitive]:
    """Edge boxes (outer face on each edge) plus an inscribed centroid cylinder for a simple polygon."""
    v = np.asarray(vertices, dtype=np.float64)
    # Orient counter-clockwise so that "inward" is to the left of every edge.
    area2 = float(np.sum(v[:, 0] * np.roll(v[:, 1], -1) - np.roll(v[:, 0], -1) * v[:, 1]))
    if area2 < 0:
        v = v[::-1]
    out = []
    half_t = 0.5 * EDGE_THICKNESS
    for a, b in zip(v, np.roll(v, -1, axis=0)):
        edge = b - a
        length = float(np.hypot(*edge))
        if length < 1e-6:
            continue
        inward = np.array([-edge[1], edge[0]]) / length
        mid = 0.5 * (a + b) + half_t * inward
        out.append(Primitive("box", (float(mid[0]), float(mid[1])), (0.5 * length, half_t), math.atan2(edge[1], edge[0])))
    centroid = v.mean(axis=0)
    # Largest disc around the centroid that stays inside: distance to the nearest edge segment.
    a, b = v, np.roll(v, -1, axis=0)
    edge = b - a
    t = np.clip(((centroid - a) * edge).sum(-1) / np.maximum((edge * edge).sum(-1), 1e-12), 0.0, 1.0)
    inner = float(np.min(np.hypot(*(centroid - (a + t[:, None] * edge)).T)))
    if inner > half_t:
        out.append(Primitive("cylinder", (float(centroid[0]), float(centroid[1])), (inner, inner)))
    return out


def primitives_from_layout(layout) -> list[list[Primitive]]:
    """Static primitives of a ``dscrl.maps.Layout``, one list per obstacle (circle, rotated rectangle, polygon)."""
    out: list[list[Primitive]] = []
    for obstacle in layout.obstacles:
        kind = type(obstacle).__name__
        if kind == "Circle":
            r = float(obstacle.radius)
            out.append([Primitive("cylinder", (float(obstacle.center[0]), float(obstacle.center[1])), (r, r))])
        elif kind == "RotatedRectangle":
            hx, hy = (float(h) for h in obstacle.half_size)
            out.append([Primitive("box", (float(obstacle.center[0]), float(obstacle.center[1])), (hx, hy), float(obstacle.angle))])
        elif kind == "Polygon":
            out.append(_polygon_primitives(np.asarray(obstacle.vertices)))
        else:
            raise ValueError(
                f"unknown obstacle type {kind}: expected dscrl.maps Circle, RotatedRectangle or Polygon"
            )
    return out


def primitives_from_mask(mask: np.ndarray, extent) -> list[list[Primitive]]:
    """Static primitives traced from an obstacle mask ``[H, W]`` (True = obstacle) over ``extent``, one
    list per connected obstacle (outer contour).

    Pixel convention of ``docs/architecture.md``: row 0 is ``y = ymax``, column 0 is ``x = xmin``.
    """
    mask = np.asarray(mask, dtype=bool)
    if mask.ndim != 2:
        raise ValueError(f"mask must be [H, W], got shape {mask.shape}")
    xmin, ymin, xmax, ymax = (float(e) for e in extent)
    height, width = mask.shape
    cell_x, cell_y = (xmax - xmin) / width, (ymax - ymin) / height
    contours, _ = cv2.findContours(mask.astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
    out: list[list[Primitive]] = []
    for contour in contours:
        poly = cv2.approxPolyDP(contour, 1.0, True)[:, 0, :].astype(np.float64)  # (col, row) pixel corners
        if len(poly) < 3:
            x0, y0, w, h = cv2.boundingRect(contour)
            poly = np.array([[x0, y0], [x0 + w, y0], [x0 + w, y0 + h], [x0, y0 + h]], dtype=np.float64)
        else:
            # Contour points are pixel centres of the boundary; grow by half a pixel to cover the cells.
            poly = poly + 0.5
        world = np.stack([xmin + poly[:, 0] * cell_x, ymax - poly[:, 1] * cell_y], axis=-1)
        out.append(_polygon_primitives(world))
    return out


def obstacle_primitives(pool, index: int) -> list[list[Primitive]]:
    """Primitives of map ``index`` of a ``MapPool``: from ``pool.layouts`` when the pool keeps its
    layouts (exact shapes), else traced from ``pool.mask`` (any pool, e.g. one built from images)."""
    layouts = getattr(pool, "layouts", None)
    if layouts is not None and len(layouts) > index and layouts[index] is not None:
        return primitives_from_layout(layouts[index])
    mask = np.asarray(pool.mask[index])
    extent = np.asarray(pool.extent[index], dtype=np.float64)
    return primitives_from_mask(mask, extent)


def _add_box(body, name, center, half_size, yaw, rgba):
    geom = body.add_geom()
    geom.name = name
    geom.type = mujoco.mjtGeom.mjGEOM_BOX
    geom.size = [half_size[0], half_size[1], 0.5 * OBSTACLE_HEIGHT]
    geom.pos = [center[0], center[1], 0.5 * OBSTACLE_HEIGHT]
    geom.quat = [math.cos(0.5 * yaw), 0.0, 0.0, math.sin(0.5 * yaw)]
    geom.rgba = rgba
    return geom


def geom_slots(obstacles: list[list[Primitive]], num_bodies: int) -> int:
    """Obstacle geom slots a map needs in :func:`build_model` with ``num_bodies`` obstacle bodies:
    its primitives, one padding slot per obstacle body it leaves empty, and one spare padding slot
    (so the ``"unused"`` body is never empty either)."""
    return sum(len(group) for group in obstacles) + max(0, int(num_bodies) - len(obstacles)) + 1


def build_model(extent, obstacles: list[list[Primitive]], num_bodies: int | None = None, num_geoms: int | None = None) -> mujoco.MjModel:
    """Compile the robot in an arena of ``extent`` with ``obstacles`` as static geoms.

    Args:
        extent: ``(xmin, ymin, xmax, ymax)`` metres; the walls' inner faces lie on it.
        obstacles: the map's obstacles, each a list of primitives (see :func:`obstacle_primitives`).
        num_bodies: number of obstacle bodies (``"obstacle_<k>"``, one per obstacle, so that the
            broadphase prunes far obstacles by their own bounding boxes); each extra one holds a
            padding slot. Default: ``len(obstacles)``.
        num_geoms: number of obstacle geom slots; the unused ones are padding (group
            :data:`UNUSED_GROUP`, far below the floor, see :func:`_add_padding`), one in each obstacle
            body the map leaves empty and the rest in the body ``"unused"``. Default and minimum:
            :func:`geom_slots`. Models with the same ``num_bodies`` and ``num_geoms`` have the same
            size signature and ``mjData`` layout, so ``mujoco.rollout`` can step them together.

    Returns:
        The compiled model. The walls ``"wall_<side>"`` are geoms of the body ``"obstacles"``, the
        obstacle bodies are its children; the contact sensors count contacts with that subtree.
    """
    xmin, ymin, xmax, ymax = (float(e) for e in extent)
    if not (xmax > xmin and ymax > ymin):
        raise ValueError(f"extent must be (xmin, ymin, xmax, ymax) with xmax > xmin and ymax > ymin, got {extent}")
    bodies = len(obstacles) if num_bodies is None else int(num_bodies)
    if bodies < len(obstacles):
        raise ValueError(f"num_bodies={bodies} is smaller than the {len(obstacles)} obstacles of this map")
    needed = geom_slots(obstacles, bodies)
    geoms = needed if num_geoms is None else int(num_geoms)
    if geoms < needed:
        raise ValueError(f"num_geoms={geoms} is smaller than the {needed} geom slots of this map (its obstacle "
                         f"primitives, one padding slot per unused obstacle body and one spare)")
    spec = load_robot_spec()
    arena = spec.body("obstacles")
    half_t = 0.5 * WALL_THICKNESS
    cx, cy = 0.5 * (xmin + xmax), 0.5 * (ymin + ymax)
    hx, hy = 0.5 * (xmax - xmin) + WALL_THICKNESS, 0.5 * (ymax - ymin)
    walls = {
        "wall_south": ((cx, ymin - half_t), (hx, half_t)),
        "wall_north": ((cx, ymax + half_t), (hx, half_t)),
        "wall_west": ((xmin - half_t, cy), (half_t, hy)),
        "wall_east": ((xmax + half_t, cy), (half_t, hy)),
    }
    for name, (center, half) in walls.items():
        geom = _add_box(arena, name, center, half, 0.0, _WALL_RGBA)
        geom.group = OBSTACLE_GROUP
        geom.contype, geom.conaffinity = 0, 1
    count = 0
    for k in range(bodies):
        body = arena.add_body()
        body.name = f"obstacle_{k}"
        if k >= len(obstacles):  # an obstacle body this map does not use holds one padding slot
            _add_padding(body, f"obstacle_geom_{count}")
            count += 1
        for p in obstacles[k] if k < len(obstacles) else ():
            name = f"obstacle_geom_{count}"
            if p.kind == "cylinder":
                geom = body.add_geom()
                geom.name = name
                geom.type = mujoco.mjtGeom.mjGEOM_CYLINDER
                geom.size = [p.half_size[0], 0.5 * OBSTACLE_HEIGHT, 0.0]
                geom.pos = [p.center[0], p.center[1], 0.5 * OBSTACLE_HEIGHT]
                geom.rgba = _OBSTACLE_RGBA
            elif p.kind == "box":
                geom = _add_box(body, name, p.center, p.half_size, p.yaw, _OBSTACLE_RGBA)
            else:
                raise ValueError(f"unknown primitive kind {p.kind!r}: expected 'cylinder' or 'box'")
            geom.group = OBSTACLE_GROUP
            geom.contype, geom.conaffinity = 0, 1
            count += 1
    unused = spec.worldbody.add_body()
    unused.name = "unused"
    for k in range(count, geoms):
        _add_padding(unused, f"obstacle_geom_{k}")
    return spec.compile()


def _add_padding(body, name: str):
    """A padding slot: a small invisible box far below the floor, outside every ray group.

    It takes part in collisions like an obstacle (contype 0, conaffinity 1) though nothing can reach
    it. Why: MuJoCo's bounding-volume hierarchy, and with it the size of ``mjData``, counts only the
    geoms that can collide, per body. With every body holding at least one such geom and every map
    the same number of them, all maps' models share one ``mjData`` layout, which ``mujoco.rollout``
    needs to step them with the same per-thread data (mujoco 4.2 checks it; older versions did not).
    """
    geom = _add_box(body, name, (0.0, 0.0), (0.01, 0.01), 0.0, (0.0, 0.0, 0.0, 0.0))
    geom.pos = [0.0, 0.0, -10.0]
    geom.group = UNUSED_GROUP
    geom.contype, geom.conaffinity = 0, 1
    return geom


def standing_pose(model: mujoco.MjModel, seconds: float = 2.0) -> np.ndarray:
    """``qpos`` of the robot after ``seconds`` at the zero action from the XML pose, at the origin.

    The env resets robots into this settled pose (moved and turned), so an episode does not start
    with a drop onto the floor.
    """
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    for _ in range(int(round(seconds / model.opt.timestep))):
        mujoco.mj_step(model, data)
    qpos = data.qpos.copy()
    qpos[0:2] = 0.0
    qpos[3:7] = (1.0, 0.0, 0.0, 0.0)
    return qpos
