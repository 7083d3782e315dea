"""Tests of dscrl.maps transforms, layouts, signed distance fields (eqs. 7, 9) and MapPool."""

import numpy as np
import pytest
import torch

from dscrl.maps import (
    PRESETS,
    Circle,
    Layout,
    LayoutGenerator,
    MapPool,
    Polygon,
    RotatedRectangle,
    SignedDistanceField,
    pixel_to_world,
    world_to_pixel,
)
from dscrl.maps.layout import _free_components
from dscrl.maps.sdf import _outline_points

EXTENT = (-1.21, -1.21, 1.21, 1.21)


# -- transforms ----------------------------------------------------------------------------------


def test_pixel_centre_convention_row_zero_is_top():
    extent, shape = (-1.0, -2.0, 3.0, 2.0), (8, 4)  # 1 m cells along x, 0.5 m along y
    xy = pixel_to_world(np.array([[0.0, 0.0], [7.0, 3.0]]), extent, shape)
    np.testing.assert_allclose(xy, [[-0.5, 1.75], [2.5, -1.75]])
    corner = world_to_pixel(np.array([[-1.0, 2.0]]), extent, shape)
    np.testing.assert_allclose(corner, [[-0.5, -0.5]])


def test_world_pixel_round_trip_numpy_and_torch_batched():
    rng = np.random.default_rng(0)
    extents = np.array([[-1.0, -1.0, 1.0, 1.0], [0.0, 5.0, 3.0, 8.0]])
    points = rng.uniform(-1, 1, size=(2, 7, 2))
    ij = world_to_pixel(points, extents, (50, 30))
    np.testing.assert_allclose(pixel_to_world(ij, extents, (50, 30)), points, atol=1e-12)
    tp = torch.from_numpy(points)
    tij = world_to_pixel(tp, torch.from_numpy(extents), (50, 30))
    np.testing.assert_allclose(tij.numpy(), ij, atol=1e-12)
    # Row index grows as y falls (row 0 = ymax) within each map of the batch.
    up = world_to_pixel(np.array([[[0.0, 0.5]], [[1.0, 7.5]]]), extents, (50, 30))
    down = world_to_pixel(np.array([[[0.0, -0.5]], [[1.0, 5.5]]]), extents, (50, 30))
    assert np.all(up[..., 0] < down[..., 0])


def test_rasterized_mask_matches_pixel_convention():
    # One obstacle in the top-left corner must land in the first rows and columns.
    layout = Layout((0.0, 0.0, 1.0, 1.0), (Circle((0.1, 0.9), 0.08),), start=(0.5, 0.5))
    mask = layout.rasterize(10)
    assert mask[0, 0] and mask.sum() == 1 or (mask[:2, :2].sum() == mask.sum() and mask.sum() > 0)
    assert not mask[-1, -1] and not mask[0, -1] and not mask[-1, 0]


# -- analytic accuracy ---------------------------------------------------------------------------


def _analytic_layout(seed):
    gen = LayoutGenerator(EXTENT, num_obstacles=10, shapes=("circle", "rectangle"), obstacle_size=(0.08, 0.2))
    return gen.sample(np.random.default_rng(seed))


@pytest.mark.parametrize("method", ["grid", "kdtree"])
@pytest.mark.parametrize("seed, resolution", [(0, 224), (1, 224), (2, 96)])
def test_sdf_matches_analytic_circles_and_rectangles(method, seed, resolution):
    layout = _analytic_layout(seed)
    mask = layout.rasterize(resolution)
    cell = (EXTENT[2] - EXTENT[0]) / resolution
    points = np.random.default_rng(100 + seed).uniform(EXTENT[0], EXTENT[2], size=(20000, 2))
    true = layout.signed_distance(points)
    sdf = SignedDistanceField(mask, EXTENT, method=method, dtype=torch.float64)
    got = sdf(torch.from_numpy(points)).numpy()
    err = np.abs(got - true) / cell
    assert err.max() <= 1.0, f"max error {err.max():.3f} px"
    assert err.mean() <= 0.3, f"mean error {err.mean():.3f} px"
    away = np.abs(true) > 0.5 * cell
    assert np.all(np.sign(got[away]) == np.sign(true[away]))


