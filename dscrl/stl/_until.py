"""Exact Until and Release in ``O(B T log w)``: windows of composed clamps.

Exact Until (see :meth:`dscrl.stl.semantics.Semantics.until` for the convention)::

    y[t] = max_{t' in [t+a, t+b], cut at T} min(right[t'], min_{t <= s < t'} left[s])

Since ``min`` distributes over the ``max`` of the terms, the part of the prefix before ``t + a``
comes out of every term (Donze, Ferrere and Maler, "Efficient Robust Monitoring for STL",
CAV 2013, section 4: a bounded Until is a ``G`` of the left operand over ``[t, t+a)`` and an
Until over ``[0, b - a]`` shifted by ``a``)::

    y[t] = min(G[0, a-1] left (t),  z[min(t + a, T)])          (no G part when a = 0)
    z[s] = max_{k in [0, w], s + k <= T} min(right[s+k], min left[s .. s+k-1]),   w = b - a

(for ``t + a > T`` this is ``min(right[T], min left[t..T])``, the held final state.) And ``z`` is
the backward recursion of the same paper written as a composition::

    z[s] = f_s(f_{s+1}(... f_{s+w-1}(right[s+w]))),     f_j(x) = max(right[j], min(left[j], x))

cut at ``T`` by taking ``f_T`` the constant ``right[T]`` and the identity past it. Each ``f_j`` is
a clamp ``x -> I(q, O(p, x))`` (``O`` = max, ``I`` = min for Until, swapped for Release) with
``p = right[j]``, ``q = O(right[j], left[j])``, and clamps are closed under composition::

    (p1, q1) o (p2, q2) = (I(q1, O(p1, p2)), I(q1, O(p1, q2)))

an associative (not commutative) operation, so every window of ``w`` consecutive clamps is
found by doubling: the composition over ``[s, s + 2^k)`` from two halves for ``k = 1, 2, ...``,
then the binary digits of ``w``. That is ``O(log w)`` vectorised passes, two elementwise ops
each, whatever ``T``; an unbounded Until is ``w = T - a``. Every value is a copy of one input
value (max and min select), so the result is the same number as the direct formula, bit for
bit. :func:`until_sources` runs the same passes carrying, for every output, which input sample
it was copied from (exact backtracking reads it).
"""

from __future__ import annotations

import math

import torch

__all__ = ["until_exact", "until_sources", "window_sources"]


def _ops(release):
    """(O, I, O-neutral, I-neutral): the outer and inner operator of Until (Release swaps them)."""
    if release:
        return torch.minimum, torch.maximum, math.inf, -math.inf
    return torch.maximum, torch.minimum, -math.inf, math.inf


def _layout(length, a, b, out_len):
    """Clamped interval and the range of ``z`` needed: ``(horizon, a, w, s0, n)`` with ``z`` read
    at ``s0 .. s0 + n - 1``."""
    horizon = length - 1
    b = horizon if b is None else min(b, horizon)
    b = max(b, a)
    out_len = horizon + 1 if out_len is None else min(out_len, horizon + 1)
    s0 = min(a, horizon)
    last = min(out_len - 1 + a, horizon)
    return horizon, out_len, b - a, s0, last - s0 + 1


def _clamps(left, right, s0, count, width, release):
    """The clamps ``f_j`` for ``j = s0 .. s0 + count + width - 2`` stacked ``[2, ..., n]`` (p, q):
    real for ``j < T``, the constant ``right[T]`` at ``T``, the identity past it."""
    outer, _, o_neutral, i_neutral = _ops(release)
    horizon = left.shape[-1] - 1
    end = min(s0 + count + width - 1, horizon + 1)  # exclusive; includes T when reached
    p = right[..., s0:end]
    q = outer(p, left[..., s0:end])
    pq = torch.stack([p, q])
    if end == horizon + 1:
        pq[1, ..., -1] = pq[0, ..., -1]  # f_T: the constant right[T]
    missing = count + width - 1 - (end - s0)
    if missing > 0:
        pad = torch.tensor([o_neutral, i_neutral], dtype=pq.dtype, device=pq.device)
        pad = pad.view(2, *([1] * (pq.dim() - 1))).expand(*pq.shape[:-1], missing)
        pq = torch.cat([pq, pad], -1)
    return pq


