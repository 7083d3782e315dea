"""Tests of dscrl.envs.lidar: ranges against analytic ray-circle and ray-box distances on hand-made maps."""

import math

import numpy as np
import pytest
import torch

from dscrl.envs.lidar import PolarRangeTable

EXTENT = (-1.21, -1.21, 1.21, 1.21)
RES = 224
PIXEL = 2.42 / RES
CIRCLE = ((-0.45, 0.35), 0.25)
BOX = (0.25, -0.65, 0.75, -0.15)


def hand_made_mask():
    ii, jj = np.mgrid[0:RES, 0:RES]
    xs = EXTENT[0] + (jj + 0.5) * PIXEL
    ys = EXTENT[3] - (ii + 0.5) * PIXEL
    (cx, cy), r = CIRCLE
    circle = (xs - cx) ** 2 + (ys - cy) ** 2 <= r**2
    box = (xs >= BOX[0]) & (xs <= BOX[2]) & (ys >= BOX[1]) & (ys <= BOX[3])
    return circle | box


def analytic_ranges(origin, angles, max_range=3.5):
    """Exact range along each ray to the circle, the box and the arena walls, and a grazing flag.

    A ray is grazing when it passes within ``band`` of the circle's rim or of a box corner, where a
    sampled map cannot decide hit or miss.
    """
    band = 3 * PIXEL
    px, py = origin[:, None, 0], origin[:, None, 1]
    ux, uy = np.cos(angles), np.sin(angles)
    with np.errstate(divide="ignore", invalid="ignore"):
        tx = np.where(ux > 0, (EXTENT[2] - px) / ux, np.where(ux < 0, (EXTENT[0] - px) / ux, np.inf))
        ty = np.where(uy > 0, (EXTENT[3] - py) / uy, np.where(uy < 0, (EXTENT[1] - py) / uy, np.inf))
        wall = np.minimum(tx, ty)
        (cx, cy), r = CIRCLE
        ox, oy = px - cx, py - cy
        b = ox * ux + oy * uy
        c = ox**2 + oy**2 - r**2
        disc = b * b - c
        t_circle = np.where((disc >= 0) & (-b - np.sqrt(np.maximum(disc, 0)) > 0), -b - np.sqrt(np.maximum(disc, 0)), np.inf)
        perpendicular = np.sqrt(np.maximum(ox**2 + oy**2 - b**2, 0))
        grazing = (np.abs(perpendicular - r) < band) & (b < 0)
        # Slab intersection with the box.
        t1x, t2x = (BOX[0] - px) / ux, (BOX[2] - px) / ux
        t1y, t2y = (BOX[1] - py) / uy, (BOX[3] - py) / uy
        t_near = np.maximum(np.minimum(t1x, t2x), np.minimum(t1y, t2y))
        t_far = np.minimum(np.maximum(t1x, t2x), np.maximum(t1y, t2y))
        t_box = np.where((t_near <= t_far) & (t_near > 0), t_near, np.inf)
        for corner in ((BOX[0], BOX[1]), (BOX[0], BOX[3]), (BOX[2], BOX[1]), (BOX[2], BOX[3])):
            qx, qy = corner[0] - px, corner[1] - py
            along = qx * ux + qy * uy
            grazing |= (np.abs(qx * uy - qy * ux) < band) & (along > 0)
    ranges = np.minimum(np.minimum(wall, t_circle), np.minimum(t_box, max_range))
    return ranges, grazing


def clearance(pts):
    (cx, cy), r = CIRCLE
    to_circle = np.hypot(pts[:, 0] - cx, pts[:, 1] - cy) - r
    dx = np.maximum(np.maximum(BOX[0] - pts[:, 0], pts[:, 0] - BOX[2]), 0)
    dy = np.maximum(np.maximum(BOX[1] - pts[:, 1], pts[:, 1] - BOX[3]), 0)
    return np.minimum(to_circle, np.hypot(dx, dy))


def free_points(n, seed, margin=0.05):
    pts = np.random.default_rng(seed).uniform(-1.15, 1.15, size=(4 * n, 2))
    return pts[clearance(pts) > margin][:n]


