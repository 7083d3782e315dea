"""Robustness of dscrl.stl against an independent loop-over-time monitor, a Boolean monitor and rtamt.

The reference below is deliberately naive: python floats, one time step at a time, the
definitions written out as in docs/stl.md (windows inclusive, cut at the end of the path, a
window that starts past the end sees the final step only).
"""

import math

import pytest
import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from dscrl.stl import (
    FALSE, TRUE, Always, And, Atom, CirclePredicate, Constant, Eventually, F, G, Implies,
    LinearPredicate, Next, Not, Or, UnboundPredicateError, Until, parse, semantics,
)
from dscrl.stl.semantics import Semantics, get_semantics

PREDICATES = {
    "A": LinearPredicate([1.0, 0.0], 0.1),  # x >= 0.1
    "B": LinearPredicate([0.0, -1.0], -0.3),  # y <= 0.3
    "C": LinearPredicate([1.0, 1.0], -0.2),  # x + y >= -0.2
    "D": CirclePredicate((0.2, -0.1), 0.6),
}
RTAMT_ATOMS = {"A": "(x >= 0.1)", "B": "(y <= 0.3)", "C": "(x + y >= -0.2)"}


# ----------------------------------------------------------------------------- reference monitors
def window_steps(t, a, b, horizon):
    if t + a > horizon:
        return [horizon]
    end = horizon if b is None else min(t + b, horizon)
    return list(range(t + a, end + 1))


def reference_trace(node, values, horizon):
    """Exact robustness at every step, by the definitions, one step at a time."""
    if isinstance(node, Constant):
        return [math.inf if node.value else -math.inf] * (horizon + 1)
    if isinstance(node, Atom):
        return list(values[node.name])
    kids = [reference_trace(c, values, horizon) for c in node.children]
    out = []
    for t in range(horizon + 1):
        if isinstance(node, Not):
            out.append(-kids[0][t])
        elif isinstance(node, And):
            out.append(min(k[t] for k in kids))
        elif isinstance(node, Or):
            out.append(max(k[t] for k in kids))
        elif isinstance(node, Implies):
            out.append(max(-kids[0][t], kids[1][t]))
        elif isinstance(node, Next):
            out.append(kids[0][min(t + 1, horizon)])
        elif isinstance(node, Eventually):
            out.append(max(kids[0][s] for s in window_steps(t, node.a, node.b, horizon)))
        elif isinstance(node, Always):
            out.append(min(kids[0][s] for s in window_steps(t, node.a, node.b, horizon)))
        elif isinstance(node, Until):
            left, right = kids
            if t + node.a > horizon:  # held final state: right at T, left on [t, T]
                out.append(min(right[horizon], min(left[t:])))
                continue
            best = -math.inf
            for t_prime in window_steps(t, node.a, node.b, horizon):
                best = max(best, min([right[t_prime]] + left[t:t_prime]))
            out.append(best)
        else:
            raise TypeError(node)
    return out


def reference_satisfied(node, holds, t, horizon):
    """Boolean satisfaction at step t, predicates true where their value is > 0."""
    if isinstance(node, Constant):
        return node.value
    if isinstance(node, Atom):
        return holds[node.name][t]
    c = node.children
    if isinstance(node, Not):
        return not reference_satisfied(c[0], holds, t, horizon)
    if isinstance(node, And):
        return all(reference_satisfied(k, holds, t, horizon) for k in c)
    if isinstance(node, Or):
        return any(reference_satisfied(k, holds, t, horizon) for k in c)
    if isinstance(node, Implies):
        return (not reference_satisfied(c[0], holds, t, horizon)) or reference_satisfied(c[1], holds, t, horizon)
    if isinstance(node, Next):
        return reference_satisfied(c[0], holds, min(t + 1, horizon), horizon)
    if isinstance(node, Eventually):
        return any(reference_satisfied(c[0], holds, s, horizon) for s in window_steps(t, node.a, node.b, horizon))
    if isinstance(node, Always):
        return all(reference_satisfied(c[0], holds, s, horizon) for s in window_steps(t, node.a, node.b, horizon))
    if isinstance(node, Until):
        if t + node.a > horizon:
            return reference_satisfied(c[1], holds, horizon, horizon) and all(
                reference_satisfied(c[0], holds, s, horizon) for s in range(t, horizon + 1))
        for t_prime in window_steps(t, node.a, node.b, horizon):
            if reference_satisfied(c[1], holds, t_prime, horizon) and all(
                    reference_satisfied(c[0], holds, s, horizon) for s in range(t, t_prime)):
                return True
        return False
    raise TypeError(node)