def test_sdf_of_polygon_matches_analytic():
    poly = Polygon(((-0.3, -0.2), (0.35, -0.3), (0.4, 0.25), (0.0, 0.45), (-0.35, 0.2)))
    layout = Layout(EXTENT, (poly,), start=(-1.0, -1.0))
    cell = 2.42 / 224
    points = np.random.default_rng(3).uniform(-1.2, 1.2, size=(5000, 2))
    err = np.abs(SignedDistanceField(layout.rasterize(224), EXTENT)(torch.from_numpy(points)).double().numpy()
                 - layout.signed_distance(points)) / cell
    assert err.max() <= 1.0 and err.mean() <= 0.3


@pytest.mark.parametrize("method", ["grid", "kdtree"])
def test_outside_arena_is_negative_and_wall_counts_as_obstacle(method):
    mask = np.zeros((50, 50), dtype=bool)
    sdf = SignedDistanceField(mask, (-1, -1, 1, 1), method=method)
    d = sdf(torch.tensor([[0.0, 0.0], [0.9, 0.0], [1.5, 0.0], [1.0, 0.3], [0.99, -0.99]])).numpy()
    np.testing.assert_allclose(d, [1.0, 0.1, -0.5, 0.0, 0.01], atol=0.021)
    # Far outside: negative, no nearer to zero than the true (Euclidean) distance to the arena.
    far = torch.tensor([[-3.0, 4.0], [0.0, -7.0], [25.0, 0.5]], requires_grad=True)
    out = sdf(far)
    assert torch.all(out.detach() <= -torch.tensor([np.hypot(2.0, 3.0), 6.0, 24.0]) + 0.03)
    out.sum().backward()
    # The gradient points back towards the arena.
    assert torch.all((far.grad * far.detach()).sum(-1) < 0)


# -- batching ------------------------------------------------------------------------------------


def test_batched_queries_use_each_rows_own_map():
    a = Layout(EXTENT, (Circle((0.5, 0.5), 0.3),)).rasterize(96)
    b = Layout(EXTENT, (Circle((-0.5, -0.5), 0.3),)).rasterize(96)
    both = SignedDistanceField(np.stack([a, b]), np.array([EXTENT, EXTENT]))
    points = torch.tensor([[[0.5, 0.5], [-0.5, -0.5]], [[0.5, 0.5], [-0.5, -0.5]]])
    d = both(points)
    assert d.shape == (2, 2)
    assert d[0, 0] < 0 < d[0, 1] and d[1, 1] < 0 < d[1, 0]
    single_a = SignedDistanceField(a, EXTENT)(points[0])
    torch.testing.assert_close(d[0], single_a)
    # [N, 2] against B maps: the same points on every map.
    torch.testing.assert_close(both(points[0]), d)
    # A single map broadcasts over any leading shape.
    assert SignedDistanceField(a, EXTENT)(points).shape == (2, 2)


def test_per_map_extents_are_respected():
    mask = Layout((0, 0, 2, 2), (Circle((1.0, 1.0), 0.4),)).rasterize(64)
    shifted = SignedDistanceField(np.stack([mask, mask]), np.array([[0, 0, 2, 2], [10, 10, 12, 12]], dtype=float))
    d = shifted(torch.tensor([[[1.0, 1.0]], [[11.0, 11.0]]]))
    torch.testing.assert_close(d[0], d[1])
    assert d[0, 0] < -0.3


def test_few_and_many_query_paths_agree_inside_and_outside():
    # Few queries skip the ringed copy of the field and add the wall term analytically; many
    # queries sample the ringed copy. Both must give the same field everywhere.
    layout = _analytic_layout(6)
    few = SignedDistanceField(layout.rasterize(64), EXTENT, dtype=torch.float64)
    many = SignedDistanceField(layout.rasterize(64), EXTENT, dtype=torch.float64)
    many._ringed_field()
    points = torch.rand(1, 300, 2, dtype=torch.float64, generator=torch.Generator().manual_seed(2)) * 6.0 - 3.0
    edge = torch.tensor([[[1.21, 0.0], [1.2135, 0.3], [1.23, 1.23], [-1.2, -1.25]]], dtype=torch.float64)
    points = torch.cat([points, edge], dim=1)
    torch.testing.assert_close(few(points), many(points), atol=1e-6, rtol=0)
    assert few._ringed is None