@pytest.fixture(scope="module")
def table():
    return PolarRangeTable.from_masks(hand_made_mask(), EXTENT, num_angles=72, num_beams=36, resolution=112)


def test_ranges_match_analytic_ray_circle_and_ray_box_within_one_pixel(table):
    points = free_points(1500, seed=0)
    rng = np.random.default_rng(1)
    heading = rng.uniform(-math.pi, math.pi, len(points))
    ranges = table.ranges(torch.zeros(len(points), dtype=torch.long), torch.tensor(points, dtype=torch.float32),
                          torch.tensor(heading, dtype=torch.float32)).numpy()
    # Beams are cast along the table direction nearest the heading (5 degree spacing).
    snapped = np.round(heading / (2 * math.pi / 72)) * (2 * math.pi / 72)
    angles = snapped[:, None] + np.arange(36) * 2 * math.pi / 36
    expected, grazing = analytic_ranges(points, angles)
    error = np.abs(ranges - expected)[~grazing] / PIXEL
    assert (~grazing).sum() > 0.9 * grazing.size
    assert np.percentile(error, 99) <= 1.0, np.percentile(error, [50, 90, 99, 100])
    assert np.median(error) <= 0.25
    # Even the rare misses stay bounded (a cell corner that sees past an edge the robot does not).
    assert (error > 1.0).mean() < 0.01


def test_table_is_within_a_pixel_at_its_cell_centres(table):
    # At table cell centres no interpolation is involved: the value is the table's own cast.
    res = table.resolution
    jt, it = np.meshgrid(np.arange(4, res, 9), np.arange(4, res, 9))
    x = EXTENT[0] + (jt.ravel() + 0.5) * 2.42 / res
    y = EXTENT[3] - (it.ravel() + 0.5) * 2.42 / res
    points = np.stack((x, y), -1)
    angles = np.arange(72) * 2 * math.pi / 72
    expected, grazing = analytic_ranges(points, np.broadcast_to(angles, (len(points), 72)))
    values = table.table[0, it.ravel(), jt.ravel()].float().numpy()
    free = clearance(points) > 2 * PIXEL
    err = np.abs(values - expected)[free[:, None] & ~grazing] / PIXEL
    assert free.sum() > 100
    # Rasterising the shapes (half a pixel) plus the half-sample hit estimate: about a pixel at worst.
    assert np.percentile(err, 99.5) <= 1.5 and np.percentile(err, 98) <= 1.0 and np.median(err) <= 0.3
    assert err.max() <= 5.0


def test_heading_rotates_the_beams(table):
    point = torch.tensor([[-0.9, -0.9]])
    step = 2 * math.pi / 36
    base = table.ranges(torch.tensor([0]), point, torch.tensor([0.0]))
    turned = table.ranges(torch.tensor([0]), point, torch.tensor([3 * step]))
    # Turning left by three beams moves beam k + 3 of the old scan to beam k.
    assert torch.allclose(turned[0], torch.roll(base[0], -3), atol=1e-3)
    # Headings within half a table spacing share a scan; beyond, they do not.
    assert torch.equal(table.ranges(torch.tensor([0]), point, torch.tensor([0.04])), base)


def test_open_map_sees_the_walls_and_max_range_caps():
    mask = np.zeros((64, 64), bool)
    tab = PolarRangeTable.from_masks(mask, (-1.0, -1.0, 1.0, 1.0), num_angles=36, num_beams=36, max_range=0.5)
    ranges = tab.ranges(torch.tensor([0, 0]), torch.tensor([[0.0, 0.0], [0.8, 0.0]]), torch.zeros(2))
    assert torch.allclose(ranges[0], torch.full((36,), 0.5))  # walls 1 m away, capped at 0.5 m
    assert abs(float(ranges[1, 0]) - 0.2) < 2.0 / 64  # wall ahead at x = 1


