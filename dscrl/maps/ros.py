"""ROS ``map_server`` maps: load a PGM/PNG with its YAML into an obstacle mask M and a world extent, and save one.

The YAML gives ``image`` (relative to the YAML file), ``resolution`` (metres per pixel),
``origin`` ``[x, y, yaw]`` (the world pose of the image's lower-left corner), ``negate``,
``occupied_thresh``, ``free_thresh`` and ``mode`` (``trinary`` by default, ``scale`` or ``raw``).
As in ``map_server``, a pixel's occupancy probability is ``(255 - v) / 255`` (``v / 255`` with
``negate: 1``): above ``occupied_thresh`` it is occupied, below ``free_thresh`` free, and unknown in
between. For planning, occupied **and** unknown cells are obstacles (section 4-A-3's mask M). The
image's row 0 is the top of the map, which is the convention of :mod:`dscrl.maps.transforms`, so
the mask is the image itself and ``extent = (x0, y0, x0 + W res, y0 + H res)``.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Optional, Union

import cv2
import numpy as np
import yaml

from .sdf import SignedDistanceField, as_mask_batch
from .transforms import check_extent, check_square_cells

__all__ = ["RosMap", "load_ros_map", "save_ros_map"]

# map_server's grey levels when it saves a map (trinary): free, occupied, unknown.
FREE_VALUE, OCCUPIED_VALUE, UNKNOWN_VALUE = 254, 0, 205


@dataclass(frozen=True)
class RosMap:
    """A loaded map: occupancy classes, the obstacle mask (occupied or unknown) and the world extent.

    Attributes:
        occupied, unknown: ``np.bool_ [H, W]``; free cells are neither.
        extent: ``(xmin, ymin, xmax, ymax)`` in metres.
        resolution: metres per pixel.
    """

    occupied: np.ndarray
    unknown: np.ndarray
    extent: tuple[float, float, float, float]
    resolution: float

    @property
    def mask(self) -> np.ndarray:
        """Obstacle mask M, ``np.bool_ [H, W]``: occupied or unknown."""
        return self.occupied | self.unknown

    @property
    def free(self) -> np.ndarray:
        return ~self.mask

    @property
    def shape(self) -> tuple[int, int]:
        return self.occupied.shape

    @property
    def free_area(self) -> float:
        """Free area in square metres."""
        return float(self.free.sum()) * self.resolution**2

    def sdf(self, method: str = "grid", **kwargs) -> SignedDistanceField:
        """The signed distance field of the mask over the extent."""
        return SignedDistanceField(self.mask, self.extent, method=method, **kwargs)

    def crop_to_arena(self, margin: int = 2) -> "RosMap":
        """The map cut to the bounding box of its free cells plus ``margin`` pixels on each side.

        A SLAM map is mostly unknown around the explored arena; cropping keeps the resolution and
        the world coordinates (the extent shrinks accordingly) and makes the mask small enough for
        the planner's encoder.
        """
        rows, cols = np.nonzero(self.free)
        if rows.size == 0:
            raise ValueError("the map has no free cell: nothing to crop to")
        height, width = self.shape
        r0, r1 = max(rows.min() - margin, 0), min(rows.max() + 1 + margin, height)
        c0, c1 = max(cols.min() - margin, 0), min(cols.max() + 1 + margin, width)
        xmin, _, _, ymax = self.extent
        res = self.resolution
        extent = (xmin + c0 * res, ymax - r1 * res, xmin + c1 * res, ymax - r0 * res)
        return replace(self, occupied=self.occupied[r0:r1, c0:c1].copy(), unknown=self.unknown[r0:r1, c0:c1].copy(), extent=extent)


def _read_yaml(yaml_path: Path) -> dict:
    try:
        with open(yaml_path) as f:
            meta = yaml.safe_load(f)
    except FileNotFoundError:
        raise FileNotFoundError(f"ROS map YAML {yaml_path} does not exist") from None
    if not isinstance(meta, dict):
        raise ValueError(f"{yaml_path} is not a ROS map YAML (a mapping with image, resolution, origin)")
    missing = {"image", "resolution", "origin"} - set(meta)
    if missing:
        raise ValueError(f"{yaml_path} lacks the keys {sorted(missing)} of a ROS map_server YAML")
    return meta


def load_ros_map(yaml_path: Union[str, os.PathLike]) -> RosMap:
    """Load a ROS ``map_server`` map (YAML + PGM/PNG) as a :class:`RosMap`.

    Example:
        >>> import tempfile, os
        >>> from dscrl.maps import Layout, Circle
        >>> folder = tempfile.mkdtemp()
        >>> layout = Layout((-1.0, -1.0, 1.0, 1.0), (Circle((0.0, 0.0), 0.5),))
        >>> m = load_ros_map(save_ros_map(os.path.join(folder, "arena.yaml"), layout, resolution=0.05))
        >>> m.extent, m.mask.shape, round(m.free_area, 2)
        ((-1.0, -1.0, 1.0, 1.0), (40, 40), 3.21)
    """
    yaml_path = Path(yaml_path)
    meta = _read_yaml(yaml_path)
    resolution = float(meta["resolution"])
    if not resolution > 0:
        raise ValueError(f"resolution must be positive metres per pixel, got {meta['resolution']!r}")
    origin = [float(v) for v in meta["origin"]]
    if len(origin) < 2:
        raise ValueError(f"origin must be [x, y, yaw], got {meta['origin']!r}")
    if len(origin) > 2 and not math.isclose(origin[2], 0.0, abs_tol=1e-9):
        raise ValueError(f"origin yaw {origin[2]} is not supported: masks are axis-aligned with the world frame")
    negate = int(meta.get("negate", 0))
    occupied_thresh = float(meta.get("occupied_thresh", 0.65))
    free_thresh = float(meta.get("free_thresh", 0.196))
    mode = str(meta.get("mode", "trinary"))
    if mode not in ("trinary", "scale", "raw"):
        raise ValueError(f"mode must be trinary, scale or raw, got {mode!r}")
    if not 0 <= free_thresh <= occupied_thresh <= 1:
        raise ValueError(f"thresholds must satisfy 0 <= free_thresh <= occupied_thresh <= 1, got {free_thresh}, {occupied_thresh}")

    image_path = Path(meta["image"])
    if not image_path.is_absolute():
        image_path = yaml_path.parent / image_path
    image = cv2.imread(str(image_path), cv2.IMREAD_UNCHANGED)
    if image is None:
        raise ValueError(f"could not read the map image {image_path} named in {yaml_path}")
    alpha_unknown = np.zeros(image.shape[:2], dtype=bool)
    if image.ndim == 3:
        if image.shape[2] == 4:
            alpha_unknown = image[..., 3] == 0
            image = image[..., :3]
        value = image.astype(np.float64).mean(axis=2)  # map_server averages the colour channels
    else:
        value = image.astype(np.float64)
    if image.dtype == np.uint16:
        value = value / 257.0

    if mode == "raw":
        occupied = value >= 100.0 * occupied_thresh
        unknown = (value > 100.0) | ((value > 100.0 * free_thresh) & ~occupied)
        occupied &= value <= 100.0
    else:
        probability = value / 255.0 if negate else (255.0 - value) / 255.0
        occupied = probability > occupied_thresh
        # In trinary mode the middle band is unknown; in scale mode it is a partial occupancy,
        # which for a planner is just as much not-free.
        unknown = (probability >= free_thresh) & ~occupied
    unknown |= alpha_unknown
    occupied &= ~alpha_unknown
    height, width = value.shape
    x0, y0 = origin[0], origin[1]
    extent = (x0, y0, x0 + width * resolution, y0 + height * resolution)
    return RosMap(occupied=occupied, unknown=unknown, extent=extent, resolution=resolution)


def save_ros_map(
    yaml_path: Union[str, os.PathLike],
    mask,
    extent=None,
    unknown: Optional[np.ndarray] = None,
    resolution: Optional[float] = None,
) -> Path:
    """Write a map in ``map_server`` format (trinary PGM + YAML); returns the YAML path.

    Args:
        yaml_path: where the YAML goes; the image is written beside it with the same stem (``.pgm``).
        mask: an obstacle mask ``[H, W]`` (with ``extent``), a :class:`RosMap`, or a
            :class:`~dscrl.maps.layout.Layout` (rasterised at ``resolution`` metres per pixel).
        extent: ``(xmin, ymin, xmax, ymax)`` of the mask; its cells must be square.
        unknown: optional ``[H, W]`` cells to mark unknown (grey 205) instead of occupied.
        resolution: metres per pixel, only for a Layout (default 0.01).
    """
    from .layout import Layout

    if isinstance(mask, RosMap):
        extent, unknown, mask = mask.extent, mask.unknown, mask.occupied
    elif isinstance(mask, Layout):
        res = 0.01 if resolution is None else float(resolution)
        if not res > 0:
            raise ValueError(f"resolution must be positive, got {resolution}")
        width, height = mask.size
        shape = (max(1, round(height / res)), max(1, round(width / res)))
        extent = mask.extent
        mask = mask.rasterize(shape)
    if extent is None:
        raise ValueError("save_ros_map needs the extent of a plain mask")
    arr = np.asarray(mask)
    if arr.ndim != 2:
        raise ValueError(f"mask must be 2-D [H, W], got shape {arr.shape}")
    occupied = as_mask_batch(arr)[0]
    ext = check_extent(extent)
    cell = check_square_cells(ext, occupied.shape)
    image = np.where(occupied, OCCUPIED_VALUE, FREE_VALUE).astype(np.uint8)
    if unknown is not None:
        unknown = np.asarray(unknown, dtype=bool)
        if unknown.shape != occupied.shape:
            raise ValueError(f"unknown has shape {unknown.shape}, expected {occupied.shape}")
        image[unknown & ~occupied] = UNKNOWN_VALUE
    yaml_path = Path(yaml_path)
    image_path = yaml_path.with_suffix(".pgm")
    if not cv2.imwrite(str(image_path), image):
        raise ValueError(f"could not write {image_path}")
    meta = {
        "image": image_path.name,
        "mode": "trinary",
        "resolution": float(cell),
        "origin": [float(ext[0]), float(ext[1]), 0.0],
        "negate": 0,
        "occupied_thresh": 0.65,
        "free_thresh": 0.196,
    }
    with open(yaml_path, "w") as f:
        yaml.safe_dump(meta, f, sort_keys=False)
    return yaml_path
