"""Quantitative STL semantics: the max/min operators and their vectorised temporal windows.

This module owns the *strategy* half of robustness (paper section 3-B, eqs. 2-3): how a
conjunction, a disjunction and a temporal window turn child traces into a parent trace. The
formula tree (:mod:`dscrl.stl.formula`) decides *which* operator applies; a :class:`Semantics`
decides *how* it is computed. Three are provided:

``"exact"``
    ``max`` / ``min``, the classical robustness of Donze and Maler. Sign of the result decides
    satisfaction (eq. 3).
``"logsumexp"``
    ``max ~ T^-1 log sum exp(T x)`` and ``min ~ -T^-1 log sum exp(-T x)`` with temperature ``T``.
    Smooth and tends to exact as ``T -> inf``, but its max over-estimates, so a positive value
    proves nothing.
``"sound"``
    Every smooth operator is a **lower bound** of the exact one:

    * soft-min ``m_T(x) = -T^-1 log sum_i exp(-T x_i)``. Since
      ``sum_i exp(-T x_i) >= exp(-T min x)``, ``m_T(x) <= min x``; and since the sum is at most
      ``n exp(-T min x)``, ``m_T(x) >= min x - log(n) / T``.
    * soft-max ``M_T(x) = sum_i w_i x_i`` with ``w = softmax(T x)``: a convex combination of the
      ``x_i``, hence ``M_T(x) <= max x``; it tends to ``max x`` as ``T -> inf``.

    Proof that the whole formula is a lower bound. The tree is evaluated in negation normal form
    (negations pushed to the predicates, ``~(a U b)`` rewritten to the release ``~a R ~b``), so
    every *exact* operator above a predicate -- max, min, and their compositions in windows,
    Until and Release -- is monotone non-decreasing in its arguments. Induction on the tree:
    at a predicate the sound and exact values are equal. At an operator with smooth version
    ``S`` and exact version ``E``, let ``c`` be the children's sound values and ``e`` their
    exact values, ``c <= e`` by induction. Then ``S(c) <= E(c)`` (the bounds above, applied to
    each max/min inside the operator, composed through the monotone ``E``) and
    ``E(c) <= E(e)`` (``E`` monotone), so the sound value ``S(c)`` is ``<=`` the exact value
    ``E(e)``. (``S`` itself need not be monotone: the weighted mean is not.) Hence the sound
    robustness is ``<=`` the exact robustness, and **sound robustness > 0 proves the path
    satisfies the formula**. Negation is why NNF is needed: ``-x`` reverses the inequality.

Discrete-time convention (one place for it, see also ``docs/stl.md``): time is integer path
steps ``0..T``; an interval ``[a, b]`` is inclusive at both ends; a window that runs past the end
of the path is cut at ``T``; a window that starts past the end (``t + a > T``) sees the final step
alone. For exact semantics this is the same as holding the path at its last state forever.

No Python loop over batch or time: a bounded window is a van Herk / Gil-Werman pass (one
within-block prefix scan and one suffix scan, ``O(B T)`` whatever the width) with ``cummax`` /
``cummin`` (exact) or ``logcumsumexp`` (smooth); unbounded windows are one scan of the
time-reversed trace; an exact Until is ``O(B T log(b - a))`` windows of composed clamps
(:mod:`dscrl.stl._until`), a smooth one a gather of width ``b + 1`` (``O(B T b)``).
"""

from __future__ import annotations

import contextlib
import dataclasses
import math
import threading
from dataclasses import dataclass

import torch
import torch.nn.functional as F

from dscrl.stl import _means, _until
from dscrl.stl._means import MEAN_NAMES as _MEAN_NAMES

__all__ = ["Semantics", "semantics", "get_semantics", "resolve_semantics", "SEMANTICS_NAMES"]

SEMANTICS_NAMES = ("exact", "logsumexp", "sound", "agm", "dgmsr", "cumulative")
DEFAULT_TEMPERATURE = 10.0
DEFAULT_DGMSR_P = 1
DEFAULT_DGMSR_EPS = 1e-8


