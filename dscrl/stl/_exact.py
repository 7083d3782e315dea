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
import torch.nn.functional as F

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


def exact_selection(node, predicate_trace, path, need, evaluate, semantics, predicates=None, predicate_key=None):
    """Exact robustness trace ``[B, need + 1]`` of the NNF ``node``, differentiable in ``path``.

    ``evaluate`` is :func:`dscrl.stl.formula._evaluate` (passed in to avoid an import cycle).
    When every predicate in ``predicates`` (name -> predicate) is *pointwise* (its value at step
    ``t`` of row ``b`` reads only ``path[b, t]``: ``Predicate.pointwise``), predicates are evaluated
    without autograd, and after the selection only the deciding samples are evaluated again with
    autograd, on a path of one state per output (row ``b`` kept, so per-row maps still apply): the
    backward pass then touches ``B (need + 1)`` states instead of every predicate at every step;
    and ``predicate_key`` (name -> :meth:`~dscrl.stl.predicates.Predicate.monotone_key` or
    ``None``), if given, lets windows over a predicate select on its cheaper key.
    """
    batch, steps = path.shape[0], path.shape[1]
    horizon = steps - 1
    names: list[str] = []  # every predicate evaluated, in order of first use (by trace or by key)
    traces: dict[str, torch.Tensor] = {}
    keys: dict[str, tuple | None] = {}
    grad_mode = torch.is_grad_enabled()
    pointwise = predicates is not None and all(
        getattr(predicates[name], "pointwise", False) for name in _names(node))

    def leaf_trace(name):
        if name not in traces:
            keyed = keys.get(name)
            if keyed is not None:  # already keyed: its values from the key, bit for bit
                traces[name] = keyed[1](keyed[0])
            else:
                with torch.set_grad_enabled(grad_mode and not pointwise):  # predicates keep their graph
                    traces[name] = predicate_trace(name)
            if name not in names:
                names.append(name)
        return traces[name].detach()

    def leaf_key(name):  # only without autograd (pointwise predicates), see _pointwise_selection
        if name not in keys:
            keys[name] = None if name in traces else predicate_key(name)
            if name not in names:
                names.append(name)
        return keys[name]

    if pointwise:
        return _pointwise_selection(node, leaf_trace, leaf_key if predicate_key else None, names, predicates,
                                    path, need, evaluate, semantics)

    if need > 0 and batch * (need + 1) * _widest_window(node, horizon) > _MAX_BACKTRACK:
        # A full trace of a formula with long windows: backtracking every step would gather
        # B (T+1) x width values; autograd through the exact kernels is cheaper here.
        return evaluate(node, semantics, predicate_trace, need, horizon)
    record: dict[int, torch.Tensor] = {}
    with torch.no_grad():
        root = evaluate(node, semantics, leaf_trace, need, horizon, record)
        if not grad_mode or not any(t.requires_grad for t in traces.values()):
            return root
        sources = _sources(node, record, names, batch, steps, need, path.device)
    stacked = torch.stack([v for name in names for v in (traces[name], -traces[name])])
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


def _pointwise_selection(node, leaf_trace, leaf_key, names, predicates, path, need, evaluate, semantics):
    batch, steps = path.shape[0], path.shape[1]
    horizon = steps - 1
    record: dict = {}
    with torch.no_grad():
        root = evaluate(node, semantics, leaf_trace, need, horizon, record, leaf_key)
    if not torch.is_grad_enabled():
        return root
    probe = path[:, :1]
    if not path.requires_grad and not any(predicates[n](probe).requires_grad for n in names):
        return root  # nothing to differentiate (e.g. a detached path with fixed predicates)
    with torch.no_grad():
        sources = _sources(node, record, names, batch, steps, need, path.device)
        which, rest = sources // (batch * steps), sources % (batch * steps)  # rest = b (T+1) + step
        sign = 1.0 - 2.0 * (which % 2).to(path.dtype)  # -1 for a negated predicate
        which = which // 2
        used = torch.bincount(which, minlength=len(names)).tolist()
    # One state per output, rows kept (the row of every output is its own: rest // steps == b).
    states = path.reshape(batch * steps, path.shape[-1]).index_select(0, rest).view(batch, need + 1, -1)
    evaluated = [j for j in range(len(names)) if used[j]]
    if len(evaluated) == 1:
        values = predicates[names[evaluated[0]]](states).reshape(-1)
    else:  # every output picks its own predicate's value: one gather across the stacked values
        column = torch.tensor([evaluated.index(j) if used[j] else 0 for j in range(len(names))],
                              device=which.device)  # predicate -> its row of stacked
        stacked = torch.stack([predicates[names[j]](states).reshape(-1) for j in evaluated])
        values = stacked.gather(0, column[which][None]).squeeze(0)
    values = (values * sign).view(batch, need + 1)  # x * -1 is -x exactly
    # Same numbers as the no-grad evaluation, bit for bit; the gradient of the deciding samples.
    return root + (values - values.detach())


