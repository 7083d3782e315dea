"""Signed distance fields of obstacle masks: the paper's eqs. (7) and (9), differentiable in torch.

``SDF(g, M) = sign(g) * min_{p in M} ||g - p||`` (eq. 7) is negative inside obstacles, positive in
free space, in metres, and treats everything outside the arena (the map's extent) as obstacle.
:class:`SignedDistanceField` computes it for one mask or a batch of masks behind one interface
with two methods:

- ``method="kdtree"`` is eq. (9): a scikit-learn ``KDTree`` over the obstacle outline pixels
  (``cv2.findContours``) returns the nearest outline pixel ``KDTree_M(T^{-1} g)``, the transform T
  of :mod:`dscrl.maps.transforms` takes it to the world, and the distance ``||T KDTree_M(.) - g||``
  is computed in torch so autograd sees the gradient ``(g - p) / ||g - p||``.
- ``method="grid"`` (the default and the fast path) samples an exact Euclidean distance transform
  (``cv2.distanceTransform`` inside and outside the obstacles) with bilinear interpolation
  (one ``torch.nn.functional.grid_sample`` call for the whole batch).

Outline pixel centres lie half a pixel beyond the rasterised boundary, so both methods take about
half a pixel off the pixel-centre distance (see :func:`signed_distance_grid`); the zero level set
then lies on the cell edges between obstacle and free cells.

Outside the arena: the grid field is continued past its outermost cells by one cell of wall (so
the zero crossing lies on the arena's edge) and beyond that by the L1 distance, so every point
outside is negative and still has a gradient pointing back in. Many queries sample a copy of the
field with that ring built in; few queries on many maps add it analytically (same values, no
copy); :func:`indexed_signed_distance` does the same for rows on maps of a pool, by gathers.
"""

from __future__ import annotations

from typing import Optional, Union

import cv2
import numpy as np
import torch
import torch.nn.functional as F

from .limits import check_map_pixels
from .transforms import check_extent, check_square_cells, grid_affine, pixel_to_world, world_to_pixel

__all__ = ["SignedDistanceField", "as_mask_batch", "signed_distance_grid", "box_signed_distance", "indexed_signed_distance",
           "precise_distance_transform"]

_METHODS = ("grid", "kdtree")


def as_mask_batch(mask, name: str = "mask") -> np.ndarray:
    """Validate an obstacle mask ``[H, W]`` or ``[B, H, W]`` and return it as ``np.bool_ [B, H, W]``.

    Boolean-like means bool, or numbers that are all 0 or 1. Raises ``ValueError`` naming the
    problem for an empty (zero-size) array, a wrong number of dimensions, non-boolean values, and a
    map without a single free cell.
    """
    if isinstance(mask, torch.Tensor):
        arr = mask.detach().cpu().numpy()
    else:
        arr = np.asarray(mask)
    if arr.size == 0:
        raise ValueError(f"{name} is empty (shape {arr.shape}): expected an obstacle mask [H, W] or [B, H, W]")
    if arr.ndim not in (2, 3):
        raise ValueError(f"{name} must be 2-D [H, W] or a batch [B, H, W], got {arr.ndim}-D shape {arr.shape}")
    if arr.dtype != np.bool_:
        if not (np.issubdtype(arr.dtype, np.integer) or np.issubdtype(arr.dtype, np.floating)):
            raise ValueError(f"{name} must be boolean-like (bool or 0/1 numbers), got dtype {arr.dtype}")
        bad = ~((arr == 0) | (arr == 1))
        if bad.any():
            raise ValueError(
                f"{name} must be boolean-like (True/1 = obstacle, False/0 = free), "
                f"but holds other values such as {arr[bad].flat[0]!r} (dtype {arr.dtype})"
            )
        arr = arr.astype(bool)
    if arr.ndim == 2:
        arr = arr[None]
    full = arr.reshape(arr.shape[0], -1).all(axis=1)
    if full.any():
        which = np.flatnonzero(full).tolist()
        raise ValueError(
            f"{name} has no free cell (map index {which} of {arr.shape[0]}): a map needs free space "
            "for the start and the regions"
        )
    return np.ascontiguousarray(arr)


