"""The planner losses on a fixed batch from the real planner, task and signed distance field."""

import warnings

import pytest
import torch

from dscrl.losses import (
    planner_step,
    PIDLagrangian,
    RewardMachineLoss,
    RewardShapingLoss,
    STLConstrainedPGLoss,
    fit_length_model,
    group_baseline,
    plan_length,
)
from dscrl.losses.toy import sample_plan_batch, toy_setup
from dscrl.maps import SignedDistanceField

LOSSES = (STLConstrainedPGLoss, RewardShapingLoss, RewardMachineLoss)


@pytest.fixture(scope="module")
def toy():
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return toy_setup(batch=12, seed=3)


def _trainable(planner):
    return [p for p in planner.parameters() if p.requires_grad]


def _grads(scalar, params):
    grads = torch.autograd.grad(scalar, params, allow_unused=True)
    return [torch.zeros_like(p) if g is None else g for g, p in zip(grads, params)]


def _reference_phi_and_log_prob(planner, task, td, semantics="sound", temperature=10.0):
    evaluated = planner.evaluate(td)
    sdf = SignedDistanceField.from_field(td["map", "sdf"], td["map", "extent"])
    phi = task.robustness(evaluated["plan"], sdf, semantics=semantics, temperature=temperature)
    return phi, evaluated["plan_log_prob"]


def test_loss_stl_gradient_equals_autograd_of_lambda_phi_and_is_nonzero(toy):
    planner, task, td = toy
    params = _trainable(planner)
    loss = STLConstrainedPGLoss(planner, task, lagrangian=2.5, semantics="sound", temperature=10.0)
    got = _grads(loss(td)["loss_stl"], params)
    phi, _ = _reference_phi_and_log_prob(planner, task, td)
    expected = _grads(-(2.5 * phi).mean(), params)
    total = sum(g.abs().sum() for g in got)
    assert total > 0
    for g, e in zip(got, expected):
        torch.testing.assert_close(g, e, rtol=1e-5, atol=1e-7)


def test_loss_pg_equals_hand_computed_score_function_estimator(toy):
    planner, task, td = toy
    params = _trainable(planner)
    loss = STLConstrainedPGLoss(planner, task, lagrangian=PIDLagrangian())
    out = loss(td)
    _, log_prob = _reference_phi_and_log_prob(planner, task, td)
    reward = td["reward_h"]
    hand = -(log_prob * (reward - reward.mean())).mean()
    torch.testing.assert_close(out["loss_pg"], hand)
    for g, e in zip(_grads(out["loss_pg"], params), _grads(hand, params)):
        torch.testing.assert_close(g, e, rtol=1e-5, atol=1e-7)


class _SpyTask:
    """The real task, recording whether phi was asked for on a plan that carries grad."""

    def __init__(self, task):
        self.task = task
        self.calls_with_grad = 0

    def __getattr__(self, name):
        return getattr(self.task, name)

    def robustness(self, plan, sdf, **kwargs):
        self.calls_with_grad += int(plan.requires_grad)
        return self.task.robustness(plan, sdf, **kwargs)


def test_reward_shaping_gives_no_gradient_through_phi(toy):
    planner, task, td = toy
    params = _trainable(planner)
    spy = _SpyTask(task)
    loss = RewardShapingLoss(planner, spy, lagrangian=3.0, semantics="sound", temperature=10.0)
    out = loss(td)
    assert spy.calls_with_grad == 0
    assert [k for k in out.keys() if k.startswith("loss_")] == ["loss_pg"]
    # Its whole gradient is the score-function estimator of eq. (5) with phi a constant.
    phi, log_prob = _reference_phi_and_log_prob(planner, task, td)
    shaped = td["reward_h"] + 3.0 * phi.detach()
    hand = -(log_prob * (shaped - shaped.mean())).mean()
    torch.testing.assert_close(out["loss_pg"], hand)
    for g, e in zip(_grads(out["loss_pg"], params), _grads(hand, params)):
        torch.testing.assert_close(g, e, rtol=1e-5, atol=1e-7)


def test_ours_sends_phi_gradient_but_baselines_do_not(toy):
    planner, task, td = toy
    spies = {cls: _SpyTask(task) for cls in LOSSES}
    for cls, spy in spies.items():
        cls(planner, spy, lagrangian=1.0)(td)
    assert spies[STLConstrainedPGLoss].calls_with_grad == 1
    assert spies[RewardShapingLoss].calls_with_grad == 0
    assert spies[RewardMachineLoss].calls_with_grad == 0


def test_logged_statistics_use_exact_semantics(toy):
    planner, task, td = toy
    sdf = SignedDistanceField.from_field(td["map", "sdf"], td["map", "extent"])
    exact = task.robustness(td["plan"], sdf, semantics="exact")
    for cls in LOSSES:
        out = cls(planner, task, lagrangian=0.5, semantics="logsumexp")(td)
        torch.testing.assert_close(out["robustness"], exact.mean())
        torch.testing.assert_close(out["satisfaction"], (exact > 0).float().mean())
        torch.testing.assert_close(out["violation"], torch.relu(-exact).mean())
        assert float(out["lambda"]) == 0.5