@dataclass(frozen=True)
class Semantics:
    """A robustness semantics: ``name`` in ``SEMANTICS_NAMES``, a ``temperature`` (1 / metres, for
    logsumexp and sound) and D-GMSR's ``p`` (a positive integer) and ``eps`` (> 0).

    ``"agm"``, ``"dgmsr"`` and ``"cumulative"`` (AGM, D-GMSR and cumulative robustness) are defined
    in :mod:`dscrl.stl._means`, each with its paper.

    Example:
        >>> import torch
        >>> s = Semantics("sound", 10.0)
        >>> x = torch.tensor([[0.0, 1.0, 0.5]])
        >>> bool(s.reduce_max(x, -1) <= 1.0) and bool(s.reduce_min(x, -1) <= 0.0)
        True
    """

    name: str = "exact"
    temperature: float = DEFAULT_TEMPERATURE
    p: int = DEFAULT_DGMSR_P
    eps: float = DEFAULT_DGMSR_EPS

    def __post_init__(self):
        if self.name not in SEMANTICS_NAMES:
            raise ValueError(f"semantics must be one of {SEMANTICS_NAMES}, got {self.name!r}")
        t = self.temperature
        if isinstance(t, bool) or not isinstance(t, (int, float)) or not math.isfinite(t) or t <= 0:
            raise ValueError(f"temperature must be a positive finite number, got {t!r}")
        if isinstance(self.p, bool) or not isinstance(self.p, int) or self.p < 1:
            raise ValueError(f"D-GMSR's p must be a positive integer, got {self.p!r}")
        e = self.eps
        if isinstance(e, bool) or not isinstance(e, (int, float)) or not math.isfinite(e) or e <= 0:
            raise ValueError(f"D-GMSR's eps must be a positive finite number, got {e!r}")

    @property
    def exact(self) -> bool:
        return self.name == "exact"

    @property
    def mean_based(self) -> bool:
        """AGM, D-GMSR or cumulative: operators defined in :mod:`dscrl.stl._means`."""
        return self.name in _MEAN_NAMES

    def leaf(self, trace: torch.Tensor) -> torch.Tensor:
        """A predicate trace in this semantics' representation (a (rho+, rho-) pair for cumulative)."""
        return _means.leaf(self, trace) if self.name == "cumulative" else trace

    def readout(self, trace: torch.Tensor) -> torch.Tensor:
        """The robustness value of a root trace (cumulative: rho+ where positive, else rho-)."""
        return _means.readout(self, trace) if self.name == "cumulative" else trace

    def temporal_reduce(self, x: torch.Tensor, op: str) -> torch.Tensor:
        """``op`` over every step of ``x`` (last dim): a temporal window read at one step."""
        if self.mean_based:
            return _means.temporal_reduce(self, x, op)
        return self.reduce(x, -1, op)

    # ----- reductions over one dimension. Entries that do not take part are -inf for a max and
    # +inf for a min (padding). Smooth semantics give the exact answer wherever it is infinite
    # (a +inf entry in a max, only -inf entries, ...; see _infinities_exactly), never NaN.
    def reduce_max(self, x: torch.Tensor, dim: int) -> torch.Tensor:
        if self.name == "exact" or self.name == "cumulative":
            return x.amax(dim)
        if self.mean_based:
            moved = x.movedim(dim, -1)
            return -_means._and(self, -moved, torch.ones((), dtype=torch.bool, device=x.device).expand(moved.shape))
        if _has_infinity(x):
            return _infinities_exactly(x.movedim(dim, -1), "max", self.temperature,
                                       lambda v: v.amax(-1), lambda v: self.reduce_max(v, -1))
        t = self.temperature
        if self.name == "logsumexp":
            return torch.logsumexp(x * t, dim) / t
        # sound: softmax-weighted mean, a convex combination (<= max).
        weights = torch.softmax(x * t, dim)
        return (weights * x).sum(dim)

    def reduce_min(self, x: torch.Tensor, dim: int) -> torch.Tensor:
        if self.name == "exact" or self.name == "cumulative":
            return x.amin(dim)
        if self.mean_based:
            moved = x.movedim(dim, -1)
            return _means._and(self, moved, torch.ones((), dtype=torch.bool, device=x.device).expand(moved.shape))
        if _has_infinity(x):
            return _infinities_exactly(x.movedim(dim, -1), "min", self.temperature,
                                       lambda v: v.amin(-1), lambda v: self.reduce_min(v, -1))
        t = self.temperature
        # both smooth semantics: -T^-1 logsumexp(-T x) <= min x.
        return -torch.logsumexp(x * -t, dim) / t

    # ----- cumulative reductions along the last dim (from index 0 up to each index), finite x.
    def cum_max(self, x: torch.Tensor) -> torch.Tensor:
        if self.name == "exact":
            return torch.cummax(x, -1).values
        if _has_infinity(x):
            return _infinities_exactly(x, "max", self.temperature, lambda v: torch.cummax(v, -1).values, self.cum_max)
        if self.name == "logsumexp":
            return _scan_logsumexp(x * self.temperature) / self.temperature
        return _scan_weighted_mean(x, self.temperature)

    def cum_min(self, x: torch.Tensor) -> torch.Tensor:
        if self.name == "exact":
            return torch.cummin(x, -1).values
        if _has_infinity(x):
            return _infinities_exactly(x, "min", self.temperature, lambda v: torch.cummin(v, -1).values, self.cum_min)
        return -_scan_logsumexp(x * -self.temperature) / self.temperature

    def reduce(self, x: torch.Tensor, dim: int, op: str) -> torch.Tensor:
        return self.reduce_max(x, dim) if op == "max" else self.reduce_min(x, dim)

    def cum(self, x: torch.Tensor, op: str) -> torch.Tensor:
        return self.cum_max(x) if op == "max" else self.cum_min(x)

    # ----- n-ary boolean operators: a list of traces [B, T+1] -> [B, T+1].
    def combine(self, traces: list[torch.Tensor], op: str) -> torch.Tensor:
        if len(traces) == 1:
            return traces[0]
        if self.mean_based:
            return _means.combine(self, traces, op)
        if self.name == "exact":
            # Pairwise: cheaper forward and backward than stack + amax (no scatter).
            pick = torch.maximum if op == "max" else torch.minimum
            out = traces[0]
            for trace in traces[1:]:
                out = pick(out, trace)
            return out
        fused = _combine_smooth(self, traces, op)
        if fused is not None:
            return fused
        return self.reduce(torch.stack(torch.broadcast_tensors(*traces), -1), -1, op)

    # ----- temporal windows.
    def window(self, x: torch.Tensor, a: int, b: int | None, op: str,
               out_len: int | None = None) -> torch.Tensor:
        """``y[t] = op_{s in [t+a, t+b], cut at T} x[s]`` (``y[t] = x[T]`` if ``t + a > T``).

        ``op`` is ``"max"`` (eventually) or ``"min"`` (always); ``b=None`` means unbounded.
        ``out_len`` limits the output to the first steps (all ``T + 1`` by default).
        """
        if self.mean_based:
            return _means.window(self, x, a, b, op, out_len)
        horizon = x.shape[-1] - 1
        out_len = horizon + 1 if out_len is None else min(out_len, horizon + 1)
        if a > horizon:
            return x[..., -1:].expand(*x.shape[:-1], out_len)
        inside = horizon + 1 - a  # steps t whose window starts inside the path
        if b is None or b >= horizon:
            # Every window reaches the end: a reversed cumulative op.
            y = self.cum(x.flip(-1), op).flip(-1)[..., a:]
        elif a == b:
            y = x[..., a:]
        else:
            y = self.sliding(x[..., a:] if a else x, b - a + 1, op, min(out_len, inside))
        if out_len <= inside:
            return y if y.shape[-1] == out_len else y[..., :out_len]
        return torch.cat([y, x[..., -1:].expand(*x.shape[:-1], out_len - inside)], -1)

    def sliding(self, x: torch.Tensor, width: int, op: str, out_len: int | None = None) -> torch.Tensor:
        """``y[s] = op(x[s .. s + width - 1])`` along the last dim for ``s < out_len``, windows
        cut at the end.

        Windows up to ``_DOUBLING_WIDTH`` wide: doubling, ``op`` over ``[s, s + 2^k)`` from two
        halves for k = 1, 2, ..., then the binary digits of ``width`` (at most 2 log2(64)
        elementwise ops, no scan). Wider: van Herk / Gil-Werman, blocks of ``width`` in which a
        window is the suffix of one block and the prefix of the next, so one within-block prefix
        scan and one suffix scan give every window in ``O(L)`` whatever the width. Smooth windows
        are exact sums of ``exp`` over the window (see ``_window_sums``), not approximations.
        """
        length = x.shape[-1]
        out_len = length if out_len is None else out_len
        if self.name == "exact":
            pad = -math.inf if op == "max" else math.inf
            pick = torch.maximum if op == "max" else torch.minimum
            if width <= _DOUBLING_WIDTH:
                return _doubling(_pad_end(x, out_len + width - 1 - length, pad), width, out_len, pick)
            blocks, padded_length = _blocks(length, width)
            scan = torch.cummax if op == "max" else torch.cummin
            padded = F.pad(x, (0, padded_length - length), value=pad).unflatten(-1, (blocks, width))
            prefix = scan(padded, -1).values.flatten(-2)
            suffix = scan(padded.flip(-1), -1).values.flip(-1).flatten(-2)
            return pick(suffix[..., :out_len], prefix[..., width - 1:width - 1 + out_len])
        extremes = None
        if self.name == "sound" and op == "max" and x.shape[-1]:
            # The rows' extremes serve the infinity check, the shift and the spread test at once.
            with torch.no_grad():
                extremes = x.detach().amin(-1, keepdim=True), x.detach().amax(-1, keepdim=True)
            infinite = _extremes_infinite(*extremes, x)
        else:
            infinite = _has_infinity(x)
        if infinite:
            return _infinities_exactly(x, op, self.temperature,
                                       lambda v: _EXACT.sliding(v, width, op, out_len),
                                       lambda v: self.sliding(v, width, op, out_len))
        if self.name == "sound" and op == "max":
            return _slide_weighted_mean(x, self.temperature, width, out_len, extremes)
        sign = 1.0 if op == "max" else -1.0
        return _slide_logsumexp(x * (sign * self.temperature), width, out_len) * (sign / self.temperature)

    def shift(self, x: torch.Tensor, steps: int = 1) -> torch.Tensor:
        """Next: ``y[t] = x[min(t + steps, T)]``."""
        return self.window(x, steps, steps, "max")

    def until(self, left: torch.Tensor, right: torch.Tensor, a: int, b: int | None,
              release: bool = False, out_len: int | None = None) -> torch.Tensor:
        """Until (or, with ``release=True``, its dual Release) over interval ``[a, b]``.

        Until: ``y[t] = max_{t' in [t+a, t+b]} min(right[t'], min_{t <= s < t'} left[s])``.
        Release: ``y[t] = min_{t' in [t+a, t+b]} max(right[t'], max_{t <= s < t'} left[s])``,
        so that ``~(l U r) = (~l) R (~r)``. Windows are cut at ``T``; when ``t + a > T`` the
        only ``t'`` is the final step, held from ``t + a`` on: ``min(right[T], min left[t..T])``.
        ``out_len`` limits the output to the first steps (all ``T + 1`` by default).

        Exact (and cumulative Release, which is the exact one): ``O(B T log(b - a + 1))`` by
        windows of composed clamps (:mod:`dscrl.stl._until`), or one gather of the windows when
        few steps are asked for; an unbounded interval is ``b = T``. The smooth and mean-based
        semantics nest their operators over a prefix that depends on both ``t`` and ``t'``, so
        they take the gather, ``O(B T (b + 1))``.
        """
        if self.mean_based:
            if self.name == "cumulative" and release:  # cumulative keeps the exact min for R
                return _EXACT.until(left, right, a, b, release, out_len)
            return _means.until(self, left, right, a, b, release, out_len)
        left, right = torch.broadcast_tensors(left, right)
        if self.name == "exact" and not _until_by_gather(left.shape[-1], a, b, out_len):
            return _until.until_exact(left, right, a, b, release, out_len, _EXACT.window)
        return self._until_by_gather(left, right, a, b, release, out_len)

    def _until_by_gather(self, left, right, a, b, release, out_len):
        """:meth:`until` by one gather of the windows, ``O(B out_len (b + 1))``: the direct
        formula (every semantics; for exact, the cheaper way when few steps are asked for)."""
        outer, inner = ("min", "max") if release else ("max", "min")
        horizon = left.shape[-1] - 1
        b = horizon if b is None else min(b, horizon)
        b = max(b, a)
        width = b + 1  # offsets k = t' - t in 0..b
        steps = torch.arange(horizon + 1 if out_len is None else min(out_len, horizon + 1), device=left.device)
        offsets = torch.arange(width, device=left.device)
        # Indices clamped to T: the held final state. Values at invalid t' are masked below,
        # and prefixes only read indices <= T - 1 unless t' is the held final step.
        index = (steps[:, None] + offsets[None, :]).clamp(max=horizon)  # [T+1, width]
        right_w = right[..., index]  # [..., T+1, width]
        left_w = left[..., index]
        # Exclusive prefix over left[t .. t+k-1]: neutral element first, then a cumulative op.
        neutral = math.inf if inner == "min" else -math.inf
        if self.name == "exact":
            prefix = self.cum(left_w, inner)
            prefix = torch.cat([torch.full_like(prefix[..., :1], neutral), prefix[..., :-1]], -1)
        else:
            prefix = self.cum(left_w[..., :-1], inner) if width > 1 else left_w[..., :0]
        terms_k = right_w[..., a:]
        if self.name == "exact":
            combined = (torch.minimum if inner == "min" else torch.maximum)(terms_k, prefix[..., a:])
        else:
            if a == 0:
                # k = 0 has an empty prefix: the term is right[t] itself.
                first = right_w[..., :1]
                rest = self.combine([terms_k[..., 1:], prefix[..., :]], inner) if width > 1 else first[..., :0]
                combined = torch.cat([first, rest], -1)
            else:
                combined = self.combine([terms_k, prefix[..., a - 1:]], inner)
        # Valid t' = t + a + j <= T, and for t + a > T the single held term j = 0.
        t_prime = steps[:, None] + a + torch.arange(width - a, device=left.device)[None, :]
        valid = (t_prime <= horizon) | ((steps[:, None] + a > horizon) & (t_prime == steps[:, None] + a))
        pad = -math.inf if outer == "max" else math.inf
        combined = combined.masked_fill(~valid, pad)
        return self.reduce(combined, -1, outer)