def _compose(f, g, outer, inner):
    """``f o g`` of stacked clamps (f earlier in time)."""
    return inner(f[1:2], outer(f[0:1], g))


def _windows(seq, width, count, combine):
    """``combine`` over every window ``[s, s + width)`` of ``seq`` (length ``count + width - 1``),
    ``s < count``, by doubling; ``combine`` associative, applied in time order."""
    result, offset, level, size, remaining = None, 0, seq, 1, width
    while True:
        if remaining & 1:
            part = tuple(x[..., offset:offset + count] for x in level)
            result = part if result is None else combine(result, part)
            offset += size
        remaining >>= 1
        if not remaining:
            return result
        level = combine(tuple(x[..., :-size] for x in level), tuple(x[..., size:] for x in level))
        size *= 2


def _z(left, right, horizon, w, s0, n, release):
    """``z[s0 .. s0 + n - 1]`` (see the module docstring)."""
    if w == 0:
        return right[..., s0:s0 + n]
    outer, inner, _, _ = _ops(release)
    pq = _clamps(left, right, s0, n, w, release)
    (pq,) = _windows((pq,), w, n, lambda f, g: (_compose(f[0], g[0], outer, inner),))
    x = right[..., min(s0 + w, horizon):min(s0 + w + n, horizon + 1)]
    if x.shape[-1] < n:  # arguments past T: the compositions there are constant, any x will do
        x = torch.cat([x, right[..., -1:].expand(*x.shape[:-1], n - x.shape[-1])], -1)
    return inner(pq[1], outer(pq[0], x))


def until_exact(left, right, a, b, release=False, out_len=None, prefix_window=None):
    """Exact ``left U[a,b] right`` (``release``: its dual) on steps ``0 .. out_len - 1``.

    ``prefix_window(x, a, b, op, out_len)`` is the exact sliding window (``Semantics.window``)
    used for ``G[0, a-1] left``. ``left`` and ``right`` have the same shape ``[..., T+1]``.
    """
    _, inner, _, _ = _ops(release)
    horizon, out_len, w, s0, n = _layout(left.shape[-1], a, b, out_len)
    z = _z(left, right, horizon, w, s0, n, release)
    if n < out_len:  # steps with t + a > T read z[T]
        z = torch.cat([z, z[..., -1:].expand(*z.shape[:-1], out_len - n)], -1)
    if a == 0:
        return z
    prefix = prefix_window(left, 0, a - 1, "max" if release else "min", out_len)
    return inner(prefix, z)