# Half a pixel is the offset from a pixel centre to the cell edge. Inside convex obstacles the
# bilinear interpolation of the (convex) field -depth and the pixel-centre sampling both make the
# depth come out short: on random turtlebot3 layouts the mean signed error inside is +0.2 px with
# an offset of 0.5 (up to +1.05 px at the deepest points), and 0.35 centres it (max 0.9 px). The
# zero crossing then lies 0.07 px into the free cell, on the safe side for obstacle avoidance.
_FREE_OFFSET = 0.5
_INSIDE_OFFSET = 0.35


def precise_distance_transform(image: np.ndarray) -> np.ndarray:
    """``cv2.distanceTransform(image, DIST_L2, DIST_MASK_PRECISE)`` (pixels to the nearest zero pixel,
    float32), the same bits from one call to the next.

    Why not the plain call: with Intel IPP enabled (OpenCV's default) the precise transform runs
    ``ippiTrueDistanceTransform``, whose result depends on the buffers' memory alignment: the same
    mask gave ``sqrt(50)`` as 7.071068 or 7.0710683 from one call to the next, so two runs of the
    same seed trained on different fields and parted at rounding level. OpenCV's own
    implementation is as fast here and rounds every distance correctly (measured: no value other than
    ``float32(sqrt(integer))`` on the TurtleBot3 layouts at 256 px).
    """
    use_ipp = cv2.ipp.useIPP()
    cv2.ipp.setUseIPP(False)
    try:
        return cv2.distanceTransform(image, cv2.DIST_L2, cv2.DIST_MASK_PRECISE)
    finally:
        cv2.ipp.setUseIPP(use_ipp)


def signed_distance_grid(mask: np.ndarray) -> np.ndarray:
    """Signed distance in **pixels** at every pixel centre of one mask ``[H, W]`` (eq. 7 on the grid).

    The map is padded with a ring of obstacle so the arena wall counts as obstacle. Exact
    Euclidean transforms (``cv2.DIST_MASK_PRECISE``) give the distance from each free centre to
    the nearest obstacle centre and from each obstacle centre to the nearest free centre; about
    half a pixel is taken off each so the zero crossing lies on the cell edges.
    """
    # In place where possible (measured peak with the caller's result: 9.3 bytes per pixel, against
    # 23 with float temporaries), so a map at the size limit stays affordable.
    padded = np.pad(mask, 1, constant_values=True).view(np.uint8)
    outside = precise_distance_transform(1 - padded)
    np.subtract(outside, np.float32(_FREE_OFFSET), out=outside)
    if mask.any():
        inside = precise_distance_transform(padded)
        del padded
        np.subtract(np.float32(_INSIDE_OFFSET), inside, out=inside)
        np.copyto(outside[1:-1, 1:-1], inside[1:-1, 1:-1], where=mask)
        del inside
    return np.ascontiguousarray(outside[1:-1, 1:-1])


def box_signed_distance(points: torch.Tensor, extent: torch.Tensor) -> torch.Tensor:
    """Signed distance to the arena wall: positive inside the extent, negative outside (metres).

    ``extent`` is ``[4]`` or ``[B, 4]`` against ``points [B, N, 2]``.
    """
    if extent.ndim == 2:
        extent = extent[:, None, :]
    centre = 0.5 * (extent[..., :2] + extent[..., 2:])
    half = 0.5 * (extent[..., 2:] - extent[..., :2])
    q = (points - centre).abs() - half
    # vector_norm has a zero subgradient at 0, so points inside get no NaN from the outside branch.
    outside = torch.linalg.vector_norm(q.clamp_min(0.0), dim=-1)
    inside = q.amax(dim=-1).clamp_max(0.0)
    return -(outside + inside)