_EXACT = Semantics("exact")


def _until_by_gather(length, a, b, out_len) -> bool:
    """Whether an exact Until over a trace of ``length`` steps is cheaper by one gather of its
    windows (``out_len (b + 1)`` elements, a few ops each) than by clamp windows (about
    ``2 log2(w) + 3`` ops over ``length`` elements): true for the few steps ``robustness`` asks."""
    horizon = length - 1
    out_len = length if out_len is None else min(out_len, length)
    b = horizon if b is None else min(b, horizon)
    width = max(b, a) + 1
    w = max(b, a) - min(a, horizon)
    return out_len * width <= length * (math.log2(w + 1) + 2)


def _combine_smooth(sem, traces, op):
    """:meth:`Semantics.combine` of a few finite traces under logsumexp or sound, as elementwise
    operations on the traces themselves: the same values as ``reduce`` over their stack (up to
    float rounding), without the stack, whose reduction over a last dim of 2-5 entries costs torch
    several times the elementwise passes, forward and backward. ``None`` where a trace holds an
    infinity or NaN (``reduce`` then gives the exact answer there)."""
    sign = 1.0 if op == "max" else -1.0
    scale = sign * sem.temperature
    traces = torch.broadcast_tensors(*traces)
    if traces[0].numel() == 0:
        return None
    z = [trace * scale for trace in traces]
    with torch.no_grad():  # the shift of a logsumexp: its value does not change the result or gradient
        top = z[0].detach()
        for zi in z[1:]:
            top = torch.maximum(top, zi.detach())
        extreme = top.abs().amax()
        if sem.name == "sound" and op == "max":  # its mean multiplies every entry: all must be finite
            low = z[0].detach()
            for zi in z[1:]:
                low = torch.minimum(low, zi.detach())
            extreme = torch.maximum(extreme, low.abs().amax())
        if not math.isfinite(extreme.item()):  # an infinity or a NaN (amax propagates NaN)
            return None
    weights = [torch.exp(zi - top) for zi in z]
    total = weights[0]
    for w in weights[1:]:
        total = total + w
    if sem.name == "sound" and op == "max":  # softmax-weighted mean, a convex combination (<= max)
        mean = weights[0] * traces[0]
        for w, trace in zip(weights[1:], traces[1:]):
            mean = mean + w * trace
        return mean / total
    return (torch.log(total) + top) / scale


