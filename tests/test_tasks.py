"""dscrl.tasks: the five paper tasks, their feasibility at the planner's step size, and robustness."""

import math

import numpy as np
import pytest
import torch

from dscrl.stl import Predicate
from dscrl.tasks import TASK_NAMES, Region, make_task

PRESETS = ("turtlebot3", "doggo")
# 75% of the planner's default delta_g = 0.2 per coordinate: slack for detours around obstacles.
STEP = 0.15


def free_field(points):
    return torch.full(points.shape[:2], 1.0, dtype=points.dtype)


def disc_obstacle(center, radius):
    c = torch.tensor(center, dtype=torch.float64)

    def field(points):
        return (points - c.to(points.dtype)).norm(dim=-1) - radius

    return field


def build_plan(task, start, step=STEP):
    """A plan moving at most ``step`` per subgoal: visit the task's regions in order (cyclically
    for Loop and Signal), entering each to half its radius, waiting in a region until the
    Sequence slice of the next one opens, then staying put."""
    centres = {r.name: np.array(r.center) for r in task.regions}
    radius = {r.name: r.radius for r in task.regions}
    T = task.horizon
    order = list(task.ordered_regions)
    cyclic = task.name in ("loop", "signal")
    earliest = {}
    if task.name == "sequence":  # region i counts only from step i T / N on
        earliest = {name: i * T // len(order) for i, name in enumerate(order)}
    pos, plan, k = np.array(start, dtype=float), [np.array(start, dtype=float)], 0
    while len(plan) < T + 1:
        name = order[k % len(order)] if cyclic else order[min(k, len(order) - 1)]
        offset = centres[name] - pos
        distance = np.linalg.norm(offset)
        goal = 0.5 * radius[name]
        if distance > goal:
            pos = pos + offset / distance * min(step, distance - goal + 1e-9)
        elif len(plan) - 1 >= earliest.get(name, 0) and (cyclic or k < len(order) - 1):
            k += 1
            continue
        plan.append(pos.copy())
    return torch.tensor(np.stack(plan), dtype=torch.float64)[None]


def starts(task, n=5):
    xmin, ymin, xmax, ymax = task.extent
    margin = 2 * task.robot_radius
    xs = np.linspace(xmin + margin, xmax - margin, n)
    return [(x, y) for x in xs for y in np.linspace(ymin + margin, ymax - margin, n)]


@pytest.mark.parametrize("preset", PRESETS)
@pytest.mark.parametrize("name", TASK_NAMES)
def test_every_task_is_feasible_from_anywhere_at_three_quarters_of_the_planner_step(name, preset):
    task = make_task(name, preset)
    plans = torch.cat([build_plan(task, s) for s in starts(task)])
    assert plans.shape == (25, task.horizon + 1, 2)
    steps = (plans[:, 1:] - plans[:, :-1]).norm(dim=-1)
    assert steps.max() <= STEP + 1e-6
    rho = task.robustness(plans, free_field)
    assert (rho > 0).all(), (name, preset, rho.min().item())


@pytest.mark.parametrize("preset", PRESETS)
@pytest.mark.parametrize("name", TASK_NAMES)
def test_task_structure(name, preset):
    task = make_task(name, preset)
    assert task.name == name and task.preset == preset
    assert "avoid" in task.formula.atoms() and "avoid" not in task.formula.bound_predicates()
    assert str(task.formula).endswith(f"& G[0,{task.horizon}] avoid")
    assert set(task.formula.bound_predicates()) == {r.name for r in task.regions}
    xmin, ymin, xmax, ymax = task.extent
    for region in task.regions:
        assert isinstance(region, Region) and 0.2 <= region.radius <= 0.25
        x, y = region.center
        clearance = min(x - xmin, xmax - x, y - ymin, ymax - y) - region.radius
        assert clearance >= 0.35, (region, clearance)
    assert [c for c, _ in task.keep_free] == [r.center for r in task.regions]
    assert all(radius > r.radius for (_, radius), r in zip(task.keep_free, task.regions))
    assert set(task.ordered_regions) <= {r.name for r in task.regions}
    for a in task.regions:  # regions do not overlap
        for b in task.regions:
            if a.name < b.name:
                assert math.dist(a.center, b.center) > a.radius + b.radius


def test_default_horizons_and_loop_formula():
    assert make_task("loop").horizon == 60 and make_task("loop", "doggo").horizon == 80
    task = make_task("loop", "turtlebot3", horizon=50)
    assert str(task.formula) == "G[0,25](F[0,25] A & F[0,25] B & F[0,25] C) & G[0,50] avoid"
    assert str(make_task("signal").formula).startswith(
        "G[0,30](F[0,30] A & F[0,30] B & F[0,30] C) U[0,1] F[0,60](C & F[15,60] C) & F[0,60] Y")


def test_robustness_binds_avoid_to_the_sdf_minus_the_robot_radius():
    task = make_task("cover", "turtlebot3", horizon=30)
    plan = build_plan(task, (0.0, 0.0))
    clear = task.robustness(plan, free_field)
    assert clear.item() > 0
    # an obstacle on the route: the avoid term decides, with the robot radius as margin
    point = plan[0, 10].tolist()
    blocked = disc_obstacle(point, 0.05)
    rho = task.robustness(plan, blocked)
    assert rho.item() == pytest.approx(-0.05 - task.robot_radius, abs=1e-9)
    assert task.robustness(plan, blocked, margin=0.0).item() == pytest.approx(-0.05, abs=1e-9)
    # semantics and gradients
    plan = plan.clone().requires_grad_(True)
    sound = task.robustness(plan, free_field, semantics="sound", temperature=20.0)
    assert sound.item() <= clear.item() + 1e-9
    sound.sum().backward()
    assert torch.isfinite(plan.grad).all() and plan.grad.abs().sum() > 0


def test_robustness_with_a_maps_signed_distance_field():
    maps = pytest.importorskip("dscrl.maps")
    task = make_task("sequence", "turtlebot3")
    mask = np.zeros((121, 121), dtype=bool)
    mask[55:66, 55:66] = True  # a 0.22 m square obstacle in the middle
    sdf = maps.SignedDistanceField(mask, task.extent)
    avoid = task.avoid_predicate(sdf)
    assert isinstance(avoid, Predicate) and avoid.margin == pytest.approx(task.robot_radius)
    through_middle = torch.zeros(1, task.horizon + 1, 2, dtype=torch.float32)
    assert task.robustness(through_middle, sdf).item() < 0
    plan = build_plan(task, (-1.0, 1.0)).float()
    assert task.robustness(plan, sdf).item() > 0


def test_make_task_refuses_bad_arguments():
    with pytest.raises(ValueError, match="unknown task 'patrol'"):
        make_task("patrol")
    with pytest.raises(ValueError, match="unknown preset"):
        make_task("loop", preset="car")
    with pytest.raises(ValueError, match="horizon must be"):
        make_task("loop", horizon=2)
    task = make_task("loop")
    with pytest.raises(ValueError, match="T\\+1 = 61"):
        task.robustness(torch.zeros(1, 10, 2), free_field)
    with pytest.raises(ValueError, match="sdf must be"):
        task.robustness(torch.zeros(1, 61, 2), "grid")