def _sources(node, record, names, batch, steps, need, device):
    """Code of the predicate sample every output ``(b, t)``, ``t <= need``, was copied from:
    ``((2 j + negated) B + b) (T + 1) + step`` for predicate ``names[j]`` (row-major over ``b, t``)."""
    sources = torch.empty(batch * (need + 1), dtype=torch.long, device=device)
    if need == 0:  # robustness: every query is at step 0, which the root steps can keep as one int
        _backtrack_at(node, record, None, 0, None, sources, names, batch, steps)
        return sources
    b = torch.arange(batch, device=device).repeat_interleave(need + 1)
    t = torch.arange(need + 1, device=device).repeat(batch)
    _backtrack(node, record, b, t, torch.arange(batch * (need + 1), device=device), sources,
               names, batch, steps)
    return sources


def _backtrack_at(node, record, rows, t, pos, sources, names, batch, steps):
    """:func:`_backtrack` for queries that all ask the same step ``t`` (a Python int) of rows
    ``rows`` (``None``: every row, in order) at output positions ``pos`` (``None``: = rows).
    The nodes above the first window are asked at one step: their look-ups are column slices,
    and a window's deciding step is a first match along a row slice, without index tensors."""
    kind = node[0]
    if kind == "pred":
        j = names.index(node[1])
        base = (2 * j + int(node[2])) * batch * steps + t
        if rows is None:
            torch.arange(base, base + batch * steps, steps, device=sources.device, out=sources)
        else:
            sources[pos] = base + rows * steps
        return
    if kind == "next":
        child = node[1]
        _backtrack_at(child, record, rows, min(t + 1, record[id(child)].shape[-1] - 1), pos, sources,
                      names, batch, steps)
        return
    if kind not in ("comb", "win"):  # until: the general look-ups
        all_rows = torch.arange(batch, device=sources.device) if rows is None else rows
        _backtrack(node, record, all_rows, torch.full_like(all_rows, t), all_rows if pos is None else pos,
                   sources, names, batch, steps)
        return
    value = _node_trace(node, record)[0][:, t]
    if rows is not None:
        value = value[rows]
    if kind == "comb":
        children = node[2]
        candidates = torch.stack([record[id(c)][:, t] for c in children])
        if rows is not None:
            candidates = candidates[:, rows]
        choice = _first(candidates == value, 0)
        for i, child in enumerate(children):
            chosen = (choice == i).nonzero(as_tuple=True)[0]
            if chosen.numel() == 0:
                continue
            child_rows = chosen if rows is None else rows[chosen]
            _backtrack_at(child, record, child_rows, t, child_rows if pos is None else pos[chosen], sources,
                          names, batch, steps)
        return
    _, _, a, upper, child = node
    trace = record[id(child)]
    last = trace.shape[-1] - 1
    start = min(t + a, last)
    end = last if upper is None else max(min(t + upper, last), start)
    window = trace[:, start:end + 1]
    if rows is not None:
        window = window[rows]
    step = _first(window == value[:, None], 1) + start
    all_rows = torch.arange(batch, device=sources.device) if rows is None else rows
    _backtrack(child, record, all_rows, step, all_rows if pos is None else pos, sources, names, batch, steps)


def _node_trace(node, record):
    """The trace a parent's look-ups of ``node`` are matched against, and the op of a window:
    for a window taken over a predicate's key (formula._keyed_window), the window of keys and
    its op over keys (the predicate node's record is then the key trace)."""
    keyed = record.get(("key", id(node)))
    if keyed is not None:
        return keyed
    return record[id(node)], node[1] if node[0] == "win" else None


def _backtrack(node, record, b, t, pos, sources, names, batch, steps):
    """Route queries ``(b, t)`` (output positions ``pos``) down to the predicate samples."""
    if b.numel() == 0:
        return
    kind = node[0]
    if kind == "pred":
        j = names.index(node[1])
        sources[pos] = ((2 * j + int(node[2])) * batch + b) * steps + t
        return
    node_trace, window_op = _node_trace(node, record)
    value = node_trace[b, t]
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
        _, _, a, _, child = node
        op = window_op
        trace = record[id(child)]
        last = trace.shape[-1] - 1
        scan = torch.cummax if op == "max" else torch.cummin
        suffix = last - scan(trace.flip(-1), -1).indices  # [B, L]: deciding step of [s, last]
        start = (t + a).clamp(max=last)
        _backtrack(child, record, b, suffix[b, last - start], pos, sources, names, batch, steps)
        return
    if kind == "win":
        _, _, a, upper, child = node
        op = window_op
        trace = record[id(child)]
        last = trace.shape[-1] - 1
        if _by_scan(t.numel(), min(upper - a + 1, last + 1), trace):
            # Many queries: the deciding step of every window at once, O(B T).
            step = window_sources(trace, a, upper, op)[b, t]
            _backtrack(child, record, b, step, pos, sources, names, batch, steps)
            return
        width = (last + 1) if upper is None else min(upper - a + 1, last + 1)
        # Every window as a row of one strided view, past the end padded with the value the op
        # ignores: the first match is a real sample (the window's op is attained at one).
        cut = max(0, min(node_trace.shape[-1] - 1 + a, last) + width - 1 - last)
        if cut:
            trace = F.pad(trace, (0, cut), value=-math.inf if op == "max" else math.inf)
        start = (t + a).clamp(max=last)
        hit = _first(trace.unfold(-1, width, 1)[b, start] == value[:, None], 1)
        _backtrack(child, record, b, start + hit, pos, sources, names, batch, steps)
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