def _has_infinity(x: torch.Tensor) -> bool:
    # The largest magnitude is finite for most traces, and a float reduction is several times
    # cheaper than isinf + any over a bool tensor; a NaN hides it, then the elementwise check.
    if x.numel() == 0:
        return False
    top = x.detach().abs().amax().item()
    if not math.isnan(top):
        return top == math.inf
    return bool(torch.isinf(x.detach()).any())


def _extremes_infinite(low: torch.Tensor, high: torch.Tensor, x: torch.Tensor) -> bool:
    """:func:`_has_infinity` of ``x`` from its rows' minima ``low`` and maxima ``high``."""
    top = torch.maximum(high.amax(), -low.amin()).item()
    if not math.isnan(top):
        return top == math.inf
    return bool(torch.isinf(x.detach()).any())


def _pad_end(x: torch.Tensor, count: int, value: float) -> torch.Tensor:
    """``x`` with ``count`` entries of ``value`` appended along the last dim (``x`` itself, not
    a copy, when ``count <= 0``)."""
    return F.pad(x, (0, count), value=value) if count > 0 else x


def _infinities_exactly(x, op, temperature, exact, smooth):
    """A smooth scan or window over ``x`` that holds +-inf, with the exact answer wherever that is
    infinite (a max over a window holding +inf is +inf, over only -inf is -inf; min alike) and the
    smooth answer elsewhere. For the smooth part each infinity is replaced by a finite stand-in
    that cannot change a finite answer: an entry that only a max would ignore (-inf) becomes the
    row's finite minimum minus ``40 / temperature``, whose weight ``exp(-40)`` is below float rounding, and an
    entry whose windows all answer infinity is replaced by a finite row value. The stand-ins are
    constants, so no gradient flows to the infinite entries (there is none to give)."""
    values = x.detach()
    finite = torch.isfinite(values)
    low = torch.where(finite, values, math.inf).amin(-1, keepdim=True)
    high = torch.where(finite, values, -math.inf).amax(-1, keepdim=True)
    low = torch.where(torch.isfinite(low), low, torch.zeros_like(low))
    high = torch.where(torch.isfinite(high), high, torch.zeros_like(high))
    gap = 40.0 / temperature
    ignored, decisive = (-math.inf, math.inf) if op == "max" else (math.inf, -math.inf)
    stand_in_ignored = low - gap if op == "max" else high + gap
    stand_in_decisive = high if op == "max" else low
    clean = torch.where(values == ignored, stand_in_ignored, x)
    clean = torch.where(values == decisive, stand_in_decisive, clean)
    answer = exact(values)
    return torch.where(torch.isinf(answer), answer, smooth(clean))


