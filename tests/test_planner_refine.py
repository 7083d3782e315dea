"""Tests of dscrl.planner.RefinedPlans: deployed plans refined by gradient ascent on phi."""

import pytest
import torch
from tensordict import TensorDict
from torchrl.envs.utils import ExplorationType, set_exploration_type

from dscrl.maps import SignedDistanceField
from dscrl.planner import BestOfNPlans, MapEncoder, PlanningPolicy, RefinedPlans, plan_score
from dscrl.tasks import make_task

EXTENT = torch.tensor([-1.21, -1.21, 1.21, 1.21])
TASK = make_task("sequence", "turtlebot3", horizon=12)


def planner():
    torch.manual_seed(0)
    return PlanningPolicy(horizon=12, delta_g=0.2, encoder=MapEncoder(resolution=64, token_grid=4), d_model=16,
                          nhead=2, init_scale=0.3, min_clearance=TASK.robot_radius + 0.015)


def batch(b=6):
    mask = torch.zeros(1, 224, 224, dtype=torch.bool)
    mask[0, 100:124, 100:124] = True  # a small box in the middle
    x0 = torch.stack([torch.full((b,), -0.9), torch.linspace(-0.9, 0.9, b)], dim=-1)
    return TensorDict({("map", "mask"): mask.expand(b, -1, -1), ("map", "extent"): EXTENT.expand(b, 4).clone(),
                       "x0": x0}, [b])


@torch.no_grad()
def exact_phi(plan, td):
    return TASK.robustness(plan, SignedDistanceField.from_field(
        PlanningPolicy._map_sdf(td["map", "mask"], td["map", "extent"], None, td.batch_size[0]), td["map", "extent"]))


def test_refinement_raises_phi_of_plans_that_fall_short_and_never_lowers_it():
    policy, td = planner(), batch()
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        plain = policy(td.clone())
        refined = RefinedPlans(policy, TASK, steps=150)(td.clone())
    before, after = exact_phi(plain["plan"], td), exact_phi(refined["plan"], td)
    assert (before < 0).all()  # an untrained planner visits no region
    assert (after >= before - 1e-6).all()
    assert refined["plan_refined"].any() and (after[refined["plan_refined"]] > before[refined["plan_refined"]]).all()
    assert float(after.mean()) > float(before.mean()) + 0.1
    torch.testing.assert_close(refined["plan"][~refined["plan_refined"]], plain["plan"][~refined["plan_refined"]])
    # still a plan of eq. 6 from x0, read back from its deviations
    torch.testing.assert_close(refined["plan"][:, 0], td["x0"])
    assert float((refined["plan"][:, 1:] - refined["plan"][:, :-1]).abs().max()) <= policy.delta_g + 1e-5
    torch.testing.assert_close(refined["plan"], policy.plan_from_pretanh(td["x0"], refined["plan_pretanh"]))


def test_with_segment_points_a_plan_that_violates_phi_is_refined_on_phi_first():
    policy, td = planner(), batch()
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        plain = policy(td.clone())
        refined = RefinedPlans(policy, TASK, steps=100, segment_points=8)(td.clone())
    phi_before, phi_after = exact_phi(plain["plan"], td), exact_phi(refined["plan"], td)
    assert (phi_before < 0).all()  # all violate: each is refined and kept on phi alone
    kept = refined["plan_refined"]
    assert kept.any() and (phi_after[kept] > phi_before[kept]).all() and (phi_after >= phi_before - 1e-6).all()
    with pytest.raises(ValueError, match="segment_points"):
        RefinedPlans(policy, TASK, segment_points=-1)


def test_refinement_composes_with_best_of_n_and_leaves_sampling_alone():
    policy, td = planner(), batch(4)
    best = BestOfNPlans(policy, plan_score(TASK), candidates=4, generator=torch.Generator().manual_seed(0))
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        out = RefinedPlans(best, TASK, steps=20)(td.clone())
    assert out["plan_candidate"].shape == (4,) and out["plan_refined"].shape == (4,)
    torch.manual_seed(1)
    with set_exploration_type(ExplorationType.RANDOM):
        sampled = RefinedPlans(policy, TASK)(td.clone())
    torch.manual_seed(1)
    with set_exploration_type(ExplorationType.RANDOM):
        plain = policy(td.clone())
    assert "plan_refined" not in sampled.keys()
    torch.testing.assert_close(sampled["plan"], plain["plan"])


def test_bad_arguments_are_named():
    with pytest.raises(ValueError, match="steps"):
        RefinedPlans(planner(), TASK, steps=0)
    with pytest.raises(ValueError, match="lr"):
        RefinedPlans(planner(), TASK, lr=0.0)
    with pytest.raises(TypeError, match="PlanningPolicy"):
        RefinedPlans(torch.nn.Linear(2, 2), TASK)


