"""Exact (max/min) robustness as a *selection*, so that its gradient costs one gather.

Every exact robustness value is one predicate value, possibly negated, at one step: max, min
and negation only ever copy numbers. So the formula is evaluated once without autograd (the
kernels of :class:`dscrl.stl.semantics.Semantics` with ``"exact"``), then a vectorised
backtracking pass finds, for each output, the predicate sample it was copied from (the chain of
arg-max / arg-min, found by exact equality with the copied value), and the result is gathered
from the stacked predicate traces. That gather is differentiable and gives the usual
(sub)gradient of exact robustness -- the gradient of the deciding predicate at the deciding
step -- without a backward pass through every max and min of the tree.
"""

from __future__ import annotations

import math

import torch

from dscrl.stl._until import until_sources, window_sources

__all__ = ["exact_selection"]


_MAX_BACKTRACK = 2 ** 25  # gathered elements, about 256 MB of float64


def _widest_window(node, horizon) -> int:
    kind = node[0]
    if kind == "pred":
        return 1
    if kind == "comb":
        return max(_widest_window(c, horizon) for c in node[2])
    if kind == "next":
        return _widest_window(node[1], horizon)
    if kind == "win":
        _, _, a, b, child = node
        # A window that reaches the end is backtracked by a suffix scan: no gather of its width;
        # wide windows asked at many steps by one pass (_by_scan): at most 4 values per step.
        width = 1 if b is None or b >= horizon else min(b - a + 1, horizon + 1, 4)
        return max(width, _widest_window(child, horizon))
    _, _, a, b, left, right = node
    width = min(horizon + 1 if b is None else min(b, horizon) + 1, 4)  # until_sources: a few per step
    return max(width, _widest_window(left, horizon), _widest_window(right, horizon))


def _by_scan(queries, width, trace) -> bool:
    """Whether ``queries`` look-ups in windows of ``width`` are cheaper as one pass over every
    step of ``trace`` (``[B, L]``) than as a gather of ``queries x width`` values."""
    return queries * width > 4 * trace.numel()


def _first(match: torch.Tensor, dim: int) -> torch.Tensor:
    """Index of the first True along ``dim`` (every row has one). ``max`` over a bool tensor
    returns the first maximal index, and is several times faster than ``argmax`` of a cast."""
    return match.max(dim).indices


def exact_selection(node, predicate_trace, path, need, evaluate, semantics, predicates=None):
    """Exact robustness trace ``[B, need + 1]`` of the NNF ``node``, differentiable in ``path``.

    ``evaluate`` is :func:`dscrl.stl.formula._evaluate` (passed in to avoid an import cycle).
    When every predicate in ``predicates`` (name -> predicate) is *pointwise* (its value at step
    ``t`` of row ``b`` reads only ``path[b, t]``: ``Predicate.pointwise``), predicates are evaluated
    without autograd, and after the selection only the deciding samples are evaluated again with
    autograd, on a path of one state per output (row ``b`` kept, so per-row maps still apply): the
    backward pass then touches ``B (need + 1)`` states instead of every predicate at every step.
    """
    batch, steps = path.shape[0], path.shape[1]
    horizon = steps - 1
    names: list[str] = []
    traces: list[torch.Tensor] = []
    grad_mode = torch.is_grad_enabled()
    pointwise = predicates is not None and all(
        getattr(predicates[name], "pointwise", False) for name in _names(node))

    def leaf_trace(name):
        if name not in names:
            with torch.set_grad_enabled(grad_mode and not pointwise):  # predicates keep their graph
                traces.append(predicate_trace(name))
            names.append(name)
        return traces[names.index(name)].detach()

    if pointwise:
        return _pointwise_selection(node, leaf_trace, names, predicates, path, need, evaluate, semantics)

    if need > 0 and batch * (need + 1) * _widest_window(node, horizon) > _MAX_BACKTRACK:
        # A full trace of a formula with long windows: backtracking every step would gather
        # B (T+1) x width values; autograd through the exact kernels is cheaper here.
        return evaluate(node, semantics, predicate_trace, need, horizon)
    record: dict[int, torch.Tensor] = {}
    with torch.no_grad():
        root = evaluate(node, semantics, leaf_trace, need, horizon, record)
        if not grad_mode or not any(t.requires_grad for t in traces):
            return root
        device = path.device
        sources = torch.empty(batch * (need + 1), dtype=torch.long, device=device)
        b = torch.arange(batch, device=device).repeat_interleave(need + 1)
        t = torch.arange(need + 1, device=device).repeat(batch)
        _backtrack(node, record, b, t, torch.arange(batch * (need + 1), device=device), sources,
                   names, batch, steps)
    stacked = torch.stack([v for trace in traces for v in (trace, -trace)])
    return stacked.flatten()[sources].view(batch, need + 1)