_STATE = threading.local()


def get_semantics() -> Semantics:
    """The semantics in force: the innermost :func:`semantics` context, else exact."""
    stack = getattr(_STATE, "stack", None)
    return stack[-1] if stack else Semantics("exact", DEFAULT_TEMPERATURE)


def resolve_semantics(name: str | Semantics | None, temperature: float | None) -> Semantics:
    """Per-call arguments over the context: ``None`` keeps what the context says."""
    if isinstance(name, Semantics):
        return name if temperature is None else dataclasses.replace(name, temperature=temperature)
    current = get_semantics()
    if name is None and temperature is None:
        return current
    if name is not None and not isinstance(name, str):
        raise ValueError(f"semantics must be a name in {SEMANTICS_NAMES} or a Semantics, got {name!r}")
    if name is None or name == current.name:
        return Semantics(current.name, current.temperature if temperature is None else temperature,
                         current.p, current.eps)
    return Semantics(name, current.temperature if temperature is None else temperature)


@contextlib.contextmanager
def semantics(name: str = "exact", temperature: float = DEFAULT_TEMPERATURE, p: int = DEFAULT_DGMSR_P,
              eps: float = DEFAULT_DGMSR_EPS):
    """Switch the robustness semantics for every formula evaluated inside the block
    (``p`` and ``eps`` are D-GMSR's parameters).

    Example:
        >>> import torch
        >>> from dscrl.stl import parse, CirclePredicate
        >>> phi = parse("F A", predicates={"A": CirclePredicate((0.0, 0.0), 0.5)})
        >>> path = torch.zeros(2, 5, 2)
        >>> with semantics("sound", temperature=20.0):
        ...     rho = phi.robustness(path)
        >>> bool((rho <= phi.robustness(path, semantics="exact")).all())
        True
    """
    chosen = Semantics(name, temperature, p, eps)
    stack = getattr(_STATE, "stack", None)
    if stack is None:
        stack = _STATE.stack = []
    stack.append(chosen)
    try:
        yield chosen
    finally:
        stack.pop()


