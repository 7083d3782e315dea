"""Tests of dscrl.planner.BestOfNPlans: the most robust of N plans, deployed (sample and verify)."""

import pytest
import torch
from tensordict import TensorDict
from torchrl.envs.utils import ExplorationType, set_exploration_type

from dscrl.maps import SignedDistanceField
from dscrl.planner import BestOfNPlans, MapEncoder, PlanningPolicy

EXTENT = torch.tensor([-1.21, -1.21, 1.21, 1.21])


def square_maps(b):
    mask = torch.zeros(1, 224, 224, dtype=torch.bool)
    mask[0, 80:144, 80:144] = True  # a 0.7 m square in the middle
    return mask.expand(b, -1, -1)


def planner(**kw):
    torch.manual_seed(0)
    return PlanningPolicy(horizon=8, delta_g=0.2, encoder=MapEncoder(resolution=64, token_grid=4), d_model=16,
                          nhead=2, init_scale=0.8, **kw)


def batch(b=6):
    x0 = torch.stack([torch.full((b,), -0.9), torch.linspace(-0.9, 0.9, b)], dim=-1)
    return TensorDict({("map", "mask"): square_maps(b), ("map", "extent"): EXTENT.expand(b, 4).clone(), "x0": x0}, [b])


def reach(goal):
    """A score: minus the last subgoal's distance to ``goal`` (no map needed)."""
    return lambda plan, sdf, extent: -(plan[:, -1] - goal).norm(dim=-1)


def test_one_candidate_is_the_deterministic_plan_and_more_candidates_never_score_lower():
    policy, td = planner(min_clearance=0.12), batch()
    score = reach(torch.tensor([0.9, 0.9]))
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        alone = policy(td.clone())["plan"]
        one = BestOfNPlans(policy, score, candidates=1)(td.clone())
        many = BestOfNPlans(policy, score, candidates=32, generator=torch.Generator().manual_seed(0))(td.clone())
    torch.testing.assert_close(one["plan"], alone)
    assert (one["plan_candidate"] == 0).all()
    torch.testing.assert_close(one["plan_score"], score(alone, None, None))
    torch.testing.assert_close(many["plan_score"], score(many["plan"], None, None))  # the score of the kept plan
    assert (many["plan_score"] >= one["plan_score"] - 1e-6).all()
    assert float(many["plan_score"].mean()) > float(one["plan_score"].mean()) + 0.05  # samples reach farther
    assert (many["plan_candidate"] > 0).any()
    torch.testing.assert_close(many["plan"][:, 0], td["x0"])
    assert float((many["plan"][:, 1:] - many["plan"][:, :-1]).abs().max()) <= policy.delta_g + 1e-5


def test_sampled_candidates_go_through_the_deployed_clearance_projection():
    exact = SignedDistanceField(square_maps(1)[0], EXTENT)
    worst = {}
    for min_clearance in (None, 0.12):
        policy, td = planner(min_clearance=min_clearance), batch(8)
        # the score prefers plans ending at the square's centre: only the projection keeps them out
        with set_exploration_type(ExplorationType.DETERMINISTIC):
            out = BestOfNPlans(policy, reach(torch.zeros(2)), candidates=16,
                               generator=torch.Generator().manual_seed(1))(td.clone())
        worst[min_clearance] = exact(out["plan"][:, 1:].reshape(-1, 2)).view(8, -1).amin(dim=1)
    assert float(worst[None].min()) < 0                      # unprojected, the best candidates enter the square
    assert float(worst[0.12].min()) > 0.05 and float((worst[0.12] >= 0.119).float().mean()) >= 0.75


def test_outside_deterministic_mode_it_is_the_planner_and_bad_arguments_raise():
    policy, td = planner(), batch(4)
    best = BestOfNPlans(policy, reach(torch.zeros(2)), candidates=4)
    with set_exploration_type(ExplorationType.RANDOM):
        torch.manual_seed(3)
        sampled = best(td.clone())
        torch.manual_seed(3)
        direct = policy(td.clone())
    torch.testing.assert_close(sampled["plan"], direct["plan"])
    assert "plan_candidate" not in sampled.keys()
    with pytest.raises(ValueError, match="candidates"):
        BestOfNPlans(policy, reach(torch.zeros(2)), candidates=0)
    with pytest.raises(TypeError, match="callable"):
        BestOfNPlans(policy, 3.0)
    wrong = BestOfNPlans(policy, lambda plan, sdf, extent: plan[:, -1], candidates=2)  # [R, 2], not [R]
    with pytest.raises(ValueError, match="one score per plan"), set_exploration_type(ExplorationType.DETERMINISTIC):
        wrong(td.clone())