def test_from_field_reproduces_queries():
    layout = _analytic_layout(4)
    sdf = SignedDistanceField(layout.rasterize(128), EXTENT)
    again = SignedDistanceField.from_field(sdf.field, sdf.extent)
    points = torch.rand(100, 2) * 2.4 - 1.2
    torch.testing.assert_close(sdf(points), again(points))
    assert torch.equal(again.mask, sdf.mask)


# -- gradients -----------------------------------------------------------------------------------


def test_grid_sdf_passes_gradcheck_float64():
    layout = _analytic_layout(5)
    sdf = SignedDistanceField(np.stack([layout.rasterize(64)] * 2), np.array([EXTENT, EXTENT]), dtype=torch.float64)
    points = (torch.rand(2, 6, 2, dtype=torch.float64, generator=torch.Generator().manual_seed(0)) * 2.2 - 1.1)
    points.requires_grad_(True)
    assert torch.autograd.gradcheck(sdf, (points,), eps=1e-6, atol=1e-5)


@pytest.mark.parametrize("ringed", [False, True])
def test_grid_sdf_gradcheck_across_the_wall_and_outside(ringed):
    layout = _analytic_layout(7)
    sdf = SignedDistanceField(layout.rasterize(48), EXTENT, dtype=torch.float64)
    if ringed:
        sdf._ringed_field()
    # Points in the wall band and beyond it, on both paths (few queries skip the ringed copy).
    points = torch.rand(1, 20, 2, dtype=torch.float64, generator=torch.Generator().manual_seed(3)) * 3.4 - 1.7
    points.requires_grad_(True)
    assert torch.autograd.gradcheck(sdf, (points,), eps=1e-7, atol=1e-5)


def test_kdtree_gradient_points_away_from_nearest_outline():
    layout = Layout(EXTENT, (Circle((0.0, 0.0), 0.3), RotatedRectangle((0.6, -0.6), (0.2, 0.1), 0.4)))
    mask = layout.rasterize(224)
    sdf = SignedDistanceField(mask, EXTENT, method="kdtree", dtype=torch.float64)
    obstacle_outline, free_outline = _outline_points(mask)
    points = torch.from_numpy(np.random.default_rng(0).uniform(-1.1, 1.1, size=(300, 2))).requires_grad_(True)
    sdf(points).sum().backward()
    g = points.detach().numpy()
    ij = world_to_pixel(g, EXTENT, mask.shape)
    inside = layout.signed_distance(g, include_wall=False) < 0
    for rows, outline, sign in ((~inside, obstacle_outline, 1.0), (inside, free_outline, -1.0)):
        # Brute-force nearest outline pixel, then the analytic (g - p) / |g - p| of eq. (9).
        nearest = outline[np.argmin(np.linalg.norm(ij[rows, None] - outline[None], axis=-1), axis=1)]
        p = pixel_to_world(nearest, EXTENT, mask.shape)
        direction = sign * (g[rows] - p) / np.linalg.norm(g[rows] - p, axis=-1, keepdims=True)
        # Where the wall ring is the nearest outline, the analytic wall distance takes over.
        wall_nearer = (nearest.min(axis=1) < 0) | (nearest.max(axis=1) > mask.shape[0] - 1)
        np.testing.assert_allclose(points.grad.numpy()[rows][~wall_nearer], direction[~wall_nearer], atol=1e-9)
    # Far outside the disc the direction is radial up to the pixel quantisation.
    angles = torch.linspace(0, 2 * np.pi, 13, dtype=torch.float64)[:-1]
    ring = torch.stack([0.55 * torch.cos(angles), 0.55 * torch.sin(angles)], -1)
    ring = ring[ring[:, 0] - ring[:, 1] < 0.5].requires_grad_(True)  # away from the rectangle
    sdf(ring).sum().backward()
    radial = ring.detach() / ring.detach().norm(dim=-1, keepdim=True)
    assert torch.all((ring.grad * radial).sum(-1) > 0.99)