# ----- smooth scans. Fast path: one shift per row and plain (cum)sums of exp(z - max), which are
# sums of positive numbers (no cancellation) and cannot underflow while the row's spread of z
# stays below _SPREAD (exp(-spread) is a normal float). Otherwise: torch.logcumsumexp, exact
# in any range but several times slower on the CPU.
_SPREAD = {torch.float64: 600.0, torch.float32: 70.0}


def _fast(z: torch.Tensor) -> bool:
    limit = _SPREAD.get(z.dtype)
    if limit is None or z.shape[-1] == 0:
        return False
    zd = z.detach()
    return bool((zd.amax(-1) - zd.amin(-1)).max() <= limit)


def _scan_logsumexp(z: torch.Tensor) -> torch.Tensor:
    """Inclusive cumulative logsumexp along the last dim."""
    if _fast(z):
        top = z.detach().amax(-1, keepdim=True)
        return top + torch.log(torch.cumsum(torch.exp(z - top), -1))
    return torch.logcumsumexp(z, -1)


def _weighted_mean_parts(x, temperature):
    # The softmax-weighted mean is shift-equivariant: shift x to y >= 1 so that both sums below
    # are of positive terms.
    shift = x.detach().amin(-1, keepdim=True) - 1.0
    y = x - shift
    return shift, y, y * temperature