def test_exact_robustness_of_a_task_picks_satisfying_plans():
    from dscrl.tasks import make_task

    task = make_task("sequence", preset="turtlebot3", horizon=8)
    policy = planner(min_clearance=0.12)

    def exact(plan, sdf, extent):
        return task.robustness(plan, SignedDistanceField.from_field(sdf, extent), semantics="exact")

    b = 6
    td = batch(b)
    td.set(("map", "sdf"), SignedDistanceField(square_maps(1)[0], EXTENT).field.expand(b, -1, -1))
    with set_exploration_type(ExplorationType.DETERMINISTIC), torch.no_grad():
        alone = policy(td.clone())["plan"]
        out = BestOfNPlans(policy, exact, candidates=16, generator=torch.Generator().manual_seed(0))(td.clone())
    field = td["map", "sdf"]
    rho_alone = exact(alone, field, td["map", "extent"])
    rho_best = exact(out["plan"], field, td["map", "extent"])
    torch.testing.assert_close(rho_best, out["plan_score"])
    assert (rho_best >= rho_alone - 1e-6).all() and float(rho_best.mean()) > float(rho_alone.mean())


def test_candidates_on_several_maps_project_as_they_do_one_map_at_a_time():
    # chunk=1: one map's candidates per projection; chunk=3: three maps' candidates in one. Same
    # draws, so the same plans.
    masks = torch.zeros(3, 224, 224, dtype=torch.bool)
    for k, lo in enumerate((60, 80, 100)):
        masks[k, lo:lo + 64, 80:144] = True
    x0 = torch.tensor([[-0.9, 0.3], [-0.9, 0.0], [-0.9, -0.4]])
    td = TensorDict({("map", "mask"): masks, ("map", "extent"): EXTENT.expand(3, 4).clone(), "x0": x0}, [3])
    policy = planner(min_clearance=0.12, preferred_clearance=0.18, clear_segments=2)
    score = reach(torch.tensor([0.9, 0.0]))
    out = {}
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        for chunk in (1, 3):
            out[chunk] = BestOfNPlans(policy, score, candidates=6, chunk=chunk,
                                      generator=torch.Generator().manual_seed(2))(td.clone())
    torch.testing.assert_close(out[1]["plan"], out[3]["plan"], atol=1e-5, rtol=0)
    assert torch.equal(out[1]["plan_candidate"], out[3]["plan_candidate"])


def test_the_docstring_examples_run():
    import doctest
    import warnings

    from dscrl.collectors import plan_follow
    from dscrl.planner import passages, phi_training, policy, refine, select

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        for module in (select, refine, passages, plan_follow, policy, phi_training):
            result = doctest.testmod(module, optionflags=doctest.ELLIPSIS)
            assert result.attempted > 0 and result.failed == 0, module.__name__


def test_plan_score_reads_the_segments_and_stays_a_lower_bound_of_phi():
    from dscrl.planner import plan_score
    from dscrl.tasks import make_task

    class AvoidOnly:  # phi = G avoid at the subgoals (the sequence task's own predicate), no regions
        avoid_predicate = staticmethod(make_task("sequence", preset="turtlebot3", horizon=4).avoid_predicate)

        def robustness(self, plan, sdf, semantics="exact"):
            return self.avoid_predicate(sdf)(plan).amin(dim=-1)

    task = AvoidOnly()
    field = SignedDistanceField(square_maps(1)[0], EXTENT)
    sdf, extent = field.field.reshape(1, 224, 224).expand(2, -1, -1), EXTENT.expand(2, 4)
    # two plans with the same subgoals clear of the square (|x| or |y| > 0.45 m): the first hops
    # over its corner, the second goes around it
    over = torch.tensor([[-0.6, 0.6], [-0.6, 0.6], [0.6, -0.6], [0.6, -0.6], [0.6, -0.6]])
    around = torch.tensor([[-0.6, 0.6], [0.6, 0.6], [0.6, -0.6], [0.6, -0.6], [0.6, -0.6]])
    plans = torch.stack([over, around])
    phi, path = plan_score(task)(plans, sdf, extent), plan_score(task, segment_points=8)(plans, sdf, extent)
    torch.testing.assert_close(phi, task.robustness(plans, SignedDistanceField.from_field(sdf, extent)))
    assert (path <= phi + 1e-6).all()
    assert (phi > 0.1).all()                                         # every subgoal is clear
    assert float(path[0]) < -0.2                                     # the hop's inside points are in the square
    assert 0.1 < float(path[1]) < float(phi[1])                      # the detour's sides pass 0.15 m from the square
    with pytest.raises(ValueError, match="segment_points"):
        plan_score(task, segment_points=-1)
