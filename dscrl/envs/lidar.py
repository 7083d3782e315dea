"""A batched 2-D LiDAR cast against occupancy masks: the TurtleBot3's 36-beam range sensor (paper, section 5).

The LiDAR works on any map a user brings (a generated layout, an image, a ROS map), because it is
computed from the obstacle mask of ``dscrl.maps`` and not from analytic shapes. Outside the map's
extent counts as obstacle (the arena's walls).

To be fast at thousands of robots, the cast is split in two:

* **Build, once per map** (:meth:`PolarRangeTable.from_masks`): for each of ``num_angles`` world
  directions, the mask is resampled (``cv2.warpAffine``) onto a grid rotated so that the direction
  runs along its rows; a running count of the obstacle samples then gives, for every sample, the
  first obstacle ahead (and the last one behind, for the opposite direction) as one gather. The result is warped back onto a ``resolution x resolution`` grid over the extent:
  a table ``[M, resolution, resolution, num_angles]`` (float16, metres) of the range seen from each
  cell centre in each direction.
* **Look-up, every step** (:meth:`PolarRangeTable.ranges`): a robot's beams are the table's
  directions rotated by its heading, so a cast is an integer gather of whole table rows, with the
  heading snapped to the nearest table direction, and a bilinear blend of the four cells around
  the robot (exact for a planar surface), except at shadow edges, where the nearest cell's range
  is taken (a blend of a near and a far surface would be a range to nowhere).

Accuracy: within about one mask pixel of the exact range, except for beams that graze an
obstacle's edge, where any sampled cast flips between hit and miss (tests pin this against
analytic ray-circle and ray-box distances, and against sphere tracing on generated maps).
"""

from __future__ import annotations

import math
import os
import threading
from concurrent.futures import ThreadPoolExecutor

import cv2
import numpy as np
import torch
import torch.nn.functional as F

__all__ = ["PolarRangeTable", "sphere_trace_ranges"]

# OpenCV's warpAffine (opencv-python-headless 5.1.0) is not safe to run from two threads at once
# through its Intel IPP path (OpenCV's default): measured, 3 to 32 of 80 tables of 10 turtlebot3 maps
# built on 2 threads differed from the serial build (up to 1.6 m in a few hundred cells); none with
# the warps taken one at a time, or with IPP off (which would change the tables' bits from the serial
# build the published weights were trained on, so the warps take turns instead).
_WARP_LOCK = threading.Lock()


def usable_cores() -> int:
    """The cores this process may run on (its CPU affinity where the platform has one)."""
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)


def _check_masks_extents(masks, extents) -> tuple[np.ndarray, np.ndarray]:
    masks = masks.detach().cpu().numpy() if isinstance(masks, torch.Tensor) else np.asarray(masks)
    extents = extents.detach().cpu().double().numpy() if isinstance(extents, torch.Tensor) else np.asarray(extents, dtype=np.float64)
    if masks.ndim == 2:
        masks = masks[None]
    if extents.ndim == 1:
        extents = extents[None]
    if masks.ndim != 3:
        raise ValueError(f"masks must be [H, W] or [M, H, W], got shape {masks.shape}")
    if extents.shape != (masks.shape[0], 4):
        raise ValueError(f"extents must be [M, 4] = (xmin, ymin, xmax, ymax) per mask, got shape {extents.shape} for {masks.shape[0]} masks")
    if np.any(extents[:, 2] <= extents[:, 0]) or np.any(extents[:, 3] <= extents[:, 1]):
        raise ValueError(f"extents must have xmax > xmin and ymax > ymin, got {extents.tolist()}")
    return masks.astype(bool), extents