def _scan_weighted_mean(x: torch.Tensor, temperature: float) -> torch.Tensor:
    """Running softmax-weighted mean ``sum_{j<=i} softmax(T x)_j x_j`` along the last dim."""
    shift, y, z = _weighted_mean_parts(x, temperature)
    if _fast(z):
        weights = torch.exp(z - z.detach().amax(-1, keepdim=True))
        return shift + torch.cumsum(weights * y, -1) / torch.cumsum(weights, -1)
    num = torch.logcumsumexp(z + torch.log(y), -1)
    return shift + torch.exp(num - torch.logcumsumexp(z, -1))


_DOUBLING_WIDTH = 64


def _doubling(padded: torch.Tensor, width: int, length: int, combine) -> torch.Tensor:
    """``combine`` over every window ``[s, s + width)``, ``s < length``, of ``padded`` (length
    ``length + width - 1``), from power-of-two windows built by doubling. ``combine`` must be
    associative; the windows used are disjoint, so it need not be idempotent (sums work)."""
    result, offset, level, size, remaining = None, 0, padded, 1, width
    while True:
        if remaining & 1:  # this binary digit of width: the block [s + offset, s + offset + size)
            part = level[..., offset:offset + length]
            result = part if result is None else combine(result, part)
            offset += size
        remaining >>= 1
        if not remaining:
            return result
        level = combine(level[..., :-size], level[..., size:])
        size *= 2


