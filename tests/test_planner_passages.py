"""WidePassagePlans: a plan through a tight gap is replanned on the map with the gap closed."""

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModuleBase
from torchrl.envs.utils import ExplorationType, set_exploration_type

from dscrl.maps.sdf import signed_distance_grid
from dscrl.planner import PlanningPolicy, WidePassagePlans
from dscrl.stl import parse
from dscrl.tasks import Task

RADIUS = 0.1
EXTENT = (-1.0, -1.0, 1.0, 1.0)
PIXELS = 200  # 1 cm per pixel
THROUGH = [(0.0, -0.5), (0.0, -0.25), (0.0, 0.0), (0.0, 0.25), (0.0, 0.5)]
AROUND = [(0.0, -0.5), (0.75, -0.3), (0.75, 0.0), (0.75, 0.3), (0.0, 0.5)]


def wall_map(detour_blocked=False):
    """A wall across y in [-0.1, 0.1] with a tight gap at |x| < 0.12 (1.5 cm of room beyond the
    radius on the 1 cm pixel grid) and a wide opening at x in [0.5, 1]; ``detour_blocked`` fills the opening too."""
    ys, xs = torch.meshgrid(torch.linspace(1, -1, PIXELS + 1)[:-1] - 0.005,
                            torch.linspace(-1, 1, PIXELS + 1)[:-1] + 0.005, indexing="ij")
    wall = (ys.abs() < 0.1) & (xs.abs() > 0.12) & ((xs < 0.5) | detour_blocked)
    sdf = torch.from_numpy(signed_distance_grid(wall.numpy())).float() * (2.0 / PIXELS)
    return wall, sdf


class GapReadingPlanner(TensorDictModuleBase):
    """A stand-in planner: straight through the gap when the map shows it open, else round the wall."""

    in_keys = [("map", "mask"), ("map", "extent"), "x0"]
    out_keys = ["plan"]
    _read = PlanningPolicy._read

    def __init__(self):
        super().__init__()
        self.calls = 0

    def forward(self, td):
        self.calls += 1
        gap_open = ~td["map", "mask"][:, PIXELS // 2, PIXELS // 2]
        plan = torch.where(gap_open.view(-1, 1, 1), torch.tensor(THROUGH), torch.tensor(AROUND))
        td["plan"] = plan.expand(td.batch_size[0], -1, -1).clone()
        return td


def make_inputs(n=2, detour_blocked=False):
    mask, sdf = wall_map(detour_blocked)
    return TensorDict({("map", "mask"): mask.expand(n, -1, -1).clone(),
                       ("map", "extent"): torch.tensor(EXTENT).expand(n, 4).clone(),
                       ("map", "sdf"): sdf.expand(n, -1, -1).clone(),
                       "x0": torch.tensor(THROUGH[0]).expand(n, 2).clone()}, [n])


@pytest.fixture
def task():
    avoid_only = parse("G[0,4] avoid")
    return Task(name="avoid", preset="turtlebot3", horizon=4, formula=avoid_only, regions=[], keep_free=[],
                ordered_regions=[], robot_radius=RADIUS, extent=EXTENT)


def deploy(wrapper, td):
    with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
        return wrapper(td)


def test_a_plan_through_a_tight_gap_is_replanned_round_the_wall(task):
    planner = GapReadingPlanner()
    td = make_inputs()
    mask_before = td["map", "mask"].clone()
    out = deploy(WidePassagePlans(planner, task, min_room=0.03), td)
    assert torch.allclose(out["plan"], torch.tensor(AROUND).expand(2, -1, -1))
    assert (out["plan_replans"] == 1).all()
    assert (out["plan_room"] > 0.09).all()            # capped room of the detour, against 1.5 cm in the gap
    assert torch.equal(out["map", "mask"], mask_before)  # the caller's map is not edited


def test_a_plan_with_room_enough_is_left_alone(task):
    planner = GapReadingPlanner()
    out = deploy(WidePassagePlans(planner, task, min_room=0.01), make_inputs())
    assert torch.allclose(out["plan"], torch.tensor(THROUGH).expand(2, -1, -1))
    assert (out["plan_replans"] == 0).all() and planner.calls == 1


def test_a_replanned_plan_that_violates_phi_is_not_kept(task):
    # with the opening filled, the detour crosses the wall: phi < 0, so the tight plan stays
    out = deploy(WidePassagePlans(GapReadingPlanner(), task, min_room=0.03), make_inputs(detour_blocked=True))
    assert torch.allclose(out["plan"], torch.tensor(THROUGH).expand(2, -1, -1))
    assert (out["plan_replans"] == 0).all()
    assert (task.robustness(out["plan"], lambda p: torch.ones(p.shape[:2])) > 0).all()


def test_sampling_passes_through_and_bad_arguments_are_refused(task):
    planner = GapReadingPlanner()
    wrapper = WidePassagePlans(planner, task)
    with torch.no_grad(), set_exploration_type(ExplorationType.RANDOM):
        out = wrapper(make_inputs())
    assert "plan_replans" not in out.keys() and planner.calls == 1
    for kwargs in ({"min_room": 0.0}, {"rounds": 0}, {"segment_points": -1}):
        with pytest.raises(ValueError):
            WidePassagePlans(planner, task, **kwargs)