# ----------------------------------------------------------------------------- strategies
def intervals(bounded=False):
    upper = (lambda a: st.integers(a, a + 6)) if bounded else (
        lambda a: st.one_of(st.none(), st.integers(a, a + 6)))
    return st.integers(0, 4).flatmap(lambda a: st.tuples(st.just(a), upper(a)))


def formulas(atoms=("A", "B", "C", "D"), constants=True, bounded=False):
    leaves = st.sampled_from([Atom(n) for n in atoms])
    if constants:
        leaves = st.one_of(leaves, st.sampled_from([TRUE, FALSE]))

    def extend(children):
        return st.one_of(
            children.map(Not),
            st.lists(children, min_size=2, max_size=3).map(lambda cs: And(*cs)),
            st.lists(children, min_size=2, max_size=3).map(lambda cs: Or(*cs)),
            st.tuples(children, children).map(lambda p: Implies(*p)),
            children.map(Next),
            st.tuples(children, intervals(bounded)).map(lambda p: Eventually(p[0], *p[1])),
            st.tuples(children, intervals(bounded)).map(lambda p: Always(p[0], *p[1])),
            st.tuples(children, children, intervals(bounded)).map(lambda p: Until(p[0], p[1], *p[2])),
        )

    return st.recursive(leaves, extend, max_leaves=7)


def make_paths(seed, batch, horizon, dtype=torch.float64):
    g = torch.Generator().manual_seed(seed)
    return (torch.rand(batch, horizon + 1, 2, generator=g, dtype=dtype) - 0.5) * 1.6


def predicate_values(path):
    return {name: p(path) for name, p in PREDICATES.items()}


SETTINGS = settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])


# ----------------------------------------------------------------------------- properties
@SETTINGS
@given(phi=formulas(), seed=st.integers(0, 2**31 - 1), horizon=st.integers(0, 12))
def test_exact_trace_equals_loop_reference(phi, seed, horizon):
    path = make_paths(seed, 3, horizon)
    values = predicate_values(path)
    got = phi.trace(path, semantics="exact", predicates=PREDICATES)
    assert got.shape == (3, horizon + 1)
    for i in range(3):
        want = reference_trace(phi, {k: v[i].tolist() for k, v in values.items()}, horizon)
        torch.testing.assert_close(got[i], torch.tensor(want, dtype=torch.float64), atol=1e-9, rtol=0)


@SETTINGS
@given(phi=formulas(), seed=st.integers(0, 2**31 - 1), horizon=st.integers(0, 12))
def test_sign_of_exact_robustness_agrees_with_boolean_satisfaction(phi, seed, horizon):
    path = make_paths(seed, 4, horizon)
    values = predicate_values(path)
    rho = phi.robustness(path, predicates=PREDICATES)
    for i in range(4):
        holds = {k: (v[i] > 0).tolist() for k, v in values.items()}
        if rho[i] != 0:  # random real predicate values: 0 only for exact ties, skip those
            assert bool(rho[i] > 0) == reference_satisfied(phi, holds, 0, horizon), (str(phi), rho[i])


@SETTINGS
@given(phi=formulas(), seed=st.integers(0, 2**31 - 1), horizon=st.integers(0, 12),
       temperature=st.floats(0.1, 100.0))
