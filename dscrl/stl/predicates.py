"""STL predicates: the functions ``F: R^n -> R`` at the leaves of eq. (1).

A :class:`Predicate` maps a path ``[B, T+1, d]`` to a robustness trace ``[B, T+1]``, positive where
the state satisfies it. Each one states the state dimensions it reads in ``dims``. Geometric
predicates return signed distances in metres (positive inside the region they describe), so
robustness values of different predicates are comparable and the sign convention of eq. (3)
holds. :class:`SDFPredicate` wraps any signed distance field (eq. 7), which is how
``dscrl.maps.AvoidObstacles`` (eq. 8) plugs into the formula tree.

Parameters are stored as float64 tensors and moved to the path's dtype and device on each call,
so one predicate serves paths of any dtype on any device.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence

import torch

__all__ = [
    "Predicate",
    "LinearPredicate",
    "CirclePredicate",
    "BoxPredicate",
    "RotatedBoxPredicate",
    "OutsideBoxPredicate",
    "SDFPredicate",
    "CallablePredicate",
]


def _vector(value, name: str, length: int | None = None) -> torch.Tensor:
    try:
        tensor = torch.as_tensor(value, dtype=torch.float64).detach().clone()
    except (TypeError, ValueError, RuntimeError) as error:
        raise ValueError(f"{name} must be a sequence of numbers, got {value!r}") from error
    if tensor.dim() != 1 or (length is not None and tensor.numel() != length):
        want = f"{length} numbers" if length is not None else "a 1-d sequence of numbers"
        raise ValueError(f"{name} must be {want}, got {value!r}")
    if not torch.isfinite(tensor).all():
        raise ValueError(f"{name} must be finite, got {value!r}")
    return tensor


def _dims(dims, name: str = "dims") -> tuple[int, ...]:
    try:
        out = tuple(int(d) for d in dims)
    except (TypeError, ValueError) as error:
        raise ValueError(f"{name} must be a sequence of state indices, got {dims!r}") from error
    if not out or any(d < 0 for d in out) or len(set(out)) != len(out):
        raise ValueError(f"{name} must be distinct non-negative state indices, got {dims!r}")
    return out


def _norm(v: torch.Tensor) -> torch.Tensor:
    # vector_norm's backward is 0 (finite) at the origin, unlike sqrt(sum(v^2)).
    return torch.linalg.vector_norm(v, dim=-1)


class _PlanarDistance(torch.autograd.Function):
    """``||(path[..., i], path[..., j]) - (cx, cy)||`` with a hand-written backward: about twice
    as fast as ``vector_norm`` over a last dim of size 2, and a zero (not NaN) gradient at the
    centre."""

    @staticmethod
    def forward(ctx, path, cx, cy, i, j):
        dx, dy = path[..., i] - cx, path[..., j] - cy
        distance = torch.sqrt(dx * dx + dy * dy)
        ctx.save_for_backward(dx, dy, distance)
        ctx.shape, ctx.dims = path.shape, (i, j)
        ctx.columnwise = path.movedim(-1, 0).is_contiguous()  # the layout of formula._states
        return distance

    @staticmethod
    def backward(ctx, grad):
        dx, dy, distance = ctx.saved_tensors
        scale = torch.nan_to_num(grad / distance, nan=0.0, posinf=0.0, neginf=0.0)
        i, j = ctx.dims
        # Laid out like the path: with the per-dimension layout of dscrl.stl.formula._states each
        # column is then written contiguously, in place, and the sum of several predicates'
        # gradients adds tensors of one layout.
        shape = ctx.shape
        if ctx.columnwise:
            out = grad.new_empty((shape[-1], *shape[:-1])).movedim(0, -1)
        else:
            out = grad.new_empty(shape)
        if shape[-1] != 2:
            out.zero_()
        torch.mul(scale, dx, out=out[..., i])
        torch.mul(scale, dy, out=out[..., j])
        return out, None, None, None, None


class Predicate:
    """Base class: a callable ``path [B, T+1, d] -> [B, T+1]`` reading state dims ``dims``.

    Subclasses implement :meth:`evaluate`; ``__call__`` checks the path first, so a wrong shape
    fails with a message naming the predicate and the shape it got.

    Example:
        >>> import torch
        >>> class AboveLine(Predicate):
        ...     dims = (1,)
        ...     def evaluate(self, path):
        ...         return path[..., 1] - 0.5
        >>> AboveLine()(torch.ones(2, 4, 2)).shape
        torch.Size([2, 4])
    """

    dims: tuple[int, ...] = (0, 1)
    name: str | None = None
    # True when the value at step t of row b reads only path[b, t] (no other step): exact
    # robustness then differentiates only the deciding samples (see dscrl.stl._exact). The
    # geometric predicates and SDFPredicate are; a CallablePredicate is only if told so.
    pointwise: bool = False
    # True when the predicate only does elementwise arithmetic on single state columns, so that
    # its values are the same bit for bit whatever the path's memory layout (the evaluator may
    # then hand it a path stored one state dimension at a time, which is faster to read).
    columnwise: bool = False

    def evaluate(self, path: torch.Tensor) -> torch.Tensor:  # pragma: no cover - abstract
        raise NotImplementedError

    def _check_path(self, path: torch.Tensor) -> None:
        if not isinstance(path, torch.Tensor) or path.dim() != 3:
            shape = tuple(path.shape) if isinstance(path, torch.Tensor) else type(path).__name__
            raise ValueError(f"{self!r}: path must be a tensor [B, T+1, d], got {shape}")
        need = max(self.dims) + 1 if self.dims else 0
        if path.shape[-1] < need:
            raise ValueError(
                f"{self!r} reads state dims {self.dims} but the path has only d={path.shape[-1]}"
            )

    def monotone_key(self, path: torch.Tensor):
        """``None``, or ``(key, value_of)``: a trace ``key [B, T+1]`` and an elementwise map with
        ``value_of(key)`` equal to ``self(path)`` bit for bit and non-increasing in the key (in
        floating point). Exact robustness then takes a window's max / min over the key (the min
        / max of keys) and maps only the window's outputs, which is cheaper when ``value_of``
        is the costly part (a circle's square root). Asked for without autograd only."""
        return None

    def __call__(self, path: torch.Tensor) -> torch.Tensor:
        self._check_path(path)
        out = self.evaluate(path)
        if out.shape != path.shape[:2]:
            raise ValueError(
                f"{self!r} returned shape {tuple(out.shape)}, expected [B, T+1] = {tuple(path.shape[:2])}"
            )
        return out

    def _param(self, tensor: torch.Tensor, like: torch.Tensor) -> torch.Tensor:
        return tensor.to(dtype=like.dtype, device=like.device)

    def _states(self, path: torch.Tensor) -> torch.Tensor:
        dims = self.dims
        if dims == tuple(range(dims[0], dims[0] + len(dims))):
            return path[..., dims[0]:dims[0] + len(dims)]
        return path[..., list(dims)]


class LinearPredicate(Predicate):
    """``a . x >= b``: robustness ``a . x[dims] - b`` (scale ``a`` to a unit vector for metres).

    Example:
        >>> import torch
        >>> p = LinearPredicate([1.0, 0.0], 0.5)          # x >= 0.5
        >>> p(torch.tensor([[[1.0, 0.0], [0.0, 0.0]]])).tolist()
        [[0.5, -0.5]]
    """

    pointwise = True

    def __init__(self, a: Sequence[float], b: float, dims: Sequence[int] | None = None):
        self.a = _vector(a, "a")
        self.dims = _dims(range(self.a.numel()) if dims is None else dims)
        if len(self.dims) != self.a.numel():
            raise ValueError(f"a has {self.a.numel()} entries but dims has {len(self.dims)}: {self.dims}")
        if isinstance(b, bool) or not isinstance(b, (int, float)) or not math.isfinite(b):
            raise ValueError(f"b must be a finite number, got {b!r}")
        self.b = float(b)

    def evaluate(self, path):
        return self._states(path) @ self._param(self.a, path) - self.b

    def __repr__(self):
        return f"LinearPredicate(a={self.a.tolist()}, b={self.b}, dims={self.dims})"


class CirclePredicate(Predicate):
    """Inside a disc: robustness ``radius - ||x[dims] - center||`` (metres).

    Example:
        >>> import torch
        >>> p = CirclePredicate((0.0, 0.0), 0.5)
        >>> p(torch.tensor([[[0.0, 0.0], [1.0, 0.0]]])).tolist()
        [[0.5, -0.5]]
    """

    pointwise = True

    def __init__(self, center: Sequence[float], radius: float, dims: Sequence[int] = (0, 1)):
        self.center = _vector(center, "center")
        self.dims = _dims(dims)
        if len(self.dims) != self.center.numel():
            raise ValueError(f"center has {self.center.numel()} entries but dims is {self.dims}")
        if isinstance(radius, bool) or not isinstance(radius, (int, float)) or not radius > 0 \
                or not math.isfinite(radius):
            raise ValueError(f"radius must be a positive finite number of metres, got {radius!r}")
        self.radius = float(radius)

    @property
    def columnwise(self):
        return len(self.dims) == 2

    def monotone_key(self, path):
        """The squared distance to the centre, and ``radius - sqrt(key)``."""
        if len(self.dims) != 2 or (path.requires_grad and torch.is_grad_enabled()):
            return None
        self._check_path(path)
        cx, cy = self.center.tolist()
        dx, dy = path[..., self.dims[0]] - cx, path[..., self.dims[1]] - cy
        radius = self.radius
        # The operations of evaluate's no-autograd branch, split at the square root.
        return dx.mul_(dx).add_(dy.mul_(dy)), lambda key: key.sqrt().neg_().add_(radius)

    def evaluate(self, path):
        if len(self.dims) == 2:
            cx, cy = self.center.tolist()
            if not (path.requires_grad and torch.is_grad_enabled()):  # no backward: skip the Function's overhead
                # The same operations in place on two temporaries (each new tensor of a large
                # batch is a fresh allocation): radius - sqrt(dx * dx + dy * dy), bit for bit.
                dx, dy = path[..., self.dims[0]] - cx, path[..., self.dims[1]] - cy
                return dx.mul_(dx).add_(dy.mul_(dy)).sqrt_().neg_().add_(self.radius)
            return self.radius - _PlanarDistance.apply(path, cx, cy, *self.dims)
        return self.radius - _norm(self._states(path) - self._param(self.center, path))

    def __repr__(self):
        return f"CirclePredicate(center={self.center.tolist()}, radius={self.radius}, dims={self.dims})"


def _box_signed_distance(local: torch.Tensor, half: torch.Tensor) -> torch.Tensor:
    """Exact Euclidean signed distance to an origin-centred box (negative inside)."""
    q = local.abs() - half
    outside = _norm(q.clamp_min(0.0))
    inside = q.amax(-1).clamp_max(0.0)
    return outside + inside


class BoxPredicate(Predicate):
    """Inside the axis-aligned box ``low <= x[dims] <= high``: robustness = signed distance to
    the box boundary, positive inside (metres).

    Example:
        >>> import torch
        >>> p = BoxPredicate((0.0, 0.0), (1.0, 1.0))
        >>> [round(v, 6) for v in p(torch.tensor([[[0.5, 0.5], [2.0, 0.5]]]))[0].tolist()]
        [0.5, -1.0]
    """

    pointwise = True

    def __init__(self, low: Sequence[float], high: Sequence[float], dims: Sequence[int] = (0, 1)):
        self.low = _vector(low, "low")
        self.high = _vector(high, "high", self.low.numel())
        if not (self.high > self.low).all():
            raise ValueError(f"box needs low < high in every dim, got low={low!r}, high={high!r}")
        self.dims = _dims(dims)
        if len(self.dims) != self.low.numel():
            raise ValueError(f"low/high have {self.low.numel()} entries but dims is {self.dims}")

    def _signed_distance(self, path):
        low, high = self._param(self.low, path), self._param(self.high, path)
        return _box_signed_distance(self._states(path) - (low + high) / 2, (high - low) / 2)

    def evaluate(self, path):
        return -self._signed_distance(path)

    def __repr__(self):
        return f"BoxPredicate(low={self.low.tolist()}, high={self.high.tolist()}, dims={self.dims})"


class OutsideBoxPredicate(BoxPredicate):
    """Outside the axis-aligned box: robustness = distance to the box, negative inside (metres).

    Example:
        >>> import torch
        >>> p = OutsideBoxPredicate((0.0, 0.0), (1.0, 1.0))
        >>> [round(v, 6) for v in p(torch.tensor([[[0.5, 0.5], [2.0, 0.5]]]))[0].tolist()]
        [-0.5, 1.0]
    """

    def evaluate(self, path):
        return self._signed_distance(path)

    def __repr__(self):
        return f"OutsideBoxPredicate(low={self.low.tolist()}, high={self.high.tolist()}, dims={self.dims})"


class RotatedBoxPredicate(Predicate):
    """Inside a box of half-sizes ``half_extents`` centred at ``center`` and rotated by ``angle``
    radians (counter-clockwise) in the plane of ``dims``; signed distance, positive inside.
    ``inside=False`` gives the outside of the box (an obstacle to keep away from).

    Example:
        >>> import math, torch
        >>> p = RotatedBoxPredicate((0.0, 0.0), (1.0, 0.1), math.pi / 2)   # a vertical bar
        >>> [round(v, 6) for v in p(torch.tensor([[[0.0, 0.9], [0.9, 0.0]]]))[0].tolist()]
        [0.1, -0.8]
    """

    pointwise = True

    def __init__(self, center: Sequence[float], half_extents: Sequence[float], angle: float,
                 dims: Sequence[int] = (0, 1), inside: bool = True):
        self.center = _vector(center, "center", 2)
        self.half_extents = _vector(half_extents, "half_extents", 2)
        if not (self.half_extents > 0).all():
            raise ValueError(f"half_extents must be positive metres, got {half_extents!r}")
        if isinstance(angle, bool) or not isinstance(angle, (int, float)) or not math.isfinite(angle):
            raise ValueError(f"angle must be a finite number of radians, got {angle!r}")
        self.angle = float(angle)
        self.dims = _dims(dims)
        if len(self.dims) != 2:
            raise ValueError(f"a rotated box lives in a plane: dims must name 2 dims, got {self.dims}")
        self.inside = bool(inside)
        c, s = math.cos(self.angle), math.sin(self.angle)
        # Rows map world offsets to box coordinates (the inverse rotation).
        self._rotation = torch.tensor([[c, s], [-s, c]], dtype=torch.float64)

    def evaluate(self, path):
        offset = self._states(path) - self._param(self.center, path)
        local = offset @ self._param(self._rotation, path).T
        distance = _box_signed_distance(local, self._param(self.half_extents, path))
        return -distance if self.inside else distance

    def __repr__(self):
        return (f"RotatedBoxPredicate(center={self.center.tolist()}, half_extents={self.half_extents.tolist()}, "
                f"angle={self.angle}, dims={self.dims}, inside={self.inside})")


class SDFPredicate(Predicate):
    """A signed distance field as a predicate (eq. 7): robustness ``fn(x[dims]) - margin``.

    ``fn`` maps points ``[B, N, 2]`` to signed distances ``[B, N]`` in metres (positive in free
    space); the path's ``T + 1`` states are the ``N`` points. ``margin`` (e.g. the robot radius)
    shifts the zero level so that the robot body, not just its centre, stays clear.

    Example:
        >>> import torch
        >>> disc_obstacle = lambda p: p.norm(dim=-1) - 0.3     # an obstacle of radius 0.3 at 0
        >>> avoid = SDFPredicate(disc_obstacle, margin=0.1)
        >>> [round(v, 6) for v in avoid(torch.tensor([[[1.0, 0.0], [0.0, 0.35]]]))[0].tolist()]
        [0.6, -0.05]
    """

    pointwise = True

    def __init__(self, fn: Callable[[torch.Tensor], torch.Tensor], margin: float = 0.0,
                 dims: Sequence[int] = (0, 1)):
        if not callable(fn):
            raise ValueError(f"fn must be a callable from points [B, N, 2] to [B, N], got {fn!r}")
        if isinstance(margin, bool) or not isinstance(margin, (int, float)) or not math.isfinite(margin):
            raise ValueError(f"margin must be a finite number of metres, got {margin!r}")
        self.fn = fn
        self.margin = float(margin)
        self.dims = _dims(dims)
        if len(self.dims) != 2:
            raise ValueError(f"an SDF reads (x, y): dims must name 2 dims, got {self.dims}")

    def evaluate(self, path):
        distance = self.fn(self._states(path))
        if not isinstance(distance, torch.Tensor) or distance.shape != path.shape[:2]:
            got = tuple(distance.shape) if isinstance(distance, torch.Tensor) else type(distance).__name__
            raise ValueError(f"{self!r}: fn must map points [B, N, 2] to [B, N], got {got}")
        return distance - self.margin

    def __repr__(self):
        return f"SDFPredicate(fn={self.fn!r}, margin={self.margin}, dims={self.dims})"


class CallablePredicate(Predicate):
    """Any user function ``path [B, T+1, d] -> [B, T+1]`` as a predicate. Pass ``pointwise=True``
    if its value at step t reads only the state at step t (it may then be called on a path of any
    length, one state per step it is asked about).

    Example:
        >>> import torch
        >>> fast = CallablePredicate(lambda path: 1.0 - path[..., 2].abs(), dims=(2,))   # |v| <= 1
        >>> fast(torch.zeros(1, 3, 3)).tolist()
        [[1.0, 1.0, 1.0]]
    """

    def __init__(self, fn: Callable[[torch.Tensor], torch.Tensor], dims: Sequence[int] = (0, 1),
                 name: str | None = None, pointwise: bool = False):
        if not callable(fn):
            raise ValueError(f"fn must be a callable from a path [B, T+1, d] to [B, T+1], got {fn!r}")
        if not isinstance(pointwise, bool):
            raise ValueError(f"pointwise must be True or False, got {pointwise!r}")
        self.fn = fn
        self.dims = _dims(dims)
        self.name = name
        self.pointwise = pointwise

    def evaluate(self, path):
        out = self.fn(path)
        if not isinstance(out, torch.Tensor):
            raise ValueError(f"{self!r}: fn must return a tensor [B, T+1], got {type(out).__name__}")
        return out

    def __repr__(self):
        return f"CallablePredicate(fn={self.fn!r}, dims={self.dims})"
