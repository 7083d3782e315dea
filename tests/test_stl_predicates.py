"""dscrl.stl predicates: values in metres, dims, gradients, dtype, and clear errors."""

import math

import pytest
import torch

from dscrl.stl import (
    BoxPredicate, CallablePredicate, CirclePredicate, LinearPredicate, OutsideBoxPredicate,
    Predicate, RotatedBoxPredicate, SDFPredicate, parse,
)


def points(*xy, dtype=torch.float64):
    return torch.tensor([list(xy)], dtype=dtype)  # [1, N, 2]


def test_linear_predicate_is_a_dot_x_minus_b_on_its_dims():
    p = LinearPredicate([2.0, -1.0], 0.5, dims=(1, 2))
    path = torch.tensor([[[9.0, 1.0, 1.0], [9.0, 0.0, 1.0]]])
    assert p.dims == (1, 2)
    torch.testing.assert_close(p(path), torch.tensor([[0.5, -1.5]]))


def test_circle_is_signed_distance_to_the_circle():
    p = CirclePredicate((1.0, 1.0), 0.5)
    torch.testing.assert_close(p(points([1.0, 1.0], [1.0, 2.0], [1.3, 1.4])),
                               torch.tensor([[0.5, -0.5, 0.0]], dtype=torch.float64), atol=1e-12, rtol=0)


def test_circle_gives_the_same_values_with_and_without_a_graph():
    """Without a backward to record, the circle skips its autograd Function; same numbers either way,
    and the graph path keeps a zero (not NaN) gradient at the centre."""
    p = CirclePredicate((1.0, 1.0), 0.5)
    path = torch.tensor([[[1.0, 1.0], [1.0, 2.0], [1.3, 1.4], [-2.0, 0.5]]], dtype=torch.float64, requires_grad=True)
    with torch.no_grad():
        plain = p(path)
    graphed = p(path)
    assert graphed.requires_grad and not plain.requires_grad
    torch.testing.assert_close(plain, graphed.detach(), atol=0, rtol=0)
    graphed.sum().backward()
    assert torch.isfinite(path.grad).all() and path.grad[0, 0].abs().sum() == 0


def test_box_is_exact_euclidean_signed_distance():
    p = BoxPredicate((0.0, 0.0), (2.0, 1.0))
    got = p(points([1.0, 0.5], [0.1, 0.5], [3.0, 0.5], [3.0, 2.0]))
    want = [0.5, 0.1, -1.0, -math.sqrt(2.0)]
    torch.testing.assert_close(got, torch.tensor([want], dtype=torch.float64))
    torch.testing.assert_close(OutsideBoxPredicate((0.0, 0.0), (2.0, 1.0))(points([3.0, 2.0])),
                               torch.tensor([[math.sqrt(2.0)]], dtype=torch.float64))


def test_rotated_box_matches_the_axis_aligned_box_it_rotates_to():
    g = torch.Generator().manual_seed(0)
    path = torch.rand(4, 9, 2, generator=g, dtype=torch.float64) * 4 - 2
    aligned = BoxPredicate((-1.0, -0.25), (1.0, 0.25))
    unrotated = RotatedBoxPredicate((0.0, 0.0), (1.0, 0.25), 0.0)
    torch.testing.assert_close(unrotated(path), aligned(path))
    # rotating the box by 90 degrees is the same as swapping x and y of the query
    quarter = RotatedBoxPredicate((0.0, 0.0), (1.0, 0.25), math.pi / 2)
    torch.testing.assert_close(quarter(path), aligned(path.flip(-1)), atol=1e-12, rtol=0)
    outside = RotatedBoxPredicate((0.5, 0.0), (1.0, 0.25), 0.3, inside=False)
    inside = RotatedBoxPredicate((0.5, 0.0), (1.0, 0.25), 0.3)
    torch.testing.assert_close(outside(path), -inside(path))


def test_sdf_predicate_feeds_the_xy_states_and_subtracts_the_margin():
    seen = {}

    def field(p):
        seen["shape"] = tuple(p.shape)
        return p.norm(dim=-1) - 0.3

    avoid = SDFPredicate(field, margin=0.105)
    path = torch.tensor([[[1.0, 0.0, 5.0], [0.0, 0.3, 5.0]]], dtype=torch.float64)
    torch.testing.assert_close(avoid(path), torch.tensor([[0.595, -0.105]], dtype=torch.float64))
    assert seen["shape"] == (1, 2, 2) and avoid.dims == (0, 1)


def test_callable_predicate_checks_the_output_shape():
    good = CallablePredicate(lambda path: path[..., 2] - 1.0, dims=(2,))
    assert good(torch.zeros(3, 4, 3)).shape == (3, 4)
    bad = CallablePredicate(lambda path: path[..., 0].sum(-1), dims=(0,))
    with pytest.raises(ValueError, match=r"returned shape \(3,\), expected \[B, T\+1\]"):
        bad(torch.zeros(3, 4, 3))


@pytest.mark.parametrize("predicate", [
    LinearPredicate([1.0, 1.0], 0.0), CirclePredicate((0.0, 0.0), 0.5), BoxPredicate((-0.5, -0.5), (0.5, 0.5)),
    OutsideBoxPredicate((-0.5, -0.5), (0.5, 0.5)), RotatedBoxPredicate((0.0, 0.0), (0.5, 0.2), 0.7),
    SDFPredicate(lambda p: p.norm(dim=-1) - 0.2),
])
def test_gradients_are_finite_even_at_centres_and_keep_dtype(predicate):
    for dtype in (torch.float32, torch.float64):
        path = torch.tensor([[[0.0, 0.0], [0.5, 0.5], [0.3, -0.1]]], dtype=dtype, requires_grad=True)
        out = predicate(path)
        assert out.dtype == dtype
        out.sum().backward()
        assert torch.isfinite(path.grad).all()


def test_predicates_refuse_bad_construction_and_paths():
    with pytest.raises(ValueError, match="radius must be a positive"):
        CirclePredicate((0.0, 0.0), -1.0)
    with pytest.raises(ValueError, match="low < high"):
        BoxPredicate((0.0, 0.0), (0.0, 1.0))
    with pytest.raises(ValueError, match="center must be 2 numbers"):
        RotatedBoxPredicate((0.0,), (1.0, 1.0), 0.0)
    with pytest.raises(ValueError, match="distinct non-negative"):
        CirclePredicate((0.0, 0.0), 1.0, dims=(0, 0))
    with pytest.raises(ValueError, match="callable"):
        SDFPredicate("not a function")
    with pytest.raises(ValueError, match=r"reads state dims \(0, 1\) but the path has only d=1"):
        CirclePredicate((0.0, 0.0), 1.0)(torch.zeros(1, 3, 1))
    with pytest.raises(ValueError, match=r"path must be a tensor \[B, T\+1, d\]"):
        CirclePredicate((0.0, 0.0), 1.0)(torch.zeros(3, 2))


def test_user_subclass_of_predicate_plugs_into_a_formula():
    class Faster(Predicate):
        dims = (2,)

        def evaluate(self, path):
            return path[..., 2] - 1.0

    phi = parse("F speedy", predicates={"speedy": Faster()})
    path = torch.zeros(2, 5, 3)
    path[1, 3, 2] = 1.5
    torch.testing.assert_close(phi.robustness(path), torch.tensor([-1.0, 0.5]))