def test_renamed_keys_give_the_same_losses(toy):
    planner, task, td = toy
    loss = STLConstrainedPGLoss(planner, task, lagrangian=1.0)
    reference = loss(td)
    renamed = td.clone()
    renamed.rename_key_("reward_h", "control_feedback")
    renamed.rename_key_(("map", "sdf"), "distance_field")
    renamed.rename_key_("plan_noise", ("planner", "noise"))
    loss.set_keys(reward_h="control_feedback", map_sdf="distance_field", plan_noise=("planner", "noise"))
    out = loss(renamed)
    for key in ("loss_pg", "loss_stl", "robustness", "satisfaction"):
        torch.testing.assert_close(out[key], reference[key])
    with pytest.raises(KeyError, match="noise"):
        loss(td)


def test_learned_baseline_trains_only_itself_through_loss_baseline(toy):
    planner, task, td = toy
    loss = STLConstrainedPGLoss(planner, task, lagrangian=1.0, baseline="learned")
    out = loss(td)
    assert "loss_baseline" in out.keys()
    baseline_params = list(loss.baseline_network.parameters())
    assert sum(g.abs().sum() for g in _grads(out["loss_baseline"], baseline_params)) > 0
    assert all(g.abs().sum() == 0 for g in _grads(out["loss_baseline"], _trainable(planner)))


def test_group_baseline_is_the_mean_of_the_other_plans_of_the_same_start():
    reward = torch.tensor([1.0, 2.0, 6.0, -4.0, 10.0, 7.0])
    group = torch.tensor([5, 5, 5, 2, 2, 9])
    expected = torch.tensor([4.0, 3.5, 1.5, 10.0, -4.0, 7.0])  # a plan alone in its group: b = r, no gradient
    torch.testing.assert_close(group_baseline(reward, group), expected)
    with pytest.raises(ValueError, match="plan_group"):
        group_baseline(reward, group.float())


def test_group_baseline_removes_the_spread_between_starts_from_the_advantage(toy):
    planner, task, td = toy
    td = td.clone()
    n = td.batch_size[0]
    group = torch.arange(n) // 3
    # rewards that differ by start far more than within it: the per-start baseline leaves only the latter
    td["reward_h"] = -100.0 * group.float() - torch.arange(n).remainder(3).float()
    grouped = STLConstrainedPGLoss(planner, task, lagrangian=1.0, baseline="group")
    with pytest.raises(KeyError, match="plan_group"):
        grouped(td)
    td["plan_group"] = group
    out_group = grouped(td)
    out_mean = STLConstrainedPGLoss(planner, task, lagrangian=1.0, baseline="mean")(td)
    assert out_group["advantage_std"] < 2.0 < 100.0 < out_mean["advantage_std"]
    advantage = td["reward_h"] - group_baseline(td["reward_h"], group)
    expected = -(planner.evaluate(td)["plan_log_prob"] * advantage).mean()
    torch.testing.assert_close(out_group["loss_pg"], expected)


def test_lagrangian_state_is_in_the_loss_state_dict(toy):
    planner, task, _ = toy
    loss = STLConstrainedPGLoss(planner, task, lagrangian=PIDLagrangian(kp=1.0, ki=0.5))
    for cost in (0.3, 0.6):
        loss.lagrangian.update(cost)
    state = loss.state_dict()
    assert "lagrangian.value" in state and "lagrangian.integral" in state
    fresh = STLConstrainedPGLoss(planner, task, lagrangian=PIDLagrangian(kp=1.0, ki=0.5))
    fresh.load_state_dict(state)
    assert float(fresh.lagrangian.value) == float(loss.lagrangian.value) != 1.0


@pytest.mark.parametrize("kwargs, word", [
    (dict(semantics="fuzzy"), "semantics"),
    (dict(baseline="median"), "baseline"),
    (dict(temperature=0.0), "temperature"),
    (dict(estimator="reinforce"), "estimator"),
])
def test_bad_settings_are_named(toy, kwargs, word):
    planner, task, _ = toy
    for cls in LOSSES:
        with pytest.raises(ValueError, match=word):
            cls(planner, task, **kwargs)


def test_wrong_planner_or_task_is_named(toy):
    planner, task, _ = toy
    with pytest.raises(TypeError, match="evaluate"):
        STLConstrainedPGLoss(torch.nn.Linear(2, 2), task)
    with pytest.raises(TypeError, match="robustness"):
        STLConstrainedPGLoss(planner, object())