def _blocks(length, width):
    blocks = -(-(length + width - 1) // width)
    return blocks, blocks * width


def _window_sums(weights: torch.Tensor, width: int, out_len: int) -> torch.Tensor:
    """``sum(weights[s .. s + width - 1])`` for ``s < out_len``, windows cut at the end (no autograd)."""
    length = weights.shape[-1]
    if width <= _DOUBLING_WIDTH:
        return _doubling(_pad_end(weights, out_len + width - 1 - length, 0.0), width, out_len, torch.add)
    # van Herk / Gil-Werman with sums: the suffix of one block plus the prefix of the next.
    length = max(length, out_len)
    blocks, padded_length = _blocks(length, width)
    padded = F.pad(weights, (0, padded_length - weights.shape[-1])).unflatten(-1, (blocks, width))
    prefix = torch.cumsum(padded, -1).flatten(-2)
    suffix = torch.cumsum(padded.flip(-1), -1).flip(-1).flatten(-2)
    aligned = (torch.arange(out_len, device=weights.device) % width) == 0
    tail = prefix[..., width - 1:width - 1 + out_len].masked_fill(aligned, 0.0)
    return suffix[..., :out_len] + tail


class _SlidingLogSumExp(torch.autograd.Function):
    """``log sum exp(z)`` over every window, fast path (row spread of ``z`` <= ``_SPREAD``).

    Forward: ``top + log S_s`` with ``S_s = sum_{j in W(s)} w_j``, ``w = exp(z - top)``.
    Backward: ``d out_s / d z_j = w_j / S_s``, so ``grad_z = w * (mirrored window sum of g / S)``.
    """

    @staticmethod
    def forward(ctx, z, width, out_len):
        top = z.amax(-1, keepdim=True)
        weights = torch.exp(z - top)
        sums = _window_sums(weights, width, out_len)
        ctx.save_for_backward(weights, sums)
        ctx.width = width
        return top + torch.log(sums)

    @staticmethod
    def backward(ctx, grad):
        weights, sums = ctx.saved_tensors
        return weights * _mirrored_sums(grad / sums, ctx.width, weights.shape[-1]), None, None


class _SlidingWeightedMean(torch.autograd.Function):
    """Softmax-weighted mean ``sum_j w_j x_j / sum_j w_j`` over every window, ``w = exp(T x)``
    (fast path). With ``S_s = sum w`` and ``m_s`` the mean over window ``s``:
    ``d m_s / d x_j = (w_j / S_s) (1 + T (x_j - m_s))``, so the gradient is ``w`` times two
    mirrored window sums (of ``g / S`` and ``g m / S``)."""

    @staticmethod
    def forward(ctx, x, temperature, width, out_len, parts=None):
        # parts = _weighted_mean_parts(x) if the caller has them: y = x - shift >= 1, so that
        # the sums below are of positive terms.
        shift, y, z, *top = _weighted_mean_parts(x, temperature) if parts is None else parts
        weights = torch.sub(z, top[0] if top else z.amax(-1, keepdim=True)).exp_()
        # The two window sums one after the other, not stacked: each working set then stays
        # in a core's cache for a batch of about a thousand paths.
        total = _window_sums(weights, width, out_len)
        mean = _window_sums(weights * y, width, out_len).div_(total)
        ctx.save_for_backward(weights, y, total, mean)
        ctx.width, ctx.temperature = width, temperature
        return shift + mean

    @staticmethod
    def backward(ctx, grad):
        weights, y, total, mean = ctx.saved_tensors
        scaled = grad / total
        length = y.shape[-1]
        first = _mirrored_sums(scaled, ctx.width, length)
        second = _mirrored_sums(scaled * mean, ctx.width, length)
        t = ctx.temperature
        # weights * (first * (1 + t y) - t second), in place on one temporary
        out = torch.mul(y, t).add_(1.0).mul_(first).sub_(second.mul_(t))
        return out.mul_(weights), None, None, None, None


def _mirrored_sums(grad, width, length):
    """Adjoint of :func:`_window_sums`: ``out[j] = sum grad[j - width + 1 .. j]`` for ``j < length``."""
    return _window_sums(F.pad(grad, (width - 1, max(0, length - grad.shape[-1]))), width, length)


def _slide_logsumexp(z: torch.Tensor, width: int, out_len: int | None = None) -> torch.Tensor:
    """``log sum exp(z[s .. s + width - 1])`` along the last dim, windows cut at the end."""
    length = z.shape[-1]
    out_len = length if out_len is None else out_len
    if _fast(z):
        return _SlidingLogSumExp.apply(z, width, out_len)
    return _slide_logcumsumexp(z, width, length)[..., :out_len]


def _slide_weighted_mean(x: torch.Tensor, temperature: float, width: int,
                         out_len: int | None = None, extremes=None) -> torch.Tensor:
    """Softmax-weighted mean over every window of ``width`` along the last dim. ``extremes``:
    the rows' ``(amin, amax)`` of ``x`` (keepdim) if the caller has them."""
    length = x.shape[-1]
    out_len = length if out_len is None else out_len
    if extremes is not None and x.dtype in _SPREAD and length:
        low, high = extremes
        with torch.no_grad():
            shift = low - 1.0  # as _weighted_mean_parts
            y = x.detach() - shift
            z = y * temperature
            # z is a monotone map of x, so its row extremes are the map of x's, bit for bit.
            top = (high - shift) * temperature
            fast = bool(((top - (low - shift) * temperature).max() <= _SPREAD[x.dtype]))
        if fast:
            return _SlidingWeightedMean.apply(x, temperature, width, out_len, (shift, y, z, top))
        return _slide_weighted_mean(x, temperature, width, out_len)
    with torch.no_grad():
        parts = _weighted_mean_parts(x, temperature)
    if _fast(parts[2]):
        return _SlidingWeightedMean.apply(x, temperature, width, out_len, parts)
    shift, y, z = _weighted_mean_parts(x, temperature)
    windowed = _slide_logcumsumexp(torch.stack([z + torch.log(y), z]), width, length)[..., :out_len]
    return shift + torch.exp(windowed[0] - windowed[1])


def _slide_logcumsumexp(logits, width, length):
    blocks, padded_length = _blocks(length, width)
    # A finite pad far below every entry: exp(pad - entry) is exactly 0, and unlike -inf it
    # keeps logcumsumexp's backward finite on all-pad blocks.
    # (NaN entries, e.g. a NaN state in one path, must not make the pad NaN for every path.)
    pad = torch.nan_to_num(logits.detach(), nan=0.0).amin() - 1e4
    padded = torch.cat([logits, pad.expand(*logits.shape[:-1], padded_length - length)], -1)
    padded = padded.unflatten(-1, (blocks, width))
    prefix = torch.logcumsumexp(padded, -1).flatten(-2)
    suffix = torch.logcumsumexp(padded.flip(-1), -1).flip(-1).flatten(-2)
    head = suffix[..., :length]
    both = torch.logaddexp(head, prefix[..., width - 1:width - 1 + length])
    # A window that starts on a block boundary is that whole block: the suffix alone.
    aligned = (torch.arange(length, device=logits.device) % width) == 0
    return torch.where(aligned, head, both)