def test_sound_semantics_never_exceeds_exact(phi, seed, horizon, temperature):
    path = make_paths(seed, 4, horizon)
    exact = phi.trace(path, semantics="exact", predicates=PREDICATES)
    sound = phi.trace(path, semantics="sound", temperature=temperature, predicates=PREDICATES)
    finite = torch.isfinite(exact)
    assert (sound[finite] <= exact[finite] + 1e-9).all(), str(phi)
    assert torch.equal(sound[~finite], exact[~finite])


@SETTINGS
@given(phi=formulas(), seed=st.integers(0, 2**31 - 1), horizon=st.integers(0, 12))
def test_smooth_semantics_approach_exact_as_temperature_grows(phi, seed, horizon):
    path = make_paths(seed, 2, horizon)
    exact = phi.robustness(path, predicates=PREDICATES)
    finite = torch.isfinite(exact)
    for name in ("logsumexp", "sound"):
        errors = [(phi.robustness(path, semantics=name, temperature=t, predicates=PREDICATES) - exact)[finite]
                  .abs().max().item() if finite.any() else 0.0 for t in (1e2, 1e4, 1e6)]
        # logsumexp: each operator is off by at most log(n)/T, so the error shrinks like 1/T.
        assert errors[-1] < 1e-3, (name, str(phi), errors)


@SETTINGS
@given(phi=formulas(), seed=st.integers(0, 2**31 - 1), horizon=st.integers(0, 12),
       name=st.sampled_from(["exact", "logsumexp", "sound"]))
def test_gradients_reach_the_path_and_are_finite(phi, seed, horizon, name):
    path = make_paths(seed, 3, horizon, dtype=torch.float32).requires_grad_(True)
    rho = phi.robustness(path, semantics=name, temperature=5.0, predicates=PREDICATES)
    assert rho.dtype == torch.float32
    if not rho.requires_grad:  # the formula folded to true/false: +-inf, no path dependence
        assert torch.isinf(rho).all()
        return
    rho.sum().backward()
    assert torch.isfinite(path.grad).all(), str(phi)


# ----------------------------------------------------------------------------- rtamt
def to_rtamt(node, horizon):
    """rtamt syntax; rtamt has no [a, inf) interval, so it becomes [a, T] (the same once cut)."""
    if isinstance(node, Atom):
        return RTAMT_ATOMS[node.name]
    c = [to_rtamt(k, horizon) for k in node.children]

    def interval(n):
        if n.a == 0 and n.b is None:
            return ""
        return f"[{n.a}:{max(horizon, n.a) if n.b is None else n.b}]"

    if isinstance(node, Not):
        return f"(not {c[0]})"
    if isinstance(node, And):
        return "(" + " and ".join(c) + ")"
    if isinstance(node, Or):
        return "(" + " or ".join(c) + ")"
    if isinstance(node, Implies):
        return f"({c[0]} implies {c[1]})"
    if isinstance(node, Next):
        return f"(next {c[0]})"
    if isinstance(node, Eventually):
        return f"(eventually{interval(node)} {c[0]})"
    if isinstance(node, Always):
        return f"(always{interval(node)} {c[0]})"
    if isinstance(node, Until):
        return f"({c[0]} until{interval(node)} {c[1]})"
    raise TypeError(node)


def reach(node):
    """Latest step the value at 0 reads. On a path at least this long no window of a bounded
    formula is empty, and there rtamt (which uses +-inf for empty windows) and we agree."""
    inner = max((reach(c) for c in node.children), default=0)
    if isinstance(node, Next):
        return 1 + inner
    if isinstance(node, (Eventually, Always, Until)):
        return (node.a if node.b is None else node.b) + inner
    return inner


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(phi=formulas(atoms=("A", "B", "C"), constants=False, bounded=True),
       seed=st.integers(0, 2**31 - 1), extra=st.integers(0, 4))