# -- bad input -----------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "mask, extent, message",
    [
        (np.zeros((0, 0), dtype=bool), EXTENT, "empty"),
        (np.ones((20, 20), dtype=bool), EXTENT, "no free cell"),
        (np.zeros((2, 3, 4, 5), dtype=bool), EXTENT, "2-D"),
        (np.zeros(10, dtype=bool), EXTENT, "2-D"),
        (np.full((8, 8), 0.5), EXTENT, "boolean-like"),
        (np.array([["a", "b"], ["c", "d"]]), EXTENT, "boolean-like"),
        (np.zeros((8, 8), dtype=bool), (0.0, 0.0, 0.0, 1.0), "zero or negative area"),
        (np.zeros((8, 8), dtype=bool), (0.0, 0.0, 1.0), "shape"),
    ],
)
@pytest.mark.parametrize("method", ["grid", "kdtree"])
def test_bad_maps_raise_value_error_naming_the_problem(mask, extent, message, method):
    with pytest.raises(ValueError, match=message):
        SignedDistanceField(mask, extent, method=method)


@pytest.mark.parametrize("method", ["grid", "kdtree"])
def test_nan_queries_raise_value_error(method):
    sdf = SignedDistanceField(np.zeros((8, 8), dtype=bool), EXTENT, method=method)
    with pytest.raises(ValueError, match="NaN"):
        sdf(torch.tensor([[0.0, float("nan")]]))
    with pytest.raises(ValueError, match="inf"):
        sdf(torch.tensor([[0.0, 0.0], [float("inf"), 0.0]]))
    # Huge but finite coordinates are not mistaken for NaN (their sum overflows to inf).
    assert sdf(torch.tensor([[3e38, 0.0], [3e38, 0.0]])).lt(0).all()


def test_query_batch_must_match_the_maps():
    sdf = SignedDistanceField(np.zeros((3, 8, 8), dtype=bool), EXTENT)
    with pytest.raises(ValueError, match="3 maps"):
        sdf(torch.zeros(2, 5, 2))
    with pytest.raises(ValueError, match=r"\[\.\.\., 2\]"):
        sdf(torch.zeros(3, 5, 3))


def test_zero_one_integer_masks_are_accepted():
    mask = np.zeros((16, 16), dtype=np.uint8)
    mask[4:8, 4:8] = 1
    d = SignedDistanceField(mask, EXTENT)(torch.from_numpy(pixel_to_world(np.array([[5.5, 5.5]]), EXTENT, (16, 16))))
    assert d.item() < 0


# -- layouts and pools ---------------------------------------------------------------------------


# Four task regions as dscrl.tasks makes them (region radius + robot radius) for each preset.
TASK_LIKE_REGIONS = {"turtlebot3": (0.5, 0.305), "doggo": (0.62, 0.4)}


@pytest.mark.parametrize("preset", ["turtlebot3", "doggo"])
def test_generated_layouts_keep_start_and_regions_free_and_connected(preset):
    offset, radius = TASK_LIKE_REGIONS[preset]
    keep_free = [((sx * offset, sy * offset), radius) for sx in (-1, 1) for sy in (-1, 1)]
    gen = LayoutGenerator.from_preset(preset, keep_free=keep_free)
    p = PRESETS[preset]
    for seed in range(5):
        layout = gen.sample(np.random.default_rng(seed))
        assert layout.extent == p.extent and len(layout.obstacles) == p.num_obstacles
        assert layout.signed_distance(np.asarray(layout.start)) >= p.robot_radius
        for centre, radius in keep_free:
            assert layout.signed_distance(np.asarray(centre), include_wall=False) >= radius
        # Obstacles never overlap and keep the robot's diameter between them.
        for i, a in enumerate(layout.obstacles):
            for b in layout.obstacles[i + 1:]:
                assert b.signed_distance(a.outline(256)).min() >= gen.min_clearance - 0.01
        labels, shape = _free_components(layout, p.robot_radius, 128)
        ij = np.rint(world_to_pixel(np.array([layout.start] + [c for c, _ in keep_free]), layout.extent, shape)).astype(int)
        ids = labels[ij[:, 0], ij[:, 1]]
        assert ids[0] > 0 and np.all(ids == ids[0])


