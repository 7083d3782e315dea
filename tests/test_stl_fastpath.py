"""The fast exact path (pointwise predicates differentiated only at the deciding samples, states
laid out per dimension) gives the same values and gradients as plain autograd through max / min."""

import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from dscrl.stl import (
    Always, And, Atom, BoxPredicate, CallablePredicate, CirclePredicate, Eventually, LinearPredicate, Next,
    Not, Or, SDFPredicate, Until,
)
from dscrl.stl.formula import _evaluate
from dscrl.stl.semantics import Semantics

CENTRES = torch.tensor([[0.3, 0.2], [-0.4, 0.1]], dtype=torch.float64)


def per_row_field(points):  # a field that differs per batch row, like a batch of maps
    row = torch.arange(points.shape[0], dtype=points.dtype, device=points.device)[:, None]
    return (points - CENTRES[0]).norm(dim=-1) - 0.2 - 0.01 * row


PREDICATES = {
    "A": CirclePredicate((0.1, 0.0), 0.4),
    "B": LinearPredicate([0.6, -0.8], -0.1),
    "C": BoxPredicate((-0.5, -0.5), (0.2, 0.4)),
    "D": SDFPredicate(per_row_field, margin=0.05),
    # Not pointwise: reads the step before (a speed limit).
    "E": CallablePredicate(lambda p: 0.1 - torch.cat([p[:, :1, 0] * 0, p[:, 1:, 0] - p[:, :-1, 0]], 1).abs(),
                           dims=(0,)),
}


def intervals():
    return st.integers(0, 3).flatmap(lambda a: st.tuples(st.just(a), st.one_of(st.none(), st.integers(a, a + 6))))


def formulas(atoms):
    leaves = st.sampled_from([Atom(n) for n in atoms])

    def extend(children):
        return st.one_of(
            children.map(Not),
            st.lists(children, min_size=2, max_size=3).map(lambda cs: And(*cs)),
            st.lists(children, min_size=2, max_size=3).map(lambda cs: Or(*cs)),
            children.map(Next),
            st.tuples(children, intervals()).map(lambda p: Eventually(p[0], *p[1])),
            st.tuples(children, intervals()).map(lambda p: Always(p[0], *p[1])),
            st.tuples(children, children, intervals()).map(lambda p: Until(p[0], p[1], *p[2])),
        )

    return st.recursive(leaves, extend, max_leaves=6)


def autograd_reference(phi, path, need):
    table = phi._predicate_table(PREDICATES)
    return _evaluate(phi._nnf(), Semantics("exact"), lambda n: table[n](path), need, path.shape[1] - 1)


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(phi=formulas("ABCD") | formulas("ABE"), seed=st.integers(0, 2**31 - 1), horizon=st.integers(0, 12),
       full=st.booleans())
def test_fast_exact_path_matches_autograd_through_max_and_min(phi, seed, horizon, full):
    g = torch.Generator().manual_seed(seed)
    base = torch.rand(5, horizon + 1, 2, generator=g, dtype=torch.float64) * 1.6 - 0.8
    fast_path = base.clone().requires_grad_(True)
    slow_path = base.clone().requires_grad_(True)
    if full:
        fast = phi.trace(fast_path, predicates=PREDICATES)
        slow = autograd_reference(phi, slow_path, horizon)
    else:
        fast = phi.robustness(fast_path, predicates=PREDICATES)
        slow = autograd_reference(phi, slow_path, 0)[:, 0]
    assert torch.equal(fast, slow.detach()), str(phi)
    if "E" in phi.atoms() or torch.isinf(fast).any():
        return
    weights = torch.rand(fast.shape, generator=g, dtype=torch.float64)
    (fast * weights).sum().backward()
    (slow * weights).sum().backward()
    # With no ties the subgradient is unique; random float64 paths have none.
    assert torch.allclose(fast_path.grad, slow_path.grad, atol=1e-12), str(phi)


def test_pointwise_flags():
    assert all(PREDICATES[n].pointwise for n in "ABCD")
    assert not PREDICATES["E"].pointwise
    assert CallablePredicate(lambda p: p[..., 0], dims=(0,), pointwise=True).pointwise


def test_values_do_not_depend_on_whether_a_gradient_is_asked_for():
    phi = (Eventually("A", 0, 5) & Always(Not(Atom("D")), 0, 9)) | Until("B", "C", 1, 4)
    path = torch.rand(7, 12, 2, dtype=torch.float64) - 0.5
    with torch.no_grad():
        plain = phi.trace(path, predicates=PREDICATES)
    assert torch.equal(phi.trace(path.clone().requires_grad_(True), predicates=PREDICATES).detach(), plain)
    assert torch.equal(phi.trace(path.float(), predicates=PREDICATES), phi.trace(path.float().contiguous(), predicates=PREDICATES))


def test_windows_over_a_circle_select_on_its_key_with_the_same_bits():
    # Exact windows over a circle take their max / min over the squared distance
    # (Predicate.monotone_key) and map only the outputs; the numbers must be those of windows
    # over the values, with held states (ties) and infinite states too.
    g = torch.Generator().manual_seed(3)
    path = torch.rand(6, 40, 2, generator=g) * 2 - 1
    path[:, 10:20] = path[:, 10:11]
    path[0, 5, 0] = float("inf")
    circle = PREDICATES["A"]
    key, value_of = circle.monotone_key(path)
    assert torch.equal(value_of(key), circle(path))
    phi = (Eventually("A", 0, 7) & Always(Not(Atom("A")), 2, 30)) | Eventually("A") | Always(Not(Atom("A")), 0, 3)
    for need in (0, 39):
        fast = phi.trace(path, predicates=PREDICATES) if need else phi.robustness(path, predicates=PREDICATES)
        slow = autograd_reference(phi, path, need)
        assert torch.equal(fast, slow if need else slow[:, 0])
    assert circle.monotone_key(path.clone().requires_grad_(True)) is None  # autograd: no key