def test_exact_robustness_matches_rtamt_on_random_formulas(phi, seed, extra):
    rtamt = pytest.importorskip("rtamt")
    horizon = max(reach(phi), 1) + extra  # rtamt needs two samples at least
    path = make_paths(seed, 2, horizon)
    ours = phi.robustness(path, predicates=PREDICATES)
    spec = rtamt.StlDiscreteTimeSpecification()
    spec.declare_var("x", "float")
    spec.declare_var("y", "float")
    spec.spec = to_rtamt(phi, horizon)
    spec.parse()
    for i in range(2):
        result = spec.evaluate({"time": list(range(horizon + 1)), "x": path[i, :, 0].tolist(),
                                "y": path[i, :, 1].tolist()})
        assert abs(result[0][1] - ours[i].item()) <= 1e-6, (str(phi), spec.spec, result[0][1], ours[i].item())


def test_rtamt_agrees_on_nested_until_and_next():
    rtamt = pytest.importorskip("rtamt")
    phi = parse("G[0,3](A U[1,4] X B) | F[2,5](C U[0,2] ~A)")
    horizon = reach(phi) + 2
    spec = rtamt.StlDiscreteTimeSpecification()
    spec.declare_var("x", "float")
    spec.declare_var("y", "float")
    spec.spec = to_rtamt(phi, horizon)
    spec.parse()
    path = make_paths(7, 16, horizon)
    ours = phi.robustness(path, predicates=PREDICATES)
    for i in range(16):
        result = spec.evaluate({"time": list(range(horizon + 1)), "x": path[i, :, 0].tolist(),
                                "y": path[i, :, 1].tolist()})
        assert abs(result[0][1] - ours[i].item()) <= 1e-6


# ----------------------------------------------------------------------------- the convention
def trace_of(text, values):
    x = torch.tensor(values, dtype=torch.float64)
    path = torch.stack([x + 0.1, torch.zeros_like(x)], -1)[None]  # A's value is exactly `values`
    return parse(text).trace(path, predicates=PREDICATES)[0].tolist()


def test_window_is_cut_at_the_end_of_the_path():
    values = [0.0, 1.0, 2.0, 3.0, 4.0, 5.0]
    assert trace_of("F[1,3] A", values) == pytest.approx([3.0, 4.0, 5.0, 5.0, 5.0, 5.0])
    assert trace_of("G[1,3] A", values) == pytest.approx([1.0, 2.0, 3.0, 4.0, 5.0, 5.0])
    assert trace_of("G A", values) == pytest.approx(values)
    assert trace_of("F A", [3.0, 1.0, 2.0, 0.0]) == [3.0, 2.0, 2.0, 0.0]


def test_window_starting_past_the_end_sees_the_final_step():
    values = [0.0, 1.0, 2.0, -1.0]
    assert trace_of("F[2,5] A", values) == pytest.approx([2.0, -1.0, -1.0, -1.0])
    assert trace_of("X A", values) == pytest.approx([1.0, 2.0, -1.0, -1.0])


def test_until_requires_left_strictly_before_the_release_step():
    x = torch.tensor([[0.5, 0.0], [0.5, 0.0], [-0.5, 0.0], [-0.5, 0.0]], dtype=torch.float64)[None]
    # A (x >= 0.1) holds at 0, 1; ~A holds from 2: A U ~A holds at 0 (released at 2).
    assert parse("A U ~A").robustness(x, predicates=PREDICATES).item() == pytest.approx(0.4)
    # release only allowed in [3, 4]: A fails at step 2 < 3.
    assert parse("A U[3,4] ~A").robustness(x, predicates=PREDICATES).item() == pytest.approx(-0.6)


def test_true_and_false_fold_to_infinite_robustness():
    path = make_paths(0, 2, 5)
    assert (TRUE.robustness(path) == math.inf).all()
    assert (parse("A | true").robustness(path, predicates=PREDICATES) == math.inf).all()
    torch.testing.assert_close(parse("A & true").trace(path, predicates=PREDICATES),
                               PREDICATES["A"](path))
    assert (parse("~true").robustness(path) == -math.inf).all()


