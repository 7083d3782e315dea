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

    The formula tree evaluates in negation normal form (negations pushed to the predicates,
    ``~(a U b)`` rewritten to the release ``~a R ~b``), so every operator above a predicate is
    monotone non-decreasing in its arguments. By induction on the tree, if each child value is
    ``<=`` its exact value, a monotone operator that is itself ``<=`` its exact counterpart
    returns a value ``<=`` the exact value of the parent. Hence the sound robustness of the whole
    formula is ``<=`` the exact robustness, and **sound robustness > 0 proves the path satisfies
    the formula**.

Discrete-time convention (one place for it, see also ``docs/stl.md``): time is integer path
steps ``0..T``; an interval ``[a, b]`` is inclusive at both ends; a window that runs past the end
of the path is cut at ``T``; a window that starts past the end (``t + a > T``) sees the final step
alone. For exact semantics this is the same as holding the path at its last state forever.

No Python loop over batch or time: bounded windows are one ``max_pool1d`` (exact) or one
``unfold`` + reduction (smooth); unbounded windows are ``cummax`` / ``logcumsumexp`` on the
time-reversed trace; a bounded Until is one ``unfold`` of width ``b + 1`` (``O(B T b)``).
"""

from __future__ import annotations

import contextlib
import math
import threading
from dataclasses import dataclass

import torch
import torch.nn.functional as F

__all__ = ["Semantics", "semantics", "get_semantics", "resolve_semantics", "SEMANTICS_NAMES"]

SEMANTICS_NAMES = ("exact", "logsumexp", "sound")
DEFAULT_TEMPERATURE = 10.0


@dataclass(frozen=True)
class Semantics:
    """A robustness semantics: ``name`` in ``SEMANTICS_NAMES`` and a ``temperature`` (1 / metres).

    Example:
        >>> import torch
        >>> s = Semantics("sound", 10.0)
        >>> x = torch.tensor([[0.0, 1.0, 0.5]])
        >>> bool(s.reduce_max(x, -1) <= 1.0) and bool(s.reduce_min(x, -1) <= 0.0)
        True
    """

    name: str = "exact"
    temperature: float = DEFAULT_TEMPERATURE

    def __post_init__(self):
        if self.name not in SEMANTICS_NAMES:
            raise ValueError(f"semantics must be one of {SEMANTICS_NAMES}, got {self.name!r}")
        t = self.temperature
        if isinstance(t, bool) or not isinstance(t, (int, float)) or not math.isfinite(t) or t <= 0:
            raise ValueError(f"temperature must be a positive finite number, got {t!r}")

    @property
    def exact(self) -> bool:
        return self.name == "exact"

    # ----- reductions over one dimension. Entries that do not take part are -inf for a max and
    # +inf for a min (padding); at least one entry along `dim` takes part.
    def reduce_max(self, x: torch.Tensor, dim: int) -> torch.Tensor:
        if self.name == "exact":
            return x.amax(dim)
        t = self.temperature
        if self.name == "logsumexp":
            return torch.logsumexp(x * t, dim) / t
        # sound: softmax-weighted mean, a convex combination (<= max).
        pad = x == -math.inf
        weights = torch.softmax(x * t, dim)
        return (weights * x.masked_fill(pad, 0.0)).sum(dim)

    def reduce_min(self, x: torch.Tensor, dim: int) -> torch.Tensor:
        if self.name == "exact":
            return x.amin(dim)
        t = self.temperature
        # both smooth semantics: -T^-1 logsumexp(-T x) <= min x.
        return -torch.logsumexp(x * -t, dim) / t

    # ----- cumulative reductions along the last dim (from index 0 up to each index), finite x.
    def cum_max(self, x: torch.Tensor) -> torch.Tensor:
        if self.name == "exact":
            return torch.cummax(x, -1).values
        t = self.temperature
        if self.name == "logsumexp":
            return torch.logcumsumexp(x * t, -1) / t
        # sound: running softmax-weighted mean. It is shift-equivariant, so shift x to y >= 1
        # and carry log(y) inside the log-cum-sum-exp to keep everything in log space (stable).
        shift = x.detach().amin(-1, keepdim=True) - 1.0
        y = x - shift
        num = torch.logcumsumexp(y * t + torch.log(y), -1)
        den = torch.logcumsumexp(y * t, -1)
        return shift + torch.exp(num - den)

    def cum_min(self, x: torch.Tensor) -> torch.Tensor:
        if self.name == "exact":
            return torch.cummin(x, -1).values
        t = self.temperature
        return -torch.logcumsumexp(x * -t, -1) / t

    def reduce(self, x: torch.Tensor, dim: int, op: str) -> torch.Tensor:
        return self.reduce_max(x, dim) if op == "max" else self.reduce_min(x, dim)

    def cum(self, x: torch.Tensor, op: str) -> torch.Tensor:
        return self.cum_max(x) if op == "max" else self.cum_min(x)

    # ----- n-ary boolean operators: a list of traces [B, T+1] -> [B, T+1].
    def combine(self, traces: list[torch.Tensor], op: str) -> torch.Tensor:
        if len(traces) == 1:
            return traces[0]
        if self.name == "exact" and len(traces) == 2:
            return torch.maximum(*traces) if op == "max" else torch.minimum(*traces)
        return self.reduce(torch.stack(torch.broadcast_tensors(*traces), -1), -1, op)

    # ----- temporal windows.
    def window(self, x: torch.Tensor, a: int, b: int | None, op: str) -> torch.Tensor:
        """``y[t] = op_{s in [t+a, t+b], cut at T} x[s]`` (``y[t] = x[T]`` if ``t + a > T``).

        ``op`` is ``"max"`` (eventually) or ``"min"`` (always); ``b=None`` means unbounded.
        """
        horizon = x.shape[-1] - 1
        if a > horizon:
            return x[..., -1:].expand_as(x)
        inside = horizon + 1 - a  # steps t whose window starts inside the path
        if b is None or b >= horizon:
            # Every window reaches the end: a reversed cumulative op.
            y = self.cum(x.flip(-1), op).flip(-1)[..., a:]
        elif a == b:
            y = x[..., a:]
        else:
            width = b - a + 1
            pad_value = -math.inf if op == "max" else math.inf
            if self.name == "exact":
                sign = 1.0 if op == "max" else -1.0
                padded = F.pad((x[..., a:] * sign).unsqueeze(-2), (0, width - 1), value=-math.inf)
                y = F.max_pool1d(padded, width, stride=1).squeeze(-2) * sign
            else:
                padded = F.pad(x[..., a:], (0, width - 1), value=pad_value)
                y = self.reduce(padded.unfold(-1, width, 1), -1, op)
        if inside == horizon + 1:
            return y
        return torch.cat([y, x[..., -1:].expand(*x.shape[:-1], horizon + 1 - inside)], -1)

    def shift(self, x: torch.Tensor, steps: int = 1) -> torch.Tensor:
        """Next: ``y[t] = x[min(t + steps, T)]``."""
        return self.window(x, steps, steps, "max")

    def until(self, left: torch.Tensor, right: torch.Tensor, a: int, b: int | None,
              release: bool = False) -> torch.Tensor:
        """Until (or, with ``release=True``, its dual Release) over interval ``[a, b]``.

        Until: ``y[t] = max_{t' in [t+a, t+b]} min(right[t'], min_{t <= s < t'} left[s])``.
        Release: ``y[t] = min_{t' in [t+a, t+b]} max(right[t'], max_{t <= s < t'} left[s])``,
        so that ``~(l U r) = (~l) R (~r)``. Windows are cut at ``T``; when ``t + a > T`` the
        only ``t'`` is the final step, held from ``t + a`` on: ``min(right[T], min left[t..T])``.
        Cost ``O(B T (b + 1))``; an unbounded interval is ``b = T``.
        """
        outer, inner = ("min", "max") if release else ("max", "min")
        horizon = left.shape[-1] - 1
        left, right = torch.broadcast_tensors(left, right)
        b = horizon if b is None else min(b, horizon + a)
        b = max(b, a)
        width = b + 1  # offsets k = t' - t in 0..b
        steps = torch.arange(horizon + 1, device=left.device)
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


_STATE = threading.local()


def get_semantics() -> Semantics:
    """The semantics in force: the innermost :func:`semantics` context, else exact."""
    stack = getattr(_STATE, "stack", None)
    return stack[-1] if stack else Semantics("exact", DEFAULT_TEMPERATURE)


def resolve_semantics(name: str | Semantics | None, temperature: float | None) -> Semantics:
    """Per-call arguments over the context: ``None`` keeps what the context says."""
    if isinstance(name, Semantics):
        return name if temperature is None else Semantics(name.name, temperature)
    current = get_semantics()
    if name is None and temperature is None:
        return current
    if name is not None and not isinstance(name, str):
        raise ValueError(f"semantics must be a name in {SEMANTICS_NAMES} or a Semantics, got {name!r}")
    return Semantics(current.name if name is None else name,
                     current.temperature if temperature is None else temperature)


@contextlib.contextmanager
def semantics(name: str = "exact", temperature: float = DEFAULT_TEMPERATURE):
    """Switch the robustness semantics for every formula evaluated inside the block.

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
    chosen = Semantics(name, temperature)
    stack = getattr(_STATE, "stack", None)
    if stack is None:
        stack = _STATE.stack = []
    stack.append(chosen)
    try:
        yield chosen
    finally:
        stack.pop()
