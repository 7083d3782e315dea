"""Top-down RGB rendering of a 2-D robot on its map: obstacles, pose, LiDAR rays, goal and recent path.

One function, :func:`render_top_down`, drawn with OpenCV (no figure, fast enough for videos) in
the world convention of ``docs/architecture.md``: x right, y up, the mask's row 0 at ``ymax``.
Both the TurtleBot3 and the Doggo env use it for ``render()``; any argument but the map may be left out.
"""

from __future__ import annotations

import cv2
import numpy as np

__all__ = ["render_top_down"]

FREE = (245, 245, 245)
OBSTACLE = (60, 60, 60)
ROBOT = (30, 110, 220)
HEADING = (255, 255, 255)
RAY = (250, 160, 40)
GOAL = (40, 170, 60)
PATH = (200, 40, 40)


def render_top_down(
    mask,
    extent,
    position=None,
    heading: float | None = None,
    radius: float = 0.105,
    goal=None,
    goal_radius: float = 0.1,
    ray_angles=None,
    ray_ranges=None,
    path=None,
    size: int = 448,
) -> np.ndarray:
    """RGB ``uint8 [size, size, 3]`` picture of a map with a robot.

    Args:
        mask: ``[H, W]`` bool obstacle mask (True = obstacle). extent: ``(xmin, ymin, xmax, ymax)``.
        position, heading, radius: the robot's disc and heading arrow (world frame, rad, metres).
        goal, goal_radius: the goal disc.
        ray_angles, ray_ranges: LiDAR beams ``[K]`` (world angles, metres) drawn from ``position``.
        path: ``[L, 2]`` recent positions, drawn as a polyline.

    Example:
        >>> img = render_top_down(np.zeros((32, 32), bool), (-1, -1, 1, 1), position=(0, 0), heading=0.0)
        >>> img.shape, img.dtype
        ((448, 448, 3), dtype('uint8'))
    """
    mask = np.asarray(mask, dtype=bool)
    if mask.ndim != 2:
        raise ValueError(f"mask must be [H, W], got shape {mask.shape}")
    xmin, ymin, xmax, ymax = (float(v) for v in np.asarray(extent, dtype=np.float64).reshape(4))
    if not (xmax > xmin and ymax > ymin):
        raise ValueError(f"extent must satisfy xmax > xmin and ymax > ymin, got {(xmin, ymin, xmax, ymax)}")
    image = np.where(mask[..., None], np.array(OBSTACLE, np.uint8), np.array(FREE, np.uint8))
    image = cv2.resize(image, (size, size), interpolation=cv2.INTER_NEAREST)
    shift = 4  # sub-pixel drawing precision of cv2 (fixed point)

    def to_px(point) -> tuple[int, int]:
        x, y = float(point[0]), float(point[1])
        col = (x - xmin) / (xmax - xmin) * size
        row = (ymax - y) / (ymax - ymin) * size
        return int(round(col * (1 << shift))), int(round(row * (1 << shift)))

    scale = size / (xmax - xmin) * (1 << shift)
    if path is not None:
        path = np.asarray(path, dtype=np.float64).reshape(-1, 2)
        if len(path) > 1:
            pts = np.array([to_px(p) for p in path], np.int32).reshape(-1, 1, 2)
            cv2.polylines(image, [pts], False, PATH, 1, cv2.LINE_AA, shift)
    if goal is not None:
        cv2.circle(image, to_px(goal), max(int(goal_radius * scale), 1), GOAL, -1, cv2.LINE_AA, shift)
    if position is not None:
        if ray_angles is not None and ray_ranges is not None:
            for angle, rng in zip(np.asarray(ray_angles).reshape(-1), np.asarray(ray_ranges).reshape(-1)):
                end = (position[0] + rng * np.cos(angle), position[1] + rng * np.sin(angle))
                cv2.line(image, to_px(position), to_px(end), RAY, 1, cv2.LINE_AA, shift)
        cv2.circle(image, to_px(position), max(int(radius * scale), 1), ROBOT, -1, cv2.LINE_AA, shift)
        if heading is not None:
            tip = (position[0] + radius * np.cos(heading), position[1] + radius * np.sin(heading))
            cv2.line(image, to_px(position), to_px(tip), HEADING, 2, cv2.LINE_AA, shift)
    return image