class AvoidOnly:
    """A task whose spec is ``G avoid`` alone, to isolate the segment term."""

    robot_radius = TASK.robot_radius

    def avoid_predicate(self, field):
        return TASK.avoid_predicate(field)

    def robustness(self, plan, field, semantics="exact", temperature=None):
        return self.avoid_predicate(field)(plan[:, 1:]).amin(dim=-1)


class FixedPlans(torch.nn.Module):
    """A deployed planner whose plans are given deviations (what RefinedPlans reads and rewrites)."""

    def __init__(self, policy, deviations):
        super().__init__()
        self.planner, self.deviations = policy, deviations
        self.in_keys, self.out_keys = policy.in_keys, policy.out_keys

    def forward(self, td):
        pre = torch.atanh(self.deviations / self.planner.delta_g).expand(td.batch_size[0], -1, -1)
        td.set("plan_pretanh", pre.clone())
        td.set("plan_scale", torch.ones_like(pre))
        td.set("plan", self.planner.plan_from_pretanh(td["x0"], pre))
        return td


def test_a_segment_that_clips_a_corner_is_pushed_clear_only_when_segments_are_asked_for():
    torch.manual_seed(0)
    policy = PlanningPolicy(horizon=2, delta_g=0.2, encoder=MapEncoder(resolution=64, token_grid=4), d_model=16, nhead=2)
    mask = torch.zeros(1, 224, 224, dtype=torch.bool)
    mask[0, 100:124, 100:124] = True  # a box over [-0.13, 0.13] m in x and y
    td = TensorDict({("map", "mask"): mask, ("map", "extent"): EXTENT.view(1, 4).clone(),
                     "x0": torch.tensor([[-0.30, 0.12]])}, [1])
    # subgoals 6.5 cm clear of the box beyond the robot radius; the first segment passes its corner at 1.1 cm
    deployed = FixedPlans(policy, torch.tensor([[[0.18, 0.18], [0.12, 0.10]]]))
    field = SignedDistanceField.from_field(PlanningPolicy._map_sdf(mask, td["map", "extent"], None, 1), td["map", "extent"])
    task = AvoidOnly()

    def clearance(plan):
        from dscrl.planner.policy import segment_points

        with torch.no_grad():
            return (task.robustness(plan, field), task.avoid_predicate(field)(segment_points(plan, 16)).amin(-1))

    with set_exploration_type(ExplorationType.DETERMINISTIC):
        plain = deployed(td.clone())
        alone = RefinedPlans(deployed, task, steps=100)(td.clone())
        segments = RefinedPlans(deployed, task, steps=100, segment_points=8)(td.clone())
    (phi, inside), (phi_seg, inside_seg) = clearance(plain["plan"]), clearance(segments["plan"])
    assert float(phi) > 0.03 and float(inside) < 0.015  # satisfied, but the segment passes the corner at 1.1 cm
    assert not alone["plan_refined"].any()  # phi alone is past its margin: left as it is
    assert segments["plan_refined"].all()
    assert float(inside_seg) > float(inside) + 0.01 and float(phi_seg) >= 0.03 - 1e-6


def test_a_planner_with_several_hypotheses_is_refined_and_searched_like_one_plan():
    from dscrl.planner import exact_phi_score

    torch.manual_seed(0)
    policy = PlanningPolicy(horizon=12, delta_g=0.2, encoder=MapEncoder(resolution=64, token_grid=4), d_model=16,
                            nhead=2, init_scale=0.3, min_clearance=TASK.robot_radius + 0.015, hypotheses=3,
                            hypothesis_split="heads", hypothesis_score=exact_phi_score(TASK))
    with torch.no_grad():
        policy.refine_head.weight.normal_(0, 0.5)
    td = batch(4)
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        plain = policy(td.clone())
        best = BestOfNPlans(policy, plan_score(TASK), candidates=4, generator=torch.Generator().manual_seed(0))(td.clone())
        alone = BestOfNPlans(policy, plan_score(TASK), candidates=1)(td.clone())
        refined = RefinedPlans(policy, TASK, steps=20)(td.clone())
    torch.testing.assert_close(alone["plan"], plain["plan"])         # one candidate: the planner's own plan
    rho = exact_phi(plain["plan"], td)
    assert (exact_phi(best["plan"], td) >= rho - 1e-6).all()     # candidate 0 is the kept hypothesis's plan
    assert (exact_phi(refined["plan"], td) >= rho - 1e-6).all()  # refinement never lowers phi
    assert refined["plan"].shape == (4, 13, 2)