class PolarRangeTable:
    """Per-map table of LiDAR ranges from every cell centre in ``num_angles`` directions.

    Args:
        table: ``[M, R, R, A]`` float16 ranges in metres (direction ``a`` at world angle ``2 pi a / A``).
        extent: ``[M, 4]`` world extents of the maps.
        max_range: ranges are capped at this value (metres).
        num_beams: beams of the LiDAR served (dividing ``A``).

    Example:
        >>> mask = np.zeros((64, 64), bool); mask[:, 40:] = True     # a wall on the right
        >>> table = PolarRangeTable.from_masks(mask, (-1.0, -1.0, 1.0, 1.0), num_angles=36, max_range=3.5)
        >>> r = table.ranges(torch.tensor([0]), torch.zeros(1, 2), torch.zeros(1))
        >>> abs(float(r[0, 0]) - 0.25) < 2.0 / 64                     # straight ahead: wall at x = 0.25, within a pixel
        True
    """

    def __init__(self, table: torch.Tensor, extent: torch.Tensor, max_range: float, num_beams: int = 36):
        if table.ndim != 4 or table.shape[1] != table.shape[2]:
            raise ValueError(f"table must be [M, R, R, A], got shape {tuple(table.shape)}")
        self.num_maps, self.resolution, _, self.num_angles = (int(s) for s in table.shape)
        if int(num_beams) != num_beams or num_beams < 1 or self.num_angles % num_beams:
            raise ValueError(f"num_beams must be a positive integer dividing num_angles={self.num_angles}, got {num_beams!r}")
        self.num_beams = int(num_beams)
        self.spacing = self.num_angles // self.num_beams
        self.extent = extent.to(device=table.device, dtype=torch.float32)
        self.max_range = float(max_range)
        # Stored phase-major: row (cell, phase p) holds directions p, p + spacing, p + 2 spacing, ...,
        # i.e. exactly the beams of a robot whose heading snaps to a direction of phase p, in beam
        # order up to a rotation. A cast then gathers four whole rows (the cells around the robot)
        # instead of 4 x num_beams scattered entries.
        m, r = self.num_maps, self.resolution
        self._rows = (
            table.reshape(m, r, r, self.num_beams, self.spacing).transpose(-1, -2).contiguous()
            .reshape(m * r * r * self.spacing, self.num_beams)
        )
        self._corners = torch.tensor([0, 1, r, r + 1], device=table.device)  # the 2 x 2 cells, flat offsets
        beams = torch.arange(self.num_beams, device=table.device)
        self._beams = beams
        # Row s: entries (s + k) mod num_beams, the beam order of a row rotated by s (an integer
        # remainder per beam per step would cost more than the whole gather).
        self._beam_order = torch.remainder(beams + beams.unsqueeze(-1), self.num_beams)

    @property
    def table(self) -> torch.Tensor:
        """The ranges as ``[M, R, R, A]``: direction ``a`` at world angle ``2 pi a / A``."""
        m, r = self.num_maps, self.resolution
        return self._rows.reshape(m, r, r, self.spacing, self.num_beams).transpose(-1, -2).reshape(m, r, r, self.num_angles)

    @property
    def device(self) -> torch.device:
        return self.table.device

    def to(self, device) -> "PolarRangeTable":
        return PolarRangeTable(self.table.to(device), self.extent.to(device), self.max_range, self.num_beams)

    @classmethod
    def from_masks(
        cls,
        masks,
        extents,
        num_angles: int = 72,
        num_beams: int = 36,
        max_range: float = 3.5,
        resolution: int | None = None,
        oversample: int = 2,
        device=None,
        workers: int | None = None,
    ) -> "PolarRangeTable":
        """Build the table of ``masks [M, H, W]`` (True = obstacle) over ``extents [M, 4]``.

        Args:
            num_angles: directions in the table (even, a multiple of ``num_beams``); beams snap to them.
            num_beams: beams over 360 degrees of the LiDAR the table serves.
            max_range: cap on the ranges, metres.
            resolution: cells per side of the table grid (default: the mask's width).
            oversample: samples per mask pixel along each beam while building (finer = closer hits).
            workers: threads building maps side by side (default: the cores this process may run
                on). NumPy's passes release the GIL and the maps share nothing; OpenCV's warp, which
                is not thread-safe, runs one at a time (about a tenth of a map's build). On a busy
                machine a slow core delays only its own maps (unlike torch's intra-op threads,
                which the run sizes to the free cores).
        """
        masks, extents = _check_masks_extents(masks, extents)
        if int(num_angles) != num_angles or num_angles < 2 or num_angles % 2:
            raise ValueError(f"num_angles must be an even integer >= 2, got {num_angles!r}")
        if not max_range > 0:
            raise ValueError(f"max_range must be > 0 metres, got {max_range!r}")
        num_maps, height, width = masks.shape
        resolution = int(resolution or width)
        if resolution < 2:
            raise ValueError(f"resolution must be >= 2 cells, got {resolution!r}")
        workers = int(workers or usable_cores())
        if workers < 1:
            raise ValueError(f"workers must be >= 1, got {workers!r}")
        out = np.empty((num_maps, resolution, resolution, num_angles), np.float16)

        def build(m: int) -> None:
            out[m] = cls._build_one(masks[m], extents[m], num_angles, max_range, resolution, oversample)

        if workers == 1 or num_maps == 1:
            for m in range(num_maps):
                build(m)
        else:
            with ThreadPoolExecutor(min(workers, num_maps)) as pool:
                list(pool.map(build, range(num_maps)))  # list(): re-raises a worker's error here
        return cls(torch.from_numpy(out).to(device or "cpu"), torch.from_numpy(extents).float(), max_range, num_beams)

    @staticmethod
    def _build_one(mask: np.ndarray, extent: np.ndarray, num_angles: int, max_range: float, resolution: int, oversample: int = 2) -> np.ndarray:
        height, width = mask.shape
        xmin, ymin, xmax, ymax = (float(v) for v in extent)
        cell_x, cell_y = (xmax - xmin) / width, (ymax - ymin) / height
        # Rotated sampling grid: spacing of the finer mask axis, wide enough that every row starts
        # and ends outside the extent (walls), so every beam hits something.
        step = min(cell_x, cell_y) / oversample
        diagonal = math.hypot(xmax - xmin, ymax - ymin)
        size = int(math.ceil(diagonal / step)) + 5
        half = (size - 1) / 2.0
        cx, cy = (xmin + xmax) / 2.0, (ymin + ymax) / 2.0
        occupancy = np.asarray(mask, dtype=bool).astype(np.uint8)  # 0 or 1: the hit count and the bool view below read it so
        src = np.ascontiguousarray(occupancy)
        grid_i, grid_j = np.mgrid[0:resolution, 0:resolution].astype(np.float64)
        table = np.empty((num_angles, resolution, resolution), np.float32)
        half_turn = num_angles // 2
        # Table cell (it, jt) centre as continuous mask pixel coordinates (j, i).
        for a in range(half_turn):
            alpha = 2.0 * math.pi * a / num_angles
            ca, sa = math.cos(alpha), math.sin(alpha)
            # Rotated sample (k, r): world p = c + (k - half) step u + (half - r) step v,
            # u = (cos a, sin a), v = (-sin a, cos a); mask pixel j = (x - xmin)/cell_x - 0.5,
            # i = (ymax - y)/cell_y - 0.5 (the convention of dscrl.maps.transforms).
            to_mask = np.array(
                [
                    [step * ca / cell_x, step * sa / cell_x,
                     (cx - xmin) / cell_x - 0.5 - half * step * ca / cell_x - half * step * sa / cell_x],
                    [-step * sa / cell_y, step * ca / cell_y,
                     (ymax - cy) / cell_y - 0.5 + half * step * sa / cell_y - half * step * ca / cell_y],
                ],
                np.float64,
            )
            # Inverse: table cell (jt, it) -> mask pixel (j, i) -> rotated (k, r).
            table_to_mask = np.array([[width / resolution, 0.0, 0.5 * width / resolution - 0.5],
                                      [0.0, height / resolution, 0.5 * height / resolution - 0.5]])
            mask_to_rot = cv2.invertAffineTransform(to_mask)
            from_table = mask_to_rot[:, :2] @ table_to_mask[:, :2]
            from_table = np.concatenate([from_table, (mask_to_rot[:, :2] @ table_to_mask[:, 2:] + mask_to_rot[:, 2:])], axis=1)
            with _WARP_LOCK:  # about a tenth of a map's build; the NumPy passes below still overlap
                rotated = cv2.warpAffine(
                    src, to_mask, (size, size), flags=cv2.INTER_NEAREST | cv2.WARP_INVERSE_MAP,
                    borderMode=cv2.BORDER_CONSTANT, borderValue=1,
                ).ravel()
            # Every rotated row starts and ends outside the extent (an obstacle), so the first obstacle
            # at or past sample k of row r, and the last one at or before it, lie in row r: with the
            # flat indices of all obstacle samples (sorted) and a running count of them, each is one
            # gather, taken only at the samples the table cells need.
            hits = np.flatnonzero(rotated.view(np.bool_))  # the same 0/1 bytes: NumPy's bool path is ~8x faster
            count = np.cumsum(rotated, dtype=np.int32)
            # Back onto the table grid. Each table cell centre lands at a continuous rotated position
            # (k_f, r_f): take the nearest row and the first sample at or past k_f in the beam's
            # direction (+u; -u for the opposite direction), and measure from k_f itself, so that only
            # the mask's own rasterisation and the half-sample hit estimate remain as error (the
            # surface is half a sample before the first obstacle sample).
            k_f = from_table[0, 0] * grid_j + from_table[0, 1] * grid_i + from_table[0, 2]
            r_f = from_table[1, 0] * grid_j + from_table[1, 1] * grid_i + from_table[1, 2]
            row_start = np.clip(np.rint(r_f), 0, size - 1).astype(np.int64) * size
            at = row_start + np.clip(np.ceil(k_f), 0, size - 1).astype(np.int64)
            ahead = hits[count[at] - rotated[at]] - row_start
            at = row_start + np.clip(np.floor(k_f), 0, size - 1).astype(np.int64)
            behind = hits[count[at] - 1] - row_start
            table[a] = np.clip((ahead - k_f - 0.5) * step, 0.0, max_range)
            table[a + half_turn] = np.clip((k_f - behind - 0.5) * step, 0.0, max_range)
        return table.astype(np.float16).transpose(1, 2, 0)

    def beam_angles(self, heading: torch.Tensor) -> torch.Tensor:
        """World angles ``[N, num_beams]`` (rad) the beams of robots with ``heading [N]`` are cast along.

        The heading snapped to the nearest table direction, plus ``2 pi k / num_beams`` for beam ``k``.
        """
        step = 2.0 * math.pi / self.num_angles
        snapped = torch.round(heading / step) * step
        return snapped.unsqueeze(-1) + self._beams.to(heading.dtype) * (2.0 * math.pi / self.num_beams)

    def ranges(self, map_index: torch.Tensor, position: torch.Tensor, heading: torch.Tensor) -> torch.Tensor:
        """Ranges ``[N, num_beams]`` (metres, capped at ``max_range``) of robots on maps ``map_index [N]``.

        Beam ``k`` points at ``heading + 2 pi k / num_beams`` (beam 0 straight ahead, counter-clockwise),
        cast from ``position [N, 2]`` (world frame); the heading snaps to the nearest table direction.
        """
        extent = self.extent[map_index]
        res = self.resolution
        # Continuous table-cell coordinates of the robot, and the four cell centres around it.
        col_f = ((position[:, 0] - extent[:, 0]) / (extent[:, 2] - extent[:, 0]) * res - 0.5).clamp_(0, res - 1)
        row_f = ((extent[:, 3] - position[:, 1]) / (extent[:, 3] - extent[:, 1]) * res - 0.5).clamp_(0, res - 1)
        col0 = col_f.floor().clamp_(max=res - 2)
        row0 = row_f.floor().clamp_(max=res - 2)
        wc = (col_f - col0).unsqueeze(-1)
        wr = (row_f - row0).unsqueeze(-1)
        # Beams snap to the nearest table direction (at most half a table spacing off), so every
        # range is the range of a real ray; interpolating between directions would blend a hit and a
        # miss at every obstacle edge.
        direction = torch.remainder(torch.round(heading * (self.num_angles / (2.0 * math.pi))).long(), self.num_angles)
        phase = direction % self.spacing
        shift = direction // self.spacing
        top_left = (map_index * res + row0.long()) * res + col0.long()
        rows = (top_left.unsqueeze(-1) + self._corners) * self.spacing + phase.unsqueeze(-1)
        values = self._rows.index_select(0, rows.reshape(-1)).view(-1, 4, self.num_beams).float()
        # Bilinear in position: exact for a planar surface, where the range is linear in position.
        top = torch.lerp(values[:, 0], values[:, 1], wc)
        bottom = torch.lerp(values[:, 2], values[:, 3], wc)
        ranges = torch.lerp(top, bottom, wr)
        # At a shadow edge the four cells see different surfaces and the blend is a range to
        # nowhere: where they disagree by more than 0.2 m and half the nearest range (far beyond a
        # planar surface's slope over one cell), take the nearest cell's range instead.
        v00, v01, v10, v11 = values.unbind(1)
        low = torch.minimum(torch.minimum(v00, v01), torch.minimum(v10, v11))
        high = torch.maximum(torch.maximum(v00, v01), torch.maximum(v10, v11))
        edge = (high - low) > (0.5 * low).clamp_(min=0.2)
        corner = ((wr > 0.5).long() * 2 + (wc > 0.5).long()).unsqueeze(-1).expand(-1, 1, self.num_beams)
        nearest = values.gather(1, corner).squeeze(1)
        ranges = torch.where(edge, nearest, ranges)
        # Rotate the row into beam order: beam k is entry (shift + k) mod num_beams.
        order = self._beam_order[shift]
        return ranges.gather(1, order).clamp_(0.0, self.max_range)