def indexed_signed_distance(
    field: torch.Tensor, extent: torch.Tensor, map_index: torch.Tensor, points: torch.Tensor
) -> torch.Tensor:
    """Signed distance of ``points [n, K, 2]`` (or ``[n, 2]``), row ``r`` on map ``map_index[r]`` of a
    stack of fields ``[M, H, W]`` with extents ``[M, 4]``, without copying any field.

    The same values as ``SignedDistanceField.from_field(field[map_index], extent[map_index])(points)``
    (bilinear inside, the wall ring and its continuation outside), read with four gathers from the
    flat field: the way to query a pool of maps with thousands of rows on few distinct maps.
    """
    squeeze = points.ndim == 2
    if squeeze:
        points = points.unsqueeze(1)
    num_maps, height, width = field.shape
    points = points.to(dtype=field.dtype, device=field.device)
    map_index = map_index.to(device=field.device, dtype=torch.long)
    ext = extent.to(dtype=field.dtype, device=field.device)[map_index].unsqueeze(1)  # [n, 1, 4]
    # Continuous (row, col) of dscrl.maps.transforms.world_to_pixel, inlined for the gathers.
    col = (points[..., 0] - ext[..., 0]) * (width / (ext[..., 2] - ext[..., 0])) - 0.5
    row = (ext[..., 3] - points[..., 1]) * (height / (ext[..., 3] - ext[..., 1])) - 0.5
    col_c = col.clamp(0, width - 1)
    row_c = row.clamp(0, height - 1)
    # nan_to_num: a NaN point reads cell 0 (its value is NaN anyway, through wc, wr and the wall term)
    # instead of gathering at index -2**63.
    col0 = col_c.detach().floor().nan_to_num_(0.0).clamp_(max=max(width - 2, 0))
    row0 = row_c.detach().floor().nan_to_num_(0.0).clamp_(max=max(height - 2, 0))
    wc, wr = col_c - col0, row_c - row0
    flat = field.reshape(-1)
    base = (map_index[:, None] * height + row0.long()) * width + col0.long()
    step_c = 1 if width > 1 else 0
    step_r = width if height > 1 else 0
    top = torch.lerp(flat[base], flat[base + step_c], wc)
    bottom = torch.lerp(flat[base + step_r], flat[base + step_r + step_c], wc)
    sampled = torch.lerp(top, bottom, wr)
    # The wall ring: one cell of slope 1 past the outermost centres, flat for half a cell, then L1.
    beyond_c = torch.maximum(-col, col - (width - 1))
    beyond_r = torch.maximum(-row, row - (height - 1))
    cell_x = (ext[..., 2] - ext[..., 0]) / width
    cell_y = (ext[..., 3] - ext[..., 1]) / height
    fall_c = beyond_c.clamp(0.0, 1.0) + (beyond_c - 1.5).clamp_min(0.0)
    fall_r = beyond_r.clamp(0.0, 1.0) + (beyond_r - 1.5).clamp_min(0.0)
    out = sampled - fall_c * cell_x - fall_r * cell_y
    return out[:, 0] if squeeze else out