def _names(node) -> set[str]:
    kind = node[0]
    if kind == "pred":
        return {node[1]}
    if kind == "comb":
        return set().union(*(_names(c) for c in node[2]))
    if kind == "next":
        return _names(node[1])
    if kind == "win":
        return _names(node[4])
    return _names(node[4]) | _names(node[5])


def _pointwise_selection(node, leaf_trace, names, predicates, path, need, evaluate, semantics):
    batch, steps = path.shape[0], path.shape[1]
    horizon = steps - 1
    record: dict[int, torch.Tensor] = {}
    with torch.no_grad():
        root = evaluate(node, semantics, leaf_trace, need, horizon, record)
    if not torch.is_grad_enabled():
        return root
    probe = path[:, :1]
    if not path.requires_grad and not any(predicates[n](probe).requires_grad for n in names):
        return root  # nothing to differentiate (e.g. a detached path with fixed predicates)
    device = path.device
    with torch.no_grad():
        sources = torch.empty(batch * (need + 1), dtype=torch.long, device=device)
        b = torch.arange(batch, device=device).repeat_interleave(need + 1)
        t = torch.arange(need + 1, device=device).repeat(batch)
        _backtrack(node, record, b, t, torch.arange(batch * (need + 1), device=device), sources,
                   names, batch, steps)
        which, rest = sources // (batch * steps), sources % (batch * steps)
        step = rest % steps  # the row of every output is its own: rest // steps == b
        negated = (which % 2).bool()
        which = which // 2
    states = path[b, step].view(batch, need + 1, path.shape[-1])  # one state per output, rows kept
    values = None
    for j, name in enumerate(names):
        chosen = which == j
        if not bool(chosen.any()):
            continue
        value = predicates[name](states).reshape(-1)
        values = value if values is None else torch.where(chosen, value, values)
    values = torch.where(negated, -values, values).view(batch, need + 1)
    # Same numbers as the no-grad evaluation, bit for bit; the gradient of the deciding samples.
    return root + (values - values.detach())