def sphere_trace_ranges(sdf: torch.Tensor, extent: torch.Tensor, map_index: torch.Tensor, position: torch.Tensor,
                        heading: torch.Tensor, num_beams: int = 36, iterations: int = 64, max_range: float = 3.5) -> torch.Tensor:
    """Reference LiDAR cast: sphere tracing on the signed distance fields ``sdf [M, H, W]`` (metres).

    Each iteration steps every ray by the SDF (bilinear ``grid_sample``; the arena box bounds it), so
    a ray never crosses an obstacle and converges on the first surface; ``iterations`` bounds the
    work (12 leaves grazing and long rays short, 64 converges on the preset maps). The fields are
    stacked into one tall image ``[1, 1, M * H, W]`` so robots on different maps share one call.
    Slower than :class:`PolarRangeTable` (which the env uses); kept as its cross-check and as the
    benchmark's baseline. Returns ``[N, num_beams]`` ranges, beam ``k`` at ``heading + 2 pi k / num_beams``.
    """
    n = position.shape[0]
    num_maps, height, width = sdf.shape
    tall = sdf.reshape(1, 1, num_maps * height, width)
    angles = heading[:, None] + torch.arange(num_beams, device=position.device) * (2 * math.pi / num_beams)
    direction = torch.stack((torch.cos(angles), torch.sin(angles)), -1)
    t = torch.zeros(n, num_beams, device=position.device)
    ext = extent[map_index]
    lo, hi = ext[:, None, :2], ext[:, None, 2:]
    row_offset = (map_index.to(torch.float32) * height)[:, None]
    for _ in range(iterations):
        p = position[:, None, :] + t[..., None] * direction
        unit = ((p - lo) / (hi - lo)).clamp(0, 1)
        gx = unit[..., 0] * 2 - 1
        gy = (row_offset + (1 - unit[..., 1]) * height) / (num_maps * height) * 2 - 1  # row 0 is ymax
        grid = torch.stack((gx, gy), -1).unsqueeze(0)
        d = F.grid_sample(tall, grid, align_corners=False, padding_mode="border").view(n, num_beams)
        wall = torch.minimum((p - lo).amin(-1), (hi - p).amin(-1))  # the arena box, negative outside
        d = torch.minimum(d, wall)
        t = (t + d.clamp(min=0)).clamp(max=max_range)
    return t