def _train(loss_cls, steps=4, seed=0):
    """The recipe a user writes; only ``loss_cls`` differs between the three runs."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        planner, task, _ = toy_setup(batch=8, seed=seed)
    loss = loss_cls(planner, task, lagrangian=PIDLagrangian(kp=1.0, ki=0.2), semantics="sound",
                    temperature=10.0, baseline="mean")
    optimiser = torch.optim.Adam(loss.parameters(), lr=1e-3)
    torch.manual_seed(seed)
    history = []
    for _ in range(steps):
        batch = sample_plan_batch(planner, planner.toy_world, 8)
        out = planner_step(loss, optimiser, batch)
        history.append(out.detach())
    return planner, loss, history


def test_swapping_the_loss_class_changes_nothing_else():
    runs = {cls: _train(cls) for cls in LOSSES}
    logged = {cls: {k for k in h[0].keys() if not k.startswith(("loss_", "rm_"))} for cls, (_, _, h) in runs.items()}
    common = {"lambda", "robustness", "satisfaction", "violation"}
    for cls, keys in logged.items():
        assert common <= keys, cls
    first = {cls: h[0] for cls, (_, _, h) in runs.items()}
    # Same seed, same first batch: every loss saw the same plans before its first step.
    ref = first[STLConstrainedPGLoss]
    for cls in LOSSES:
        torch.testing.assert_close(first[cls]["robustness"], ref["robustness"])
        torch.testing.assert_close(first[cls]["reward_h"], ref["reward_h"])
    for cls, (planner, loss, history) in runs.items():
        assert all(torch.isfinite(h["loss_pg"]) for h in history), cls
        assert int(loss.lagrangian.num_updates) == len(history)
    # The three objectives train the planner differently.
    finals = [torch.cat([p.detach().flatten() for p in _trainable(runs[cls][0])]) for cls in LOSSES]
    assert not torch.allclose(finals[0], finals[1]) and not torch.allclose(finals[0], finals[2])


def test_length_model_fits_the_slope_on_the_rows_asked_and_clips_it_at_zero():
    g = torch.Generator().manual_seed(0)
    length = torch.rand(200, generator=g) * 4 + 1
    reward = 3.0 - 2.0 * length + 0.01 * torch.randn(200, generator=g)
    fitted = torch.rand(200, generator=g) < 0.7
    reward_failed = torch.where(fitted, reward, torch.full_like(reward, -50.0))  # failures off the line
    slope, r2 = fit_length_model(length, reward_failed, fitted)
    assert abs(float(slope) - 2.0) < 0.01 and float(r2) > 0.99
    slope_all, _ = fit_length_model(length, reward_failed)
    assert abs(float(slope_all) - 2.0) > 0.1            # the failures, when fitted too, bend the line
    slope_up, _ = fit_length_model(length, 1.0 + length)   # longer pays more: no such gradient
    assert float(slope_up) == 0.0
    for rows in (torch.zeros(200, dtype=torch.bool), torch.arange(200) == 3):
        assert float(fit_length_model(length, reward, rows)[0]) == 0.0   # fewer than 2 rows: no fit
    assert float(fit_length_model(torch.ones(5), torch.arange(5.0))[0]) == 0.0  # no spread in length


def test_pathwise_estimator_is_the_gradient_of_the_fitted_length_model(toy):
    planner, task, td = toy
    td = td.clone()
    params = _trainable(planner)
    length = plan_length(td["plan"])
    td["reward_h"] = -0.5 * length.detach()
    loss = STLConstrainedPGLoss(planner, task, lagrangian=1.0, estimator="pathwise")
    with pytest.raises(KeyError, match="success"):
        loss(td)
    td["success"] = torch.ones(td.batch_size[0], dtype=torch.bool)
    out = loss(td)
    torch.testing.assert_close(out["reward_slope"], torch.tensor(0.5), rtol=1e-4, atol=1e-5)
    assert float(out["reward_r2"]) > 0.999
    expected = _grads((0.5 * plan_length(planner.evaluate(td)["plan"])).mean(), params)
    got = _grads(out["loss_pg"], params)
    assert sum(g.abs().sum() for g in got) > 0
    for g, e in zip(got, expected):
        torch.testing.assert_close(g, e, rtol=1e-4, atol=1e-6)
    # the same batch under the score-function estimator gives another gradient
    score = STLConstrainedPGLoss(planner, task, lagrangian=1.0)(td)
    assert not torch.allclose(score["loss_pg"], out["loss_pg"])
    # the reward model needs no baseline: a learned baseline is neither run nor trained
    learned = STLConstrainedPGLoss(planner, task, lagrangian=1.0, estimator="pathwise", baseline="learned")(td)
    assert "loss_baseline" not in learned.keys() and "advantage_std" not in learned.keys()
    assert "advantage_std" in score.keys()


def test_ppo_update_docstring_runs():
    import doctest

    from dscrl.losses import ppo

    result = doctest.testmod(ppo)
    assert result.attempted > 0 and result.failed == 0