# ----------------------------------------------------------------------------- API behaviour
def test_semantics_context_manager_switches_and_restores():
    phi = F("A", 0, 4) & G("B", 0, 4)
    path = make_paths(3, 5, 8)
    exact = phi.robustness(path, predicates=PREDICATES)
    with semantics("sound", temperature=3.0):
        assert get_semantics() == Semantics("sound", 3.0)
        sound = phi.robustness(path, predicates=PREDICATES)
        with semantics("logsumexp", temperature=7.0):
            lse = phi.robustness(path, predicates=PREDICATES)
        # a per-call argument wins over the context
        assert torch.equal(phi.robustness(path, semantics="exact", predicates=PREDICATES), exact)
        assert torch.equal(phi.robustness(path, predicates=PREDICATES), sound)
    assert get_semantics().name == "exact"
    assert (sound <= exact + 1e-12).all() and not torch.equal(sound, exact)
    assert not torch.equal(lse, sound)
    torch.testing.assert_close(
        lse, phi.robustness(path, semantics="logsumexp", temperature=7.0, predicates=PREDICATES))


def test_bad_semantics_and_temperature_are_refused():
    with pytest.raises(ValueError, match="semantics must be one of"):
        F("A").robustness(make_paths(0, 1, 3), semantics="smooth", predicates=PREDICATES)
    with pytest.raises(ValueError, match="temperature must be a positive"):
        F("A").robustness(make_paths(0, 1, 3), semantics="sound", temperature=0.0, predicates=PREDICATES)


def test_unbound_predicate_error_lists_the_known_names():
    phi = parse("F A & G avoid", predicates={"A": PREDICATES["A"]})
    with pytest.raises(UnboundPredicateError, match=r"'avoid'.*known names: 'A'") as info:
        phi.robustness(make_paths(0, 1, 3))
    assert isinstance(info.value, KeyError)
    rho = phi.robustness(make_paths(0, 1, 3), predicates={"avoid": PREDICATES["B"]})
    assert rho.shape == (1,)


def test_late_binding_overrides_the_tree_binding_for_one_call():
    path = make_paths(1, 4, 6)
    phi = parse("F A", predicates={"A": PREDICATES["A"]})
    rebound = phi.robustness(path, predicates={"A": PREDICATES["B"]})
    torch.testing.assert_close(rebound, PREDICATES["B"](path).amax(1))
    torch.testing.assert_close(phi.robustness(path), PREDICATES["A"](path).amax(1))
    assert phi.bind({"A": PREDICATES["C"]}) == phi  # equality is syntactic


def test_bad_paths_are_refused_with_the_shape():
    phi = parse("F A", predicates=PREDICATES)
    with pytest.raises(ValueError, match=r"path\[None\]"):
        phi.robustness(torch.zeros(5, 2))
    with pytest.raises(ValueError, match="floating point"):
        phi.robustness(torch.zeros(1, 5, 2, dtype=torch.long))
    with pytest.raises(ValueError, match="reads state dims"):
        phi.robustness(torch.zeros(1, 5, 1))


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_trace_keeps_the_dtype_and_device_of_the_path(dtype):
    devices = ["cpu"] + (["cuda"] if torch.cuda.is_available() else [])
    phi = parse("G[0,5](F[0,3] A & F[0,3] D) & (B U[1,3] C)", predicates=PREDICATES)
    for device in devices:
        path = make_paths(0, 4, 10, dtype=dtype).to(device)
        for name in ("exact", "logsumexp", "sound"):
            trace = phi.trace(path, semantics=name)
            assert trace.dtype == dtype and trace.device == path.device


def test_explain_names_the_deciding_predicate_and_step():
    values = [0.5, 0.4, -0.3, 0.6, 0.7]
    x = torch.tensor(values, dtype=torch.float64)
    path = torch.stack([x + 0.1, torch.zeros_like(x)], -1)[None]
    phi = parse("G[0,4] A & F B", predicates=PREDICATES)
    text = phi.explain(path)
    assert text.splitlines()[0].startswith("robustness -0.3000: violated")
    assert "attained at step 2" in text and text.splitlines()[-1].strip().startswith("A at step 2 = -0.3000")
    with pytest.raises(ValueError, match="one path"):
        phi.explain(make_paths(0, 2, 4))