def until_sources(left, right, a, b, release=False):
    """For every step ``t`` of the full trace of exact ``left U[a,b] right`` (``[B, T+1]``
    inputs): the sample it equals, as a code ``[B, T+1]``: ``step`` for ``right[step]``,
    ``T + 1 + step`` for ``left[step]``. Ties keep the earlier sample."""
    outer, inner, _, _ = _ops(release)
    length = left.shape[-1]
    horizon, out_len, w, s0, n = _layout(length, a, b, None)
    steps = torch.arange(length, device=left.device)
    if w == 0:
        z, zi = right[..., s0:s0 + n], steps[s0:s0 + n].expand(*right.shape[:-1], n)
    else:
        pq = _clamps(left, right, s0, n, w, release)
        total = pq.shape[-1]
        j = torch.arange(s0, s0 + total, device=left.device).clamp(max=horizon)
        # q_j = O(right[j], left[j]): its source; p_j is right[j]; pads are never selected.
        q_from_left = (outer(right[..., s0:s0 + total], left[..., s0:s0 + total]) != right[..., s0:s0 + total])
        if q_from_left.shape[-1] < total:
            q_from_left = torch.cat([q_from_left, q_from_left.new_zeros(*q_from_left.shape[:-1],
                                                                        total - q_from_left.shape[-1])], -1)
        if s0 + total > horizon:
            q_from_left[..., horizon - s0] = False  # f_T is the constant right[T]
        codes = torch.stack([j.expand(pq.shape[1:]), torch.where(q_from_left, j + length, j)])
        beats_outer = torch.gt if not release else torch.lt  # strictly: ties keep the earlier

        def combine(f, g):
            (fv, fi), (gv, gi) = f, g
            m = outer(fv[0:1], gv)
            mi = torch.where(beats_outer(gv, fv[0:1]), gi, fi[0:1])
            v = inner(fv[1:2], m)
            vi = torch.where(beats_outer(m, fv[1:2]), fi[1:2], mi)  # I picks q1 when m beats it under O
            return v, vi

        pq, codes = _windows((pq, codes), w, n, combine)
        xs = steps[min(s0 + w, horizon):min(s0 + w + n, horizon + 1)]
        if xs.shape[-1] < n:
            xs = torch.cat([xs, xs.new_full((n - xs.shape[-1],), horizon)])
        x, xi = right[..., xs], xs.expand(*right.shape[:-1], n)
        m = outer(pq[0], x)
        mi = torch.where(beats_outer(x, pq[0]), xi, codes[0])
        z = inner(pq[1], m)
        zi = torch.where(beats_outer(m, pq[1]), codes[1], mi)
    if n < out_len:
        z = torch.cat([z, z[..., -1:].expand(*z.shape[:-1], out_len - n)], -1)
        zi = torch.cat([zi, zi[..., -1:].expand(*zi.shape[:-1], out_len - n)], -1)
    if a == 0:
        return zi
    op = "max" if release else "min"
    prefix_steps = window_sources(left, 0, a - 1, op)
    prefix = left.gather(-1, prefix_steps)
    # y = I(prefix, z): the prefix decides where it is strictly beyond z under I.
    decides = (prefix > z) if release else (prefix < z)
    return torch.where(decides, prefix_steps + length, zi)


def window_sources(x, a, b, op):
    """For every step ``t`` of ``x [B, T+1]``: the step of ``x`` that ``op`` (``"max"`` /
    ``"min"``) over the window ``[t+a, t+b]`` (cut at ``T``; ``x[T]`` when ``t + a > T``) picks
    (one of them on ties). ``O(B T)``: van Herk / Gil-Werman blocks of the window's width,
    with the indices of ``cummax`` / ``cummin``."""
    length = x.shape[-1]
    horizon = length - 1
    steps = torch.arange(length, device=x.device)
    if a > horizon:
        return steps.new_full(x.shape, horizon)
    b = horizon if b is None else min(b, horizon)
    width = b - a + 1
    shifted = x[..., a:]  # windows [s, s + width) of shifted, s = t
    inside = length - a
    blocks = -(-(inside + width - 1) // width)
    pad_value = -math.inf if op == "max" else math.inf
    padded = torch.cat([shifted, shifted.new_full((*shifted.shape[:-1], blocks * width - inside), pad_value)], -1)
    padded = padded.unflatten(-1, (blocks, width))
    scan = torch.cummax if op == "max" else torch.cummin
    base = (torch.arange(blocks, device=x.device) * width)[:, None]
    pre = scan(padded, -1)
    suf = scan(padded.flip(-1), -1)
    pre_v, pre_i = pre.values.flatten(-2), (pre.indices + base).flatten(-2)
    suf_v, suf_i = suf.values.flip(-1).flatten(-2), (width - 1 - suf.indices.flip(-1) + base).flatten(-2)
    pre_v, pre_i = pre_v[..., width - 1:width - 1 + inside], pre_i[..., width - 1:width - 1 + inside]
    suf_v, suf_i = suf_v[..., :inside], suf_i[..., :inside]
    later = (pre_v > suf_v) if op == "max" else (pre_v < suf_v)
    source = torch.where(later, pre_i, suf_i) + a
    if inside < length:
        source = torch.cat([source, source.new_full((*source.shape[:-1], length - inside), horizon)], -1)
    return source.clamp(max=horizon)