def _outline_points(mask: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Outline pixels (row, col) of the obstacles and of the free space, via ``cv2.findContours``.

    The obstacle outline (obstacle cells next to free cells, the wall ring included) is what a
    free query is nearest to; the free outline is what an obstacle query is nearest to.
    """
    padded = np.pad(mask, 1, constant_values=True).astype(np.uint8)
    outlines = []
    for image in (padded, 1 - padded):
        contours, _ = cv2.findContours(image, cv2.RETR_LIST, cv2.CHAIN_APPROX_NONE)
        if contours:
            xy = np.concatenate([c.reshape(-1, 2) for c in contours], axis=0)
            rc = np.unique(xy[:, ::-1], axis=0).astype(np.float64) - 1.0  # back to unpadded (row, col)
        else:
            rc = np.zeros((0, 2))
        outlines.append(rc)
    return outlines[0], outlines[1]


class SignedDistanceField:
    """Differentiable signed distance field of one or a batch of obstacle masks (eqs. 7 and 9).

    Args:
        mask: obstacle mask ``[H, W]`` or ``[B, H, W]``, True = obstacle, covering exactly ``extent``.
        extent: ``(xmin, ymin, xmax, ymax)`` in metres, or ``[B, 4]`` (one per map).
        method: ``"grid"`` (bilinear on an exact distance transform; fast) or ``"kdtree"`` (eq. 9).
        dtype, device: of :attr:`field` and of the results.
        check_finite: raise ``ValueError`` on NaN queries (one host sync per call; turn off in hot loops
            that already guarantee finite points: a NaN query then gives NaN).
        max_pixels: the most pixels one map may have (default 2**26 or ``$DSCRL_MAX_MAP_PIXELS``; see
            :mod:`dscrl.maps.limits`): the field peaks at about 10 bytes per pixel to build.

    Calling it on points gives the signed distance in metres:

    - ``points [B, N, 2]`` against a batch of B maps: row b against map b -> ``[B, N]``;
    - ``points [..., 2]`` against a single map -> ``points.shape[:-1]``;
    - ``points [N, 2]`` against B maps: every map at the same points -> ``[B, N]`` (one point ``[2]`` -> ``[B]``).

    Example:
        >>> mask = np.zeros((64, 64), dtype=bool); mask[24:40, 24:40] = True
        >>> sdf = SignedDistanceField(mask, (-1.0, -1.0, 1.0, 1.0))
        >>> d = sdf(torch.tensor([[0.1, 0.0], [0.9, 0.0], [2.0, 0.0]]))   # inside, free, beyond the wall
        >>> [round(v, 2) for v in d.tolist()]     # 0.15 m deep, 0.1 m from the wall, ~1 m outside
        [-0.15, 0.1, -0.98]
    """

    def __init__(
        self,
        mask,
        extent,
        method: str = "grid",
        dtype: torch.dtype = torch.float32,
        device: Union[str, torch.device, None] = None,
        check_finite: bool = True,
        max_pixels: Optional[int] = None,
    ):
        if method not in _METHODS:
            raise ValueError(f"method must be one of {_METHODS}, got {method!r}")
        masks = as_mask_batch(mask)
        batch, height, width = masks.shape
        extents = check_extent(extent)
        if extents.ndim == 1:
            extents = np.repeat(extents[None], batch, axis=0)
        elif extents.shape[0] != batch:
            raise ValueError(f"extent has {extents.shape[0]} rows but mask has {batch} maps; expected [{batch}, 4] or [4]")
        cells = np.array([check_square_cells(e, (height, width)) for e in extents])
        check_map_pixels(height, width, what=f"the mask ({batch} map{'s' if batch > 1 else ''})", max_pixels=max_pixels)
        field = np.empty((batch, height, width), dtype=np.float32)
        for b, m in enumerate(masks):
            field[b] = signed_distance_grid(m)
            field[b] *= np.float32(cells[b])
        self.method = method
        self.check_finite = check_finite
        self._mask = torch.from_numpy(masks).to(device)
        self._set(
            torch.from_numpy(field).to(device=device, dtype=dtype),
            torch.as_tensor(np.ascontiguousarray(extents), dtype=dtype, device=device),
        )
        self._trees = None
        if method == "kdtree":
            self._build_trees(masks, extents)

    def _set(self, field: torch.Tensor, extent: torch.Tensor) -> None:
        """Store the field, its extent and the grid transform; the wall ring is built lazily."""
        self.extent = extent
        self._field = field
        height, width = field.shape[-2:]
        size = extent[:, 2:] - extent[:, :2]
        # Cell sizes (x, y) and pixels per grid unit, [B, 1, 2], for the wall continuation.
        self._cells = (size / torch.tensor((width, height), dtype=extent.dtype, device=extent.device)).unsqueeze(1)
        self._pixels_per_unit = torch.tensor((0.5 * width, 0.5 * height), dtype=extent.dtype, device=extent.device)
        self._scale, self._offset = grid_affine(extent)
        self._ringed = None
        self._map_index = None

    def _ringed_field(self) -> torch.Tensor:
        """``[B, 1, H + 2, W + 2]``: the field with one ring of wall around it (the edge value
        continued one cell outward), so one ``grid_sample`` covers the wall band too."""
        if self._ringed is None:
            field = self._field
            ringed = F.pad(field.unsqueeze(1), (1, 1, 1, 1), mode="replicate")
            cell_x, cell_y = self._cells[:, 0, 0, None], self._cells[:, 0, 1, None]
            ringed[:, 0, 0, :] -= cell_y
            ringed[:, 0, -1, :] -= cell_y
            ringed[:, 0, :, 0] -= cell_x
            ringed[:, 0, :, -1] -= cell_x
            cells = self._cells[:, 0]
            ringed_extent = torch.cat((self.extent[:, :2] - cells, self.extent[:, 2:] + cells), dim=-1)
            self._ringed_scale, self._ringed_offset = grid_affine(ringed_extent)
            # Metres per grid unit of the ringed field, [B, 1, 2].
            self._ringed_half_size = (0.5 * (ringed_extent[:, 2:] - ringed_extent[:, :2])).unsqueeze(1)
            self._ringed = ringed.contiguous()
        return self._ringed

    @property
    def field(self) -> torch.Tensor:
        """Signed distance at every pixel centre, metres, ``[B, H, W]``."""
        if self._field is None:  # a view into a pool (from_pool): materialised on first use only
            self._field = self._pool_field[self._map_index]
        return self._field

    # -- construction ----------------------------------------------------------------------------

    @classmethod
    def from_field(cls, field, extent, check_finite: bool = True) -> "SignedDistanceField":
        """Rebuild a grid-method field from precomputed signed distances ``[H, W]`` or ``[B, H, W]`` (metres),
        e.g. ``td["map", "sdf"]`` and ``td["map", "extent"]``. No distance transform is run."""
        field = torch.as_tensor(field)
        if field.numel() == 0:
            raise ValueError(f"field is empty (shape {tuple(field.shape)}): expected [H, W] or [B, H, W]")
        if field.ndim == 2:
            field = field[None]
        if field.ndim != 3:
            raise ValueError(f"field must be [H, W] or [B, H, W], got shape {tuple(field.shape)}")
        if not field.is_floating_point():
            field = field.float()
        extent = torch.as_tensor(extent, dtype=field.dtype, device=field.device)
        check_extent(extent)
        if extent.ndim == 1:
            extent = extent.expand(field.shape[0], 4)
        if extent.shape[0] != field.shape[0]:
            raise ValueError(f"extent has {extent.shape[0]} rows but field has {field.shape[0]} maps")
        self = cls.__new__(cls)
        self.method = "grid"
        self.check_finite = check_finite
        self._mask = None
        self._set(field, extent.contiguous())
        self._trees = None
        return self

    @classmethod
    def from_pool(cls, field: torch.Tensor, extent: torch.Tensor, map_index, check_finite: bool = True) -> "SignedDistanceField":
        """Grid-method field over maps ``map_index [B]`` of a stack ``field [M, H, W]``, ``extent [M, 4]``
        (a :class:`~dscrl.maps.MapPool`'s), without copying any field: queries read the stack with
        :func:`indexed_signed_distance` (the same values as :meth:`from_field` on ``field[map_index]``);
        :attr:`field` is gathered only if someone asks for it."""
        map_index = torch.as_tensor(map_index, dtype=torch.long, device=field.device).reshape(-1)
        self = cls.__new__(cls)
        self.method = "grid"
        self.check_finite = check_finite
        self._mask = None
        self._trees = None
        self._ringed = None
        self._field = None
        self._pool_field = field
        self._pool_extent = extent
        self._map_index = map_index
        self.extent = extent[map_index]
        return self

    def _build_trees(self, masks: np.ndarray, extents: np.ndarray) -> None:
        from sklearn.neighbors import KDTree

        self._trees = []
        shape = masks.shape[1:]
        for m, ext in zip(masks, extents):
            obstacle_rc, free_rc = _outline_points(m)
            trees = []
            for rc in (obstacle_rc, free_rc):
                # The KD-tree lives in pixel space (eq. 9 queries T^{-1} g); the hit goes back through T.
                world = pixel_to_world(rc, ext, shape) if len(rc) else rc
                trees.append((KDTree(rc) if len(rc) else None, world))
            self._trees.append(trees)

    # -- properties ------------------------------------------------------------------------------

    @property
    def batch_size(self) -> int:
        return self._map_index.numel() if self._map_index is not None else self._field.shape[0]

    @property
    def shape(self) -> tuple[int, int]:
        return tuple((self._pool_field if self._map_index is not None else self._field).shape[-2:])

    @property
    def mask(self) -> torch.Tensor:
        """Obstacle mask ``[B, H, W]`` bool (from the field when built by :meth:`from_field`)."""
        return self._mask if self._mask is not None else self.field < 0

    @property
    def cell_size(self) -> torch.Tensor:
        """Side of a pixel in metres, ``[B]``."""
        return (self.extent[:, 2] - self.extent[:, 0]) / self.shape[-1]

    def to(self, *args, **kwargs) -> "SignedDistanceField":
        """A copy with :attr:`field` and :attr:`extent` moved/cast like ``torch.Tensor.to``."""
        other = self.__class__.__new__(self.__class__)
        other.__dict__.update(self.__dict__)
        if self._map_index is not None:
            pool_field = self._pool_field.to(*args, **kwargs)
            return SignedDistanceField.from_pool(
                pool_field, self._pool_extent.to(*args, **kwargs), self._map_index.to(pool_field.device), self.check_finite
            )
        other._set(self.field.to(*args, **kwargs), self.extent.to(*args, **kwargs))
        if self._mask is not None:
            other._mask = self._mask.to(device=other.field.device)
        return other

    def __getitem__(self, index) -> "SignedDistanceField":
        """The fields of the maps selected by ``index`` (an int, slice, or index tensor)."""
        if isinstance(index, int):
            index = slice(index, index + 1 if index != -1 else None)
        if self._map_index is not None:
            return SignedDistanceField.from_pool(self._pool_field, self._pool_extent, self._map_index[index], self.check_finite)
        other = self.__class__.__new__(self.__class__)
        other.__dict__.update(self.__dict__)
        other._set(self.field[index], self.extent[index])
        if self._mask is not None:
            other._mask = self._mask[torch.as_tensor(index).cpu() if isinstance(index, torch.Tensor) else index]
        if self._trees is not None:
            picked = np.arange(len(self._trees))[index.cpu().numpy() if isinstance(index, torch.Tensor) else index]
            other._trees = [self._trees[i] for i in np.atleast_1d(picked)]
        return other

    def __len__(self) -> int:
        return self.batch_size

    def __repr__(self) -> str:
        return (
            f"SignedDistanceField(method={self.method!r}, batch={self.batch_size}, shape={self.shape}, "
            f"dtype={self.extent.dtype}, device={self.extent.device})"
        )

    # -- queries ---------------------------------------------------------------------------------

    def _batched(self, points: torch.Tensor) -> tuple[torch.Tensor, tuple[int, ...]]:
        """Arrange ``points`` as ``[B, N, 2]`` against the B maps; return them and the output shape."""
        if points.ndim < 1 or points.shape[-1] != 2:
            raise ValueError(f"points must be [..., 2] world (x, y), got shape {tuple(points.shape)}")
        batch = self.batch_size
        if batch == 1:
            return points.reshape(1, -1, 2), tuple(points.shape[:-1])
        if points.ndim == 1:  # one point, shared by every map
            return points.reshape(1, 1, 2).expand(batch, 1, 2), (batch,)
        if points.ndim == 2:
            return points.unsqueeze(0).expand(batch, -1, -1), (batch, points.shape[0])
        if points.shape[0] != batch:
            raise ValueError(
                f"points of shape {tuple(points.shape)} against {batch} maps: expected [{batch}, N, 2] "
                "(one row per map) or [N, 2] (shared)"
            )
        return points.reshape(batch, -1, 2), tuple(points.shape[:-1])

    def __call__(self, points: torch.Tensor) -> torch.Tensor:
        """Signed distance in metres at world ``points``; differentiable in ``points``.

        ``points`` are real numbers ``[..., 2]`` (integers are cast; bool, complex or a scalar are
        refused with a ``TypeError``/``ValueError`` naming them); no points (``[0, 2]``) give an empty
        result. With ``check_finite=False`` a NaN point gives NaN, never a finite distance.
        """
        if not isinstance(points, torch.Tensor):
            try:
                points = torch.as_tensor(points)
            except (TypeError, ValueError, RuntimeError):
                raise TypeError(f"points must be real numbers [..., 2] (world x, y), got {points!r:.80}") from None
        if not points.is_floating_point():
            if points.dtype == torch.bool or points.is_complex():
                raise TypeError(f"points must be real numbers [..., 2] (world x, y), got dtype {points.dtype}")
            points = points.to(self.extent.dtype)
        if points.ndim < 1 or points.shape[-1] != 2:
            raise ValueError(f"points must be [..., 2] world (x, y), got shape {tuple(points.shape)}")
        # One reduction, no full-size temporary: a NaN or inf anywhere makes the sum non-finite.
        if self.check_finite and not torch.isfinite(points.sum()):
            bad = ~torch.isfinite(points).all(-1)
            if bad.any():
                kind = "NaN" if torch.isnan(points).any() else "inf"
                raise ValueError(
                    f"points contain {kind} ({int(bad.sum())} of {bad.numel()} queries, first at index "
                    f"{tuple(int(v) for v in bad.nonzero()[0])}): expected finite world coordinates"
                )
        flat, out_shape = self._batched(points)
        if flat.shape[1] == 0:
            return points.new_zeros(out_shape, dtype=points.dtype) + points.sum() * 0  # empty, keeps the graph
        if self._map_index is not None:
            dist = indexed_signed_distance(self._pool_field, self._pool_extent, self._map_index, flat)
        elif self.method == "grid":
            dist = self._grid(flat)
        else:
            dist = self._kdtree(flat)
        return dist.reshape(out_shape)

    def _grid(self, points: torch.Tensor) -> torch.Tensor:
        """Bilinear field with the wall continued outward by the distance past the outermost cell
        centres: one cell of linear fall (the wall ring), flat for half a cell, then L1 distance.

        Two equal ways to compute it: many queries sample a copy of the field with the ring built
        in (one ``grid_sample`` and nothing else for points inside); few queries on many maps
        (a loss over a batch of plans) skip that copy and add the ring term analytically.
        """
        points = points.to(device=self._field.device, dtype=self._field.dtype)
        if self._ringed is not None or 4 * points.shape[0] * points.shape[1] >= self._field.numel():
            return self._grid_ringed(points)
        grid = torch.addcmul(self._offset, points, self._scale)  # [B, N, 2] in grid_sample units
        sampled = F.grid_sample(
            self._field.unsqueeze(1), grid.unsqueeze(2), mode="bilinear", padding_mode="border", align_corners=False
        )[:, 0, :, 0]
        low, high = torch.aminmax(grid)
        inner = 1.0 - 1.0 / max(self._field.shape[-2:])
        if not (low >= -inner and high <= inner):  # also true when a query is NaN (aminmax gives NaN)
            # Pixels beyond the outermost centre, per axis; the ring is one cell of slope 1.
            beyond = (grid.abs() - 1.0) * self._pixels_per_unit + 0.5
            fall = beyond.clamp(0.0, 1.0) + (beyond - 1.5).clamp_min(0.0)
            sampled = sampled - (fall * self._cells).sum(-1)  # NaN where a coordinate is NaN
        return sampled

    def _grid_ringed(self, points: torch.Tensor) -> torch.Tensor:
        ringed = self._ringed_field()
        grid = torch.addcmul(self._ringed_offset, points, self._ringed_scale)
        sampled = F.grid_sample(ringed, grid.unsqueeze(2), mode="bilinear", padding_mode="border", align_corners=False)[
            :, 0, :, 0
        ]
        # Beyond the ring the border value is continued by the L1 distance past it; one cheap
        # reduction tells whether any query is out there (usually none is).
        low, high = torch.aminmax(grid)
        if not (low >= -1.0 and high <= 1.0):  # also true when a query is NaN (aminmax gives NaN)
            beyond = grid.abs().sub_(1.0).clamp_(min=0.0)  # clamp keeps NaN: NaN where a coordinate is NaN
            sampled = sampled - (beyond * self._ringed_half_size).sum(-1)
        return sampled

    def _kdtree(self, points: torch.Tensor) -> torch.Tensor:
        points = points.to(dtype=self.field.dtype)
        device = points.device
        shape = self.shape
        extent_np = self.extent.detach().cpu().double().numpy()
        query = points.detach().cpu().double().numpy()
        # sign(g): from the bilinear field, so it is right everywhere except within half a pixel of
        # the boundary (the nearest pixel's mask value can be wrong up to half a diagonal away).
        with torch.no_grad():
            in_obstacle_all = (self._grid(points.detach().to(self.field.device)) < 0).cpu().numpy()
        # Non-finite queries (only with check_finite=False) skip the trees: NaN stays NaN, and an
        # infinite one is far outside, where the wall distance below is the answer.
        finite = np.isfinite(query).all(-1)
        nearest = np.full_like(query, np.nan)
        for b, ((obstacle_tree, obstacle_world), (free_tree, free_world)) in enumerate(self._trees):
            ij = world_to_pixel(query[b], extent_np[b], shape)
            in_obstacle = in_obstacle_all[b]
            for tree, world, which in ((obstacle_tree, obstacle_world, ~in_obstacle & finite[b]),
                                       (free_tree, free_world, in_obstacle & finite[b])):
                if which.any():
                    # Eq. (9): nearest outline pixel of T^{-1} g, mapped back to the world by T.
                    _, idx = tree.query(ij[which], k=1)
                    nearest[b, which] = world[idx[:, 0]]
        target = torch.from_numpy(nearest).to(device=device, dtype=points.dtype)
        sign = 1.0 - 2.0 * torch.from_numpy(in_obstacle_all).to(device=device, dtype=points.dtype)
        # Autograd sees ||g - p|| with p fixed: the gradient is (g - p) / ||g - p||.
        dist = torch.linalg.vector_norm(points - target, dim=-1)
        half_cell = 0.5 * self.cell_size.to(device=device, dtype=points.dtype)[:, None]
        # Outside the arena everything is obstacle: the wall distance bounds the outline distance.
        wall = box_signed_distance(points, self.extent.to(device))
        out = torch.minimum(sign * (dist - half_cell), wall)
        if not finite.all():
            infinite = torch.from_numpy(~finite & ~np.isnan(query).any(-1)).to(device)
            out = torch.where(infinite, wall, out)
        return out
