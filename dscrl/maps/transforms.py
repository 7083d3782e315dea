"""Pixel <-> world transforms of a map: the transform T of the paper's eq. (9) and its inverse.

This module is the one place of the pixel convention (docs/architecture.md, "Conventions"):
a mask is ``[H, W]``, row 0 is the **top** of the map (``y = ymax``), column 0 the left
(``x = xmin``), and pixel ``(i, j)`` covers the cell whose centre is

    x = xmin + (j + 0.5) * (xmax - xmin) / W,    y = ymax - (i + 0.5) * (ymax - ymin) / H.

Continuous pixel coordinates are used throughout: ``(i, j) = (2.0, 3.0)`` is the centre of pixel
``(2, 3)`` and ``(1.5, 2.5)`` its top-left corner. Everything here works on numpy arrays and on
torch tensors (differentiably), and broadcasts a single extent ``[4]`` or one extent per map
``[B, 4]`` against points ``[B, N, 2]``.
"""

from __future__ import annotations

import functools
import math
from typing import Sequence, Union

import numpy as np
import torch

ArrayLike = Union[np.ndarray, torch.Tensor]

__all__ = [
    "world_to_pixel",
    "pixel_to_world",
    "world_to_grid",
    "grid_affine",
    "pixel_centres",
    "check_extent",
    "cell_size",
    "check_square_cells",
]


def check_extent(extent, name: str = "extent") -> np.ndarray:
    """Validate an extent ``(xmin, ymin, xmax, ymax)`` (or a ``[B, 4]`` batch) and return it as float64 numpy.

    Raises ``ValueError`` naming the problem for a wrong shape, a non-finite value or zero/negative area.
    """
    if isinstance(extent, torch.Tensor):
        arr = extent.detach().cpu().double().numpy()
    else:
        try:
            arr = np.asarray(extent, dtype=np.float64)
        except (TypeError, ValueError) as exc:
            raise ValueError(f"{name} must be numbers (xmin, ymin, xmax, ymax), got {extent!r}") from exc
    if arr.shape[-1:] != (4,) or arr.ndim not in (1, 2):
        raise ValueError(f"{name} must have shape [4] or [B, 4] as (xmin, ymin, xmax, ymax), got shape {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} must be finite, got {arr.tolist()}")
    width = arr[..., 2] - arr[..., 0]
    height = arr[..., 3] - arr[..., 1]
    if np.any(width <= 0) or np.any(height <= 0):
        raise ValueError(
            f"{name} has zero or negative area: (xmin, ymin, xmax, ymax) = {arr.tolist()}, "
            "expected xmax > xmin and ymax > ymin"
        )
    return arr


def _split_extent(extent: ArrayLike, like: ArrayLike):
    """Return xmin, ymin, xmax, ymax shaped to broadcast against ``like[..., 0]``."""
    if isinstance(like, torch.Tensor):
        ext = torch.as_tensor(extent, dtype=like.dtype, device=like.device)
    else:
        ext = np.asarray(extent, dtype=np.result_type(like, np.float64))
    if ext.ndim == 2:
        # One extent per map: [B, 4] against points [B, ..., 2].
        extra = like.ndim - 2
        ext = ext.reshape(ext.shape[0], *([1] * extra), 4)
    return ext[..., 0], ext[..., 1], ext[..., 2], ext[..., 3]


def _stack(a, b, like):
    if isinstance(like, torch.Tensor):
        return torch.stack((a, b), dim=-1)
    return np.stack((a, b), axis=-1)


def world_to_pixel(points: ArrayLike, extent: ArrayLike, shape: Sequence[int]) -> ArrayLike:
    """World ``(x, y)`` -> continuous pixel ``(i, j)`` (row, column); T^{-1} of eq. (9).

    Args:
        points: ``[..., 2]`` world coordinates in metres (numpy or torch).
        extent: ``(xmin, ymin, xmax, ymax)``, or ``[B, 4]`` with points ``[B, ..., 2]``.
        shape: ``(H, W)`` of the mask.

    Returns:
        ``[..., 2]`` continuous ``(i, j)``; integers are pixel centres. Round to get the pixel index.

    Example:
        >>> world_to_pixel(np.array([[-1.0, 1.0]]), (-1, -1, 1, 1), (4, 4))
        array([[-0.5, -0.5]])
    """
    height, width = int(shape[-2]), int(shape[-1])
    xmin, ymin, xmax, ymax = _split_extent(extent, points)
    row = (ymax - points[..., 1]) * (height / (ymax - ymin)) - 0.5
    col = (points[..., 0] - xmin) * (width / (xmax - xmin)) - 0.5
    return _stack(row, col, points)