def test_bad_table_arguments_raise():
    mask = np.zeros((16, 16), bool)
    with pytest.raises(ValueError, match="num_angles"):
        PolarRangeTable.from_masks(mask, EXTENT, num_angles=35)
    with pytest.raises(ValueError, match="num_beams"):
        PolarRangeTable.from_masks(mask, EXTENT, num_angles=72, num_beams=7)
    with pytest.raises(ValueError, match="extents"):
        PolarRangeTable.from_masks(mask, (1.0, 1.0, 0.0, 2.0))
    with pytest.raises(ValueError, match="masks"):
        PolarRangeTable.from_masks(np.zeros((2, 3, 4, 5)), EXTENT)


def test_table_agrees_with_sphere_tracing_on_generated_maps():
    from dscrl.envs.lidar import sphere_trace_ranges
    from dscrl.envs.turtlebot import TurtleBotEnv, default_map_pool

    env = TurtleBotEnv(num_envs=256, map_pool=default_map_pool(num_maps=2), include_map=False, seed=0)
    env.reset()
    snapped = torch.round(env.pose[:, 2] / (2 * math.pi / 72)) * (2 * math.pi / 72)
    table = env.lidar_ranges()
    traced = sphere_trace_ranges(env.maps.sdf, env.maps.extent, env.maps.map_index, env.pose[:, :2], snapped, iterations=64)
    close = (table - traced).abs() < 2.42 / 224
    # The two casts differ by construction only at obstacle edges and in the SDF's own bilinear error.
    assert close.float().mean() > 0.9
    assert ((table - traced).abs() > 0.05).float().mean() < 0.04  # measured 2.3 % on 8 maps
    assert (table - traced).abs().median() < 0.25 * 2.42 / 224


def test_beam_angles_are_the_cast_directions(table):
    heading = torch.tensor([0.03, 1.0, -2.0])
    angles = table.beam_angles(heading)
    assert angles.shape == (3, 36)
    assert (torch.remainder(angles[:, 0] - heading + math.pi, 2 * math.pi) - math.pi).abs().max() <= math.pi / 72 + 1e-6
    point = torch.tensor([[-0.9, -0.9]]).expand(3, 2)
    # Casting at the snapped heading gives the same scan as at the raw heading.
    assert torch.equal(table.ranges(torch.zeros(3, dtype=torch.long), point, angles[:, 0]),
                       table.ranges(torch.zeros(3, dtype=torch.long), point, heading))


def test_threaded_build_of_full_size_maps_equals_the_serial_one_every_time():
    # Full-size maps (224 pixels: warps of 600+ pixels a side): OpenCV's warpAffine run from two
    # threads at once gave other tables in 5% of the maps built, beyond what small masks show.
    from dscrl.maps import LayoutGenerator, MapPool

    pool = MapPool.generate(LayoutGenerator.from_preset("turtlebot3"), num_maps=8, resolution=224, seed=3,
                            progress=False)
    masks, extents = torch.as_tensor(pool.mask), torch.as_tensor(pool.extent)

    def build(workers):
        return PolarRangeTable.from_masks(masks, extents, num_angles=72, num_beams=36, resolution=16,
                                          workers=workers).table

    serial = build(1)
    for _ in range(12):
        assert torch.equal(build(2), serial)


def test_threaded_build_equals_the_serial_one_map_for_map():
    rng = np.random.default_rng(0)
    masks = rng.random((5, 32, 32)) < 0.15
    extents = np.tile(np.array([-1.0, -1.0, 1.0, 1.0]), (5, 1))
    serial = PolarRangeTable.from_masks(masks, extents, num_angles=36, num_beams=36, workers=1)
    threaded = PolarRangeTable.from_masks(masks, extents, num_angles=36, num_beams=36, workers=3)
    assert torch.equal(serial.table, threaded.table)
    # Each map's table is its own: shuffling the maps shuffles the tables.
    order = [3, 0, 4, 1, 2]
    shuffled = PolarRangeTable.from_masks(masks[order], extents, num_angles=36, num_beams=36, workers=3)
    assert torch.equal(shuffled.table, serial.table[order])
    with pytest.raises(ValueError, match="workers"):
        PolarRangeTable.from_masks(masks, extents, workers=-1)