def test_large_batch_is_one_vectorised_pass():
    # B = 4096, T = 200 on the CPU: a Python loop over B or T would take far longer than this.
    import time

    phi = parse("G[0,100](F[0,100] A & F[0,100] B & F[0,100] D) & G C", predicates=PREDICATES)
    path = make_paths(0, 4096, 200, dtype=torch.float32).requires_grad_(True)
    start = time.perf_counter()
    phi.robustness(path, semantics="sound").sum().backward()
    assert time.perf_counter() - start < 20.0
    assert torch.isfinite(path.grad).all()


@SETTINGS
@given(phi=formulas(), seed=st.integers(0, 2**31 - 1), horizon=st.integers(0, 12),
       name=st.sampled_from(["exact", "logsumexp", "sound"]))
def test_robustness_is_the_trace_at_step_zero(phi, seed, horizon, name):
    # robustness() computes only the steps the root needs; it must equal the full trace at 0.
    path = make_paths(seed, 3, horizon)
    full = phi.trace(path, semantics=name, temperature=4.0, predicates=PREDICATES)[:, 0]
    torch.testing.assert_close(phi.robustness(path, semantics=name, temperature=4.0, predicates=PREDICATES),
                               full, atol=1e-9, rtol=1e-9)


@SETTINGS
@given(phi=formulas(constants=False), seed=st.integers(0, 2**31 - 1), horizon=st.integers(0, 12))
def test_exact_gradient_by_selection_equals_autograd_through_the_max_min_kernels(phi, seed, horizon):
    # The fast exact path differentiates by gathering the deciding predicate sample; autograd
    # through the plain max/min kernels is the independent check (random data: no ties).
    from dscrl.stl.formula import _evaluate

    path = make_paths(seed, 3, horizon).requires_grad_(True)
    rho = phi.robustness(path, predicates=PREDICATES)
    (grad_fast,) = torch.autograd.grad(rho.sum(), path)
    table = {k: v(path) for k, v in PREDICATES.items()}
    slow = _evaluate(phi._nnf(), Semantics("exact"), table.__getitem__, 0, horizon)[:, 0]
    (grad_slow,) = torch.autograd.grad(slow.sum(), path, allow_unused=True)
    torch.testing.assert_close(rho, slow)
    torch.testing.assert_close(grad_fast, torch.zeros_like(path) if grad_slow is None else grad_slow)


@pytest.mark.parametrize("name", ["logsumexp", "sound"])
def test_smooth_fast_path_matches_the_log_space_path(name):
    # Rows whose spread T * (max - min) is small take the exp-sum path, others logcumsumexp;
    # both must give the same windows and gradients.
    import importlib

    sem_module = importlib.import_module("dscrl.stl.semantics")  # dscrl.stl.semantics is also the context manager

    phi = parse("G[0,6](F[1,5] A & F[0,9] D) & F B & (A U[0,4] C)", predicates=PREDICATES)
    path = make_paths(5, 4, 20).requires_grad_(True)
    fast = phi.trace(path, semantics=name, temperature=3.0)
    (grad_fast,) = torch.autograd.grad(fast.sum(), path)
    saved = dict(sem_module._SPREAD)
    sem_module._SPREAD.clear()  # no dtype qualifies: every scan takes the log-space path
    try:
        slow = phi.trace(path, semantics=name, temperature=3.0)
        (grad_slow,) = torch.autograd.grad(slow.sum(), path)
    finally:
        sem_module._SPREAD.update(saved)
    torch.testing.assert_close(fast, slow)
    torch.testing.assert_close(grad_fast, grad_slow)