def pixel_to_world(pixels: ArrayLike, extent: ArrayLike, shape: Sequence[int]) -> ArrayLike:
    """Continuous pixel ``(i, j)`` -> world ``(x, y)``; T of eq. (9). Inverse of :func:`world_to_pixel`.

    Example:
        >>> pixel_to_world(np.array([[0.0, 0.0]]), (-1, -1, 1, 1), (4, 4))
        array([[-0.75,  0.75]])
    """
    height, width = int(shape[-2]), int(shape[-1])
    if not isinstance(pixels, torch.Tensor):
        pixels = np.asarray(pixels, dtype=np.float64)
    xmin, ymin, xmax, ymax = _split_extent(extent, pixels)
    x = xmin + (pixels[..., 1] + 0.5) * ((xmax - xmin) / width)
    y = ymax - (pixels[..., 0] + 0.5) * ((ymax - ymin) / height)
    return _stack(x, y, pixels)


def grid_affine(extent: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """``(scale, offset)`` with ``grid = points * scale + offset`` the grid_sample coordinates of world points.

    ``torch.nn.functional.grid_sample`` (``align_corners=False``) puts ``(-1, -1)`` at the top-left
    corner of the top-left pixel and reads ``(column, row)``, so this is :func:`world_to_pixel`
    rescaled: ``u = 2 (j + 0.5) / W - 1``, ``v = 2 (i + 0.5) / H - 1``, independent of ``H`` and ``W``.
    ``extent [4]`` gives ``[1, 2]`` tensors, ``[B, 4]`` gives ``[B, 1, 2]`` (to broadcast against ``[B, N, 2]``).
    """
    lo, hi = extent[..., :2], extent[..., 2:]
    size = hi - lo
    sign = torch.tensor([1.0, -1.0], dtype=extent.dtype, device=extent.device)
    scale = 2.0 * sign / size
    # u = 2 (x - xmin) / w - 1 and v = 2 (ymax - y) / h - 1.
    anchor = torch.stack((lo[..., 0], hi[..., 1]), dim=-1)
    offset = -anchor * scale - 1.0
    return scale.unsqueeze(-2), offset.unsqueeze(-2)


def world_to_grid(points: torch.Tensor, extent: torch.Tensor) -> torch.Tensor:
    """World ``(x, y)`` -> ``grid_sample`` coordinates (``align_corners=False``); see :func:`grid_affine`.

    ``points [B, N, 2]`` with ``extent [B, 4]``, or ``points [N, 2]`` with ``extent [4]``.
    """
    extent = torch.as_tensor(extent, dtype=points.dtype, device=points.device)
    scale, offset = grid_affine(extent)
    if extent.ndim == 1:
        scale, offset = scale[0], offset[0]
    return torch.addcmul(offset, points, scale)


def pixel_centres(extent, shape: Sequence[int]) -> np.ndarray:
    """World coordinates of every pixel centre, ``[H, W, 2]`` float64 (x, y); read-only, cached."""
    return _pixel_centres(tuple(float(v) for v in extent), (int(shape[-2]), int(shape[-1])))


@functools.lru_cache(maxsize=16)
def _pixel_centres(extent: tuple, shape: tuple) -> np.ndarray:
    height, width = shape
    ii, jj = np.meshgrid(np.arange(height, dtype=np.float64), np.arange(width, dtype=np.float64), indexing="ij")
    centres = pixel_to_world(np.stack((ii, jj), axis=-1), np.asarray(extent, dtype=np.float64), (height, width))
    centres.flags.writeable = False
    return centres


def cell_size(extent, shape: Sequence[int]) -> tuple[float, float]:
    """``(cell width, cell height)`` in metres of one pixel."""
    ext = np.asarray(extent, dtype=np.float64)
    return (float(ext[2] - ext[0]) / int(shape[-1]), float(ext[3] - ext[1]) / int(shape[-2]))


def check_square_cells(extent, shape: Sequence[int], rel_tol: float = 1e-3) -> float:
    """Return the side of a pixel in metres; raise ``ValueError`` when the cells are not square.

    Distances are measured in pixels by the distance transforms, so one pixel must be the same
    length along x and y.
    """
    cw, ch = cell_size(extent, shape)
    if not math.isclose(cw, ch, rel_tol=rel_tol):
        raise ValueError(
            f"pixels must be square: extent {np.asarray(extent).tolist()} over a mask of shape "
            f"{tuple(shape)} gives cells of {cw:.6g} x {ch:.6g} m"
        )
    return 0.5 * (cw + ch)