def _backtrack(node, record, b, t, pos, sources, names, batch, steps):
    """Route queries ``(b, t)`` (output positions ``pos``) down to the predicate samples."""
    if b.numel() == 0:
        return
    kind = node[0]
    if kind == "pred":
        j = names.index(node[1])
        sources[pos] = ((2 * j + int(node[2])) * batch + b) * steps + t
        return
    value = record[id(node)][b, t]
    if kind == "comb":
        children = node[2]
        candidates = torch.stack([record[id(c)][b, t] for c in children])
        choice = _first(candidates == value, 0)
        for i, child in enumerate(children):
            chosen = (choice == i).nonzero(as_tuple=True)[0]
            _backtrack(child, record, b[chosen], t[chosen], pos[chosen], sources, names, batch, steps)
        return
    if kind == "next":
        child = node[1]
        last = record[id(child)].shape[-1] - 1
        _backtrack(child, record, b, (t + 1).clamp(max=last), pos, sources, names, batch, steps)
        return
    if kind == "win" and (node[3] is None or node[3] >= record[id(node[4])].shape[-1] - 1):
        # Every window [t + a, end] reaches the end of the child's trace: the deciding step of
        # each is a suffix arg-max (arg-min), one reversed cumulative scan for all queries.
        _, op, a, _, child = node
        trace = record[id(child)]
        last = trace.shape[-1] - 1
        scan = torch.cummax if op == "max" else torch.cummin
        suffix = last - scan(trace.flip(-1), -1).indices  # [B, L]: deciding step of [s, last]
        start = (t + a).clamp(max=last)
        _backtrack(child, record, b, suffix[b, last - start], pos, sources, names, batch, steps)
        return
    if kind == "win":
        _, op, a, upper, child = node
        trace = record[id(child)]
        last = trace.shape[-1] - 1
        if _by_scan(t.numel(), min(upper - a + 1, last + 1), trace):
            # Many queries: the deciding step of every window at once, O(B T).
            step = window_sources(trace, a, upper, op)[b, t]
            _backtrack(child, record, b, step, pos, sources, names, batch, steps)
            return
        start = (t + a).clamp(max=last)
        end = torch.full_like(t, last) if upper is None else (t + upper).clamp(max=last)
        width = (last + 1) if upper is None else min(upper - a + 1, last + 1)
        index = torch.minimum(start[:, None] + torch.arange(width, device=t.device), end[:, None])
        hit = _first(trace[b[:, None], index] == value[:, None], 1)
        step = index.gather(1, hit[:, None]).squeeze(1)
        _backtrack(child, record, b, step, pos, sources, names, batch, steps)
        return
    if kind == "until":
        _, release, a, upper, left, right = node
        left_trace, right_trace = record[id(left)], record[id(right)]
        last = left_trace.shape[-1] - 1
        upper = last if upper is None else min(upper, last)
        width = max(upper, a) + 1
        if _by_scan(t.numel(), width, left_trace):
            # Many queries: the deciding sample of every step at once, O(B T log w).
            code = until_sources(left_trace, right_trace, a, upper, release)[b, t]
            by_right = code <= last
            for child, chosen, step in ((right, by_right, code), (left, ~by_right, code - (last + 1))):
                chosen = chosen.nonzero(as_tuple=True)[0]
                _backtrack(child, record, b[chosen], step[chosen], pos[chosen], sources, names, batch, steps)
            return
        offsets = torch.arange(width, device=t.device)
        index = (t[:, None] + offsets).clamp(max=last)
        left_w, right_w = left_trace[b[:, None], index], right_trace[b[:, None], index]
        inner_scan = torch.cummax if release else torch.cummin
        neutral = -math.inf if release else math.inf
        prefix = inner_scan(left_w, 1).values
        prefix = torch.cat([torch.full_like(prefix[:, :1], neutral), prefix[:, :-1]], 1)
        pick = torch.maximum if release else torch.minimum
        terms = pick(right_w[:, a:], prefix[:, a:])
        t_prime = t[:, None] + a + offsets[None, : width - a]
        valid = (t_prime <= last) | ((t[:, None] + a > last) & (offsets[None, : width - a] == 0))
        j = _first((terms == value[:, None]) & valid, 1)
        k = a + j  # offset of the deciding t'
        by_right = right_w.gather(1, k[:, None]).squeeze(1) == value
        chosen = by_right.nonzero(as_tuple=True)[0]
        step = index.gather(1, k[:, None]).squeeze(1)
        _backtrack(right, record, b[chosen], step[chosen], pos[chosen], sources, names, batch, steps)
        chosen = (~by_right).nonzero(as_tuple=True)[0]
        if chosen.numel():
            before = offsets[None, :] < k[chosen, None]
            hit = _first((left_w[chosen] == value[chosen, None]) & before, 1)
            step = index[chosen].gather(1, hit[:, None]).squeeze(1)
            _backtrack(left, record, b[chosen], step, pos[chosen], sources, names, batch, steps)
        return
    raise AssertionError(f"constant {node!r} below the root")