def test_sliding_window_functions_pass_gradcheck():
    from dscrl.stl.semantics import _SlidingLogSumExp, _SlidingWeightedMean

    x = torch.randn(2, 13, dtype=torch.float64, requires_grad=True)
    for width, out_len in [(1, 13), (4, 13), (5, 7), (13, 2), (70, 13)]:
        assert torch.autograd.gradcheck(lambda v: _SlidingLogSumExp.apply(v * 3.0, width, out_len), (x,))
        assert torch.autograd.gradcheck(lambda v: _SlidingWeightedMean.apply(v, 3.0, width, out_len), (x,))


def test_wide_windows_take_the_block_algorithm_and_agree_with_the_reference():
    phi = parse("G[0,80](F[3,150] A) & F[0,100] D", predicates=PREDICATES)
    path = make_paths(2, 2, 260)
    values = predicate_values(path)
    got = phi.trace(path)
    for i in range(2):
        want = reference_trace(phi, {k: v[i].tolist() for k, v in values.items()}, 260)
        torch.testing.assert_close(got[i], torch.tensor(want, dtype=torch.float64))
    assert (phi.trace(path, semantics="sound", temperature=50.0) <= got + 1e-9).all()
    torch.testing.assert_close(phi.trace(path, semantics="logsumexp", temperature=1e5), got, atol=1e-3, rtol=0)


def test_full_exact_trace_of_long_windows_takes_the_autograd_path_with_the_same_values():
    import importlib

    exact_module = importlib.import_module("dscrl.stl._exact")
    phi = parse("G A & F[2,40] D", predicates=PREDICATES)
    path = make_paths(4, 3, 50).requires_grad_(True)
    fast = phi.trace(path)
    (grad_fast,) = torch.autograd.grad(fast.sum(), path)
    saved = exact_module._MAX_BACKTRACK
    exact_module._MAX_BACKTRACK = 0
    try:
        slow = phi.trace(path)
        (grad_slow,) = torch.autograd.grad(slow.sum(), path)
    finally:
        exact_module._MAX_BACKTRACK = saved
    torch.testing.assert_close(fast, slow)
    torch.testing.assert_close(grad_fast, grad_slow)


@SETTINGS
@given(phi=formulas(), seed=st.integers(0, 2**31 - 1), horizon=st.integers(0, 8))
def test_explain_ends_at_a_predicate_or_constant_with_the_robustness_value(phi, seed, horizon):
    path = make_paths(seed, 1, horizon)
    text = phi.explain(path, predicates=PREDICATES)
    rho = phi.robustness(path, predicates=PREDICATES).item()
    lines = text.splitlines()
    assert lines[0].startswith(f"robustness {rho:+.4f}")
    assert lines[-1].rstrip().endswith(("predicate", "constant")) or "max_depth" in lines[-1]
    assert f"= {rho:+.4f}" in lines[-1] or f"= {-rho:+.4f}" in lines[-1]  # through negations


@pytest.mark.parametrize("name", ["logsumexp", "sound"])
@pytest.mark.parametrize("op", ["max", "min"])
def test_smooth_combine_of_a_few_traces_equals_the_stacked_reduction(name, op):
    # combine() works on the traces elementwise instead of reducing their stack: same values
    # and gradients, and the exact answer where an entry is infinite.
    sem = Semantics(name, temperature=7.0)
    g = torch.Generator().manual_seed(3)
    traces = [torch.randn(16, 21, generator=g, dtype=torch.float64, requires_grad=True) for _ in range(3)]
    fused = sem.combine(traces, op)
    stacked = sem.reduce(torch.stack(traces, -1), -1, op)
    torch.testing.assert_close(fused, stacked, rtol=0, atol=1e-12)
    for mine, theirs in zip(torch.autograd.grad(fused.sum(), traces), torch.autograd.grad(stacked.sum(), traces)):
        torch.testing.assert_close(mine, theirs, rtol=0, atol=1e-12)
    big = math.inf if op == "max" else -math.inf
    left = torch.tensor([1.0, 2.0, -3.0])
    right = torch.tensor([big, -big, 0.5])
    out = sem.combine([left, right], op)
    assert out[0] == big and out[1] == pytest.approx(2.0) and math.isfinite(out[2].item())
