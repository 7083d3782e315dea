"""AvoidObstacles (eq. 8) as a dscrl.stl predicate over batches of maps."""

import numpy as np
import pytest
import torch

from dscrl.maps import AvoidObstacles, Circle, Layout, SignedDistanceField
from dscrl.stl import Predicate, parse

EXTENT = (-1.0, -1.0, 1.0, 1.0)


def _two_maps():
    a = Layout(EXTENT, (Circle((0.0, 0.0), 0.3),)).rasterize(64)
    b = Layout(EXTENT, (Circle((0.5, 0.5), 0.2),)).rasterize(64)
    return SignedDistanceField(np.stack([a, b]), np.array([EXTENT, EXTENT]))


def test_avoid_obstacles_is_an_stl_predicate_with_margin():
    sdf = _two_maps()
    avoid = AvoidObstacles(sdf, margin=0.1)
    assert isinstance(avoid, Predicate) and avoid.dims == (0, 1)
    path = torch.tensor([[[0.0, 0.0], [0.6, 0.0], [0.6, 0.6]], [[0.0, 0.0], [0.6, 0.0], [0.5, 0.5]]])
    trace = avoid(path)
    torch.testing.assert_close(trace, sdf(path) - 0.1)
    # The disc at the origin is only on map 0; the disc at (0.5, 0.5) only on map 1.
    assert trace[0, 0] < 0 < trace[1, 0]
    assert trace[1, 2] < 0 < trace[0, 2]


def test_globally_avoid_is_min_over_the_path_and_differentiable():
    sdf = _two_maps()
    path = (torch.rand(2, 8, 3, generator=torch.Generator().manual_seed(0)) * 1.6 - 0.8).requires_grad_(True)
    phi = parse("G[0,7] avoid")
    rho = phi.robustness(path, semantics="exact", predicates={"avoid": AvoidObstacles(sdf, margin=0.105)})
    torch.testing.assert_close(rho, (sdf(path[..., :2]) - 0.105).min(dim=1).values)
    rho.sum().backward()
    assert torch.isfinite(path.grad).all() and path.grad[..., :2].abs().sum() > 0
    assert path.grad[..., 2].abs().sum() == 0  # only (x, y) are read


def test_avoid_obstacles_rejects_non_sdf():
    with pytest.raises(ValueError, match="SignedDistanceField"):
        AvoidObstacles(lambda p: p.norm(dim=-1))