def test_layout_sampling_is_seeded_and_shapes_vary():
    gen = LayoutGenerator.from_preset("turtlebot3")
    a, b = gen.sample(np.random.default_rng(7)), gen.sample(np.random.default_rng(7))
    assert a == b
    kinds = {type(o) for seed in range(5) for o in gen.sample(np.random.default_rng(seed)).obstacles}
    assert kinds == {Circle, RotatedRectangle, Polygon}


def test_map_pool_tensors_sampling_and_file_round_trip(tmp_path):
    gen = LayoutGenerator.from_preset("turtlebot3")
    pool = MapPool.generate(gen, num_maps=6, resolution=96, seed=3, progress=False)
    assert pool.mask.shape == (6, 96, 96) and pool.mask.dtype == torch.bool
    assert pool.sdf.dtype == torch.float32 and pool.extent.shape == (6, 4) and pool.starts.shape == (6, 2)
    assert len(pool) == 6
    # Same seed, same maps; map i does not depend on how many maps are drawn.
    smaller = MapPool.generate(gen, num_maps=3, resolution=96, seed=3, progress=False)
    assert torch.equal(smaller.mask, pool.mask[:3])
    indices = torch.tensor([5, 0, 0, 2])
    points = pool.sample_free_points(indices, clearance=0.15, generator=torch.Generator().manual_seed(1))
    assert points.shape == (4, 2)
    assert torch.all(pool.sdf_at(indices)(points[:, None, :])[:, 0] >= 0.15)
    assert torch.all(pool.sdf_at(torch.arange(6))(pool.starts[:, None])[:, 0] > 0.1)
    pool.save(tmp_path / "pool.pt")
    loaded = MapPool.load(tmp_path / "pool.pt")
    for key in ("mask", "sdf", "extent", "starts"):
        assert torch.equal(getattr(loaded, key), getattr(pool, key))
    assert loaded.layouts == pool.layouts  # the exact shapes survive (the Doggo env builds geoms from them)
    with pytest.raises(ValueError, match="clearance"):
        pool.sample_free_points(torch.tensor([0]), clearance=5.0, max_rounds=2)


def test_pool_indexed_signed_distance_matches_sdf_at_without_copies():
    pool = MapPool.generate(LayoutGenerator.from_preset("doggo"), num_maps=3, resolution=48, seed=1, progress=False)
    indices = torch.tensor([2, 0, 2, 1, 1])
    points = (torch.rand(5, 7, 2, generator=torch.Generator().manual_seed(0)) * 4.0 - 2.0).requires_grad_(True)
    direct = pool.signed_distance(points, indices)
    reference = SignedDistanceField.from_field(pool.sdf[indices], pool.extent[indices])(points)
    torch.testing.assert_close(pool.sdf_at(indices)(points), direct)
    torch.testing.assert_close(pool.sdf_at(indices).field, pool.sdf[indices])
    torch.testing.assert_close(pool.sdf_at(indices)[1:3](points[1:3]), direct[1:3])
    torch.testing.assert_close(pool.sdf_at(torch.tensor([-1]))(points[:1]), pool.signed_distance(points[:1], [2]))
    torch.testing.assert_close(direct, reference, atol=1e-5, rtol=0)
    direct.sum().backward()
    grad_direct = points.grad.clone()
    points.grad = None
    reference.sum().backward()
    torch.testing.assert_close(grad_direct, points.grad, atol=1e-4, rtol=0)
    assert pool.signed_distance(points[:, 0].detach(), indices).shape == (5,)
