"""RewardMachineLoss: its machine's progress count on hand-made paths over the real task's regions."""

import warnings

import pytest
import torch

from dscrl.losses import RewardMachineLoss
from dscrl.losses.toy import toy_setup
from dscrl.maps import SignedDistanceField


@pytest.fixture(scope="module")
def machine():
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        planner, task, _ = toy_setup(batch=2, seed=0)
    regions = task.regions[:3]
    loss = RewardMachineLoss(planner, task, region_order=[r.name for r in regions])
    extent = planner.toy_world["extent"].clone()
    return loss, regions, extent


def _neutral_point(regions, extent):
    """A free point far from every region and from the walls."""
    xs = torch.linspace(float(extent[0]) + 0.35, float(extent[2]) - 0.35, 25)
    ys = torch.linspace(float(extent[1]) + 0.35, float(extent[3]) - 0.35, 25)
    grid = torch.cartesian_prod(xs, ys)
    gap = torch.stack([(grid - torch.tensor(r.center)).norm(dim=-1) - r.radius for r in regions]).amin(0)
    return grid[gap.argmax()], float(gap.max())


def _run(loss, extent, waypoints, mask=None):
    path = torch.stack([torch.as_tensor(w, dtype=torch.float32) for w in waypoints])[None]
    if mask is None:
        mask = torch.zeros(64, 64, dtype=torch.bool)
    sdf = SignedDistanceField(mask, extent)
    return {k: v[0] for k, v in loss.machine(path, sdf, extent[None]).items()}


def test_progress_counts_regions_visited_in_order(machine):
    loss, (a, b, c), extent = machine
    n, _ = _neutral_point([a, b, c], extent)
    run = _run(loss, extent, [n, a.center, n, b.center, n, c.center, n])
    assert int(run["progress"]) == 3
    assert float(run["reward"]) == pytest.approx(1.0)
    assert not bool(run["collided"])


def test_progress_stops_at_the_first_region_out_of_order(machine):
    loss, (a, b, c), extent = machine
    n, _ = _neutral_point([a, b, c], extent)
    assert int(_run(loss, extent, [n, c.center, b.center, a.center, n])["progress"]) == 1   # only a, last
    assert int(_run(loss, extent, [n, b.center, a.center, c.center])["progress"]) == 1      # a; b came before it
    assert int(_run(loss, extent, [n, a.center, c.center, b.center])["progress"]) == 2      # a, b; c came before b
    assert int(_run(loss, extent, [n, c.center, b.center, n])["progress"]) == 0


def test_partial_progress_is_shaped_towards_the_next_region(machine):
    loss, (a, b, c), extent = machine
    n, _ = _neutral_point([a, b, c], extent)
    none = _run(loss, extent, [n, n])
    one = _run(loss, extent, [n, a.center, n])
    two = _run(loss, extent, [n, a.center, b.center, n])
    assert [int(r["progress"]) for r in (none, one, two)] == [0, 1, 2]
    assert float(none["reward"]) < float(one["reward"]) < float(two["reward"]) < 1.0
    # Approaching b (the next region) after a raises the reward; approaching c does not.
    towards_b = torch.tensor(b.center) + 0.5 * (n - torch.tensor(b.center))
    towards_c = torch.tensor(c.center) + 0.5 * (n - torch.tensor(c.center))
    closer = _run(loss, extent, [n, a.center, towards_b])
    wrong_way = _run(loss, extent, [n, a.center, towards_c])
    assert int(closer["progress"]) == int(wrong_way["progress"]) == 1
    assert float(closer["reward"]) > float(wrong_way["reward"])
    diagonal = float((extent[2:] - extent[:2]).norm())
    gap = float((towards_b - torch.tensor(b.center)).norm()) - b.radius
    assert float(closer["reward"]) == pytest.approx((1 + 1 - gap / diagonal) / 3, abs=1e-5)


def test_regions_after_a_collision_do_not_count(machine):
    loss, (a, b, c), extent = machine
    n, _ = _neutral_point([a, b, c], extent)
    blocked = torch.zeros(64, 64, dtype=torch.bool)
    # An obstacle on the neutral point, which the path passes between a and b.
    from dscrl.maps import world_to_pixel

    row, col = (int(v) for v in world_to_pixel(n[None].numpy(), tuple(extent.tolist()), (64, 64))[0])
    blocked[max(row - 2, 0):row + 3, max(col - 2, 0):col + 3] = True
    run = _run(loss, extent, [a.center, n, b.center, c.center], mask=blocked)
    assert bool(run["collided"])
    assert int(run["progress"]) == 1
    assert float(run["reward"]) < 0


def test_region_order_must_name_task_regions(machine):
    loss, _, _ = machine
    with pytest.raises(ValueError, match="not among the task's regions"):
        RewardMachineLoss(loss.planner, loss.task, region_order=["nowhere"])
