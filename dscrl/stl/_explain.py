"""``Formula.explain``: the chain of arg-min / arg-max that decides the exact robustness of one path.

Diagnostics only (one path, Python over the few steps it visits); the batched robustness lives in
:mod:`dscrl.stl.formula` and :mod:`dscrl.stl.semantics`.
"""

from __future__ import annotations

import math

import torch

from dscrl.stl import formula as f
from dscrl.stl.semantics import Semantics

_EXACT = Semantics("exact")


def _exact_traces(root, path, table):
    """Exact trace ``[T+1]`` (float64 list) of every node of the original (not NNF) tree."""
    traces: dict[int, list[float]] = {}
    cache: dict[str, torch.Tensor] = {}

    def visit(node):
        if id(node) in traces:
            return traces[id(node)]
        kids = [torch.tensor(visit(c), dtype=torch.float64)[None] for c in node.children]
        if isinstance(node, f.Atom):
            if node.name not in cache:
                cache[node.name] = table[node.name](path).detach().to(torch.float64)
            out = cache[node.name]
        elif isinstance(node, f.Constant):
            out = torch.full((1, path.shape[1]), math.inf if node.value else -math.inf, dtype=torch.float64)
        elif isinstance(node, f.Not):
            out = -kids[0]
        elif isinstance(node, f.And):
            out = torch.stack(kids, -1).amin(-1)
        elif isinstance(node, f.Or):
            out = torch.stack(kids, -1).amax(-1)
        elif isinstance(node, f.Implies):
            out = torch.maximum(-kids[0], kids[1])
        elif isinstance(node, f.Next):
            out = torch.cat([kids[0][:, 1:], kids[0][:, -1:]], -1)
        elif isinstance(node, (f.Eventually, f.Always)):
            op = "max" if isinstance(node, f.Eventually) else "min"
            out = torch.tensor([[_window_value(kids[0][0].tolist(), t, node.a, node.b, op)[0]
                                 for t in range(path.shape[1])]], dtype=torch.float64)
        elif isinstance(node, f.Until):
            left, right = kids[0][0].tolist(), kids[1][0].tolist()
            out = torch.tensor([[_until_terms(left, right, t, node.a, node.b)[0]
                                 for t in range(path.shape[1])]], dtype=torch.float64)
        else:  # pragma: no cover
            raise TypeError(node)
        traces[id(node)] = out[0].tolist()
        return traces[id(node)]

    visit(root)
    return traces


def _window_steps(t, a, b, horizon):
    start = t + a
    if start > horizon:
        return [horizon]
    end = horizon if b is None else min(t + b, horizon)
    return list(range(start, end + 1))


def _window_value(values, t, a, b, op):
    steps = _window_steps(t, a, b, len(values) - 1)
    pick = max if op == "max" else min
    best = pick(steps, key=lambda s: values[s])
    return values[best], best, steps


def _until_terms(left, right, t, a, b):
    """Value of ``left U[a,b] right`` at t, the deciding t', and whether right or left decides."""
    horizon = len(left) - 1
    best = (-math.inf, None, None)
    for t_prime in _window_steps(t, a, b, horizon):
        held = t + a > horizon
        prefix_steps = list(range(t, horizon + 1)) if held else list(range(t, t_prime))
        prefix_min, prefix_step = math.inf, None
        for s in prefix_steps:
            if left[s] < prefix_min:
                prefix_min, prefix_step = left[s], s
        term = min(right[t_prime], prefix_min)
        if best[1] is None or term > best[0]:
            decided_by = ("right", t_prime) if right[t_prime] <= prefix_min else ("left", prefix_step)
            best = (term, t_prime, decided_by)
    return best


def _label(node, width=70):
    text = str(node)
    return text if len(text) <= width else text[: width - 3] + "..."


def explain_path(root, path, table, max_depth):
    traces = _exact_traces(root, path, table)
    horizon = path.shape[1] - 1
    rho = traces[id(root)][0]
    verdict = "satisfied" if rho > 0 else "violated" if rho < 0 else "on the boundary (robustness 0)"
    lines = [f"robustness {rho:+.4f}: {verdict}"]

    def say(node, t, depth, reason):
        lines.append(f"{'  ' * depth}{_label(node)} at step {t} = {traces[id(node)][t]:+.4f}: {reason}")

    def walk(node, t, depth):
        if depth > max_depth:
            lines.append(f"{'  ' * depth}... (deeper than max_depth={max_depth})")
            return
        if isinstance(node, f.Atom):
            say(node, t, depth, "predicate")
        elif isinstance(node, f.Constant):
            say(node, t, depth, "constant")
        elif isinstance(node, f.Not):
            say(node, t, depth, "negation of")
            walk(node.child, t, depth + 1)
        elif isinstance(node, (f.And, f.Or)):
            values = [traces[id(c)][t] for c in node.children]
            pick = min if isinstance(node, f.And) else max
            index = values.index(pick(values))
            word = "min" if isinstance(node, f.And) else "max"
            say(node, t, depth, f"{word} over {len(values)} operands, attained by operand {index + 1}")
            walk(node.children[index], t, depth + 1)
        elif isinstance(node, f.Implies):
            left, right = node.children
            if -traces[id(left)][t] >= traces[id(right)][t]:
                say(node, t, depth, "decided by the premise (its negation is larger)")
                walk(left, t, depth + 1)
            else:
                say(node, t, depth, "decided by the conclusion")
                walk(right, t, depth + 1)
        elif isinstance(node, f.Next):
            say(node, t, depth, "next step")
            walk(node.child, min(t + 1, horizon), depth + 1)
        elif isinstance(node, (f.Eventually, f.Always)):
            op = "max" if isinstance(node, f.Eventually) else "min"
            _, best, steps = _window_value(traces[id(node.child)], t, node.a, node.b, op)
            say(node, t, depth, f"{op} over steps {steps[0]}..{steps[-1]}, attained at step {best}")
            walk(node.child, best, depth + 1)
        elif isinstance(node, f.Until):
            left, right = node.children
            _, t_prime, (side, step) = _until_terms(traces[id(left)], traces[id(right)], t, node.a, node.b)
            if side == "right":
                say(node, t, depth, f"best release step {t_prime}, decided by the right operand there")
                walk(right, step, depth + 1)
            else:
                say(node, t, depth, f"best release step {t_prime}, decided by the left operand at step {step}")
                walk(left, step, depth + 1)

    walk(root, 0, 0)
    return "\n".join(lines)
