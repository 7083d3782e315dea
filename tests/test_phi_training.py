import pytest
import torch

from dscrl.collectors.plan_follow import encode_pool_maps
from dscrl.maps import LayoutGenerator, MapPool
from dscrl.planner import MapEncoder, PlanningPolicy
from dscrl.planner.phi_training import phi_hinge_step
from dscrl.tasks import make_task


def test_phi_hinge_steps_lower_the_hinge_and_only_move_the_decoder():
    torch.manual_seed(0)
    task = make_task("cover", horizon=20)
    pool = MapPool.generate(LayoutGenerator.from_preset("turtlebot3", keep_free=task.keep_free),
                            num_maps=2, resolution=64, seed=0, progress=False)
    planner = PlanningPolicy(horizon=20, encoder=MapEncoder(resolution=64, token_grid=4).freeze(), init_scale=0.1)
    optimizer = torch.optim.Adam(planner.decoder_parameters(), lr=3e-3)
    embedding = encode_pool_maps(planner, pool.mask)
    encoder_before = [p.clone() for p in planner.encoder.parameters()]
    maps = torch.tensor([0, 1])
    x0 = torch.zeros(4, 2)
    losses = [phi_hinge_step(planner, optimizer, task, pool, embedding, maps, x0, temperature=20.0)[0]
              for _ in range(40)]
    assert losses[-1] < 0.8 * losses[0]
    assert all(torch.equal(a, b) for a, b in zip(encoder_before, planner.encoder.parameters()))


def test_starts_must_split_evenly_over_the_maps():
    import pytest

    task = make_task("cover", horizon=5)
    pool = MapPool.generate(LayoutGenerator.from_preset("turtlebot3"), num_maps=2, resolution=32, seed=0, progress=False)
    planner = PlanningPolicy(horizon=5, encoder=MapEncoder(resolution=32, token_grid=2).freeze())
    with pytest.raises(ValueError, match="multiple"):
        phi_hinge_step(planner, torch.optim.Adam(planner.decoder_parameters()), task, pool,
                       encode_pool_maps(planner, pool.mask), torch.tensor([0, 1]), torch.zeros(3, 2), 10.0)


def one_map_hinge(init_scale: float):
    """A Cover task on one 64 x 64 map, an untrained planner, and ``step(**hinge)``: the loss of one
    phi_hinge_step with the same weights and noise at a zero learning rate (only the loss differs)."""
    task = make_task("cover", horizon=6)
    pool = MapPool.generate(LayoutGenerator.from_preset("turtlebot3", keep_free=task.keep_free),
                            num_maps=1, resolution=64, seed=0, progress=False)
    planner = PlanningPolicy(horizon=6, encoder=MapEncoder(resolution=64, token_grid=4).freeze(), init_scale=init_scale)
    embedding = encode_pool_maps(planner, pool.mask)
    maps, x0 = torch.tensor([0]), pool.starts[:1].float().repeat(2, 1)

    def step(**hinge):
        torch.manual_seed(0)
        optimizer = torch.optim.SGD(planner.decoder_parameters(), lr=0.0)
        return phi_hinge_step(planner, optimizer, task, pool, embedding, maps, x0, 50.0, margin=0.03, **hinge)[0]

    torch.manual_seed(0)
    plan = planner.sample(pool.mask[[0, 0]], pool.extent[[0, 0]].float(), x0, embedding=embedding[[0, 0]])["plan"]
    return step, plan, task.avoid_predicate(pool.sdf_at(torch.tensor([0, 0])))


def test_avoid_weight_adds_the_per_subgoal_obstacle_hinge():
    hinge, plan, avoid = one_map_hinge(init_scale=0.1)

    def step(avoid_weight, avoid_margin=None):
        return hinge(avoid_weight=avoid_weight, avoid_margin=avoid_margin)

    clearance = avoid(plan)
    clearance = clearance[:, 1:]                       # g_0 = x0 is fixed: not part of the hinge
    expected = torch.relu(0.03 - clearance).mean()
    torch.testing.assert_close(step(2.0) - step(0.0), 2.0 * expected, rtol=1e-5, atol=1e-6)
    # a separate, larger clearance asked of every subgoal
    wider = torch.relu(0.08 - clearance).mean()
    assert wider > expected
    torch.testing.assert_close(step(2.0, 0.08) - step(0.0), 2.0 * wider, rtol=1e-5, atol=1e-6)


def test_avoid_segments_puts_the_same_hinge_on_points_inside_every_segment():
    from dscrl.planner.policy import segment_points

    hinge, plan, avoid = one_map_hinge(init_scale=0.3)

    def step(avoid_segments):
        return hinge(avoid_weight=1.0, avoid_margin=0.5, avoid_segments=avoid_segments)

    at_subgoals, inside = avoid(plan)[:, 1:], avoid(segment_points(plan, 2))
    # one mean over the subgoals and the 2 points of every segment (a 0.5 m ask: every point pays)
    expected = torch.relu(0.5 - torch.cat([at_subgoals, inside], dim=1)).mean() - torch.relu(0.5 - at_subgoals).mean()
    assert inside.shape == (2, 12)
    torch.testing.assert_close(step(2) - step(0), expected, rtol=1e-5, atol=1e-6)


def test_hard_starts_are_drawn_from_the_starts_that_fell_short_of_the_margin():
    from dscrl.planner.phi_training import draw_hard_starts

    last_rho = torch.full((4, 6), float("inf"))
    last_rho[0] = 0.5                       # map 0: every start seen, all past the margin
    last_rho[2, 1], last_rho[2, 3] = -0.2, 0.01   # map 2: two starts below the 0.03 margin
    maps, starts = draw_hard_starts(last_rho, 0.03, maps=5, starts_per_map=3,
                                    generator=torch.Generator().manual_seed(0))
    assert maps.tolist() == [2] * 5 and starts.shape == (15,)
    assert set(starts.tolist()) <= {1, 3}
    assert draw_hard_starts(torch.full((4, 6), 0.5), 0.03, maps=5, starts_per_map=3) is None
    with pytest.raises(ValueError, match="num_maps, bank"):
        draw_hard_starts(torch.zeros(6), 0.03, maps=1, starts_per_map=1)


def test_several_hypotheses_train_winner_takes_all():
    """With K hypotheses a start's loss is its best plan's hinge (plus others_weight times their
    mean): at others_weight 0 only the winner's query offsets get a gradient, and steps lower the loss."""
    task = make_task("cover", horizon=6)
    pool = MapPool.generate(LayoutGenerator.from_preset("turtlebot3", keep_free=task.keep_free),
                            num_maps=1, resolution=64, seed=0, progress=False)
    torch.manual_seed(0)
    planner = PlanningPolicy(horizon=6, encoder=MapEncoder(resolution=64, token_grid=4).freeze(), init_scale=0.1,
                             hypotheses=3, hypothesis_score=lambda plan, field: task.robustness(plan, field, semantics="exact"))
    with torch.no_grad():  # the head starts at zero, where every hypothesis is the same plan
        planner.head.weight.normal_(0, 0.1)
    embedding = encode_pool_maps(planner, pool.mask)
    maps, x0 = torch.tensor([0]), pool.starts[:1].float()

    def loss_of(others_weight, lr=0.0, optimizer=None):
        optimizer = optimizer or torch.optim.SGD(planner.decoder_parameters(), lr=lr)
        torch.manual_seed(0)
        return phi_hinge_step(planner, optimizer, task, pool, embedding, maps, x0, 50.0,
                              others_weight=others_weight, max_grad_norm=1e9)

    loss, rho = loss_of(0.0)
    assert rho.shape == (1,)
    moved = planner.hypothesis_queries.grad.abs().sum(dim=(0, 2, 3)) > 0     # [K]
    assert int(moved.sum()) == 1                                             # the winner alone
    # others_weight adds the mean over the K plans: with the same noise the loss grows by it
    assert loss_of(0.5)[0] > loss
    assert bool((planner.hypothesis_queries.grad.abs().sum(dim=(0, 2, 3)) > 0).all())
    optimizer = torch.optim.Adam(planner.decoder_parameters(), lr=1e-2)
    losses = [loss_of(0.05, optimizer=optimizer)[0] for _ in range(40)]
    assert losses[-1] < 0.8 * losses[0]


def test_pretraining_schedules_its_step_size_and_temperature_and_hands_on_the_weights_average():
    from dscrl.planner.phi_training import PhiPretraining

    torch.manual_seed(0)
    task = make_task("cover", horizon=10)
    pool = MapPool.generate(LayoutGenerator.from_preset("turtlebot3", keep_free=task.keep_free),
                            num_maps=2, resolution=32, seed=0, progress=False)
    planner = PlanningPolicy(horizon=10, encoder=MapEncoder(resolution=32, token_grid=2).freeze(), init_scale=0.1,
                             d_model=16, dim_feedforward=16, num_layers=1)
    optimizer = torch.optim.Adam(planner.decoder_parameters(), lr=1e-2)
    embedding = encode_pool_maps(planner, pool.mask)
    training = PhiPretraining(planner, optimizer, task, pool, lr=1e-2, lr_end=1e-3, temperature=50.0,
                              temperature_end=200.0, ema_decay=0.5)
    assert training.schedule(0) == pytest.approx((1e-2, 50.0))
    assert training.schedule(0.5) == pytest.approx((1e-2 * 0.1 ** 0.5, 50.0 * 4 ** 0.5))  # geometric
    assert training.schedule(1) == pytest.approx((1e-3, 200.0)) and training.schedule(2.25) == training.schedule(1)
    for step in range(5):  # the recipe's progress: step / (steps - 1)
        training.step(step / 4, embedding, torch.tensor([0, 1]), torch.zeros(4, 2))
    assert optimizer.param_groups[0]["lr"] == pytest.approx(1e-3)
    average, own = training.weights(), planner.state_dict()
    moved = [k for k in own if not torch.equal(average[k], own[k])]
    assert moved  # the average lags the weights it averages
    # the average survives a checkpoint: a fresh schedule loaded from the state hands on the same weights
    again = PhiPretraining(planner, optimizer, task, pool, lr=1e-2, ema_decay=0.5)
    again.load_state_dict(training.state_dict())
    assert all(torch.equal(again.weights()[k], average[k]) for k in average)
    constant = PhiPretraining(planner, optimizer, task, pool, lr=1e-2)
    assert constant.schedule(1) == (1e-2, 100.0) and constant.weights() is not None  # 0: constant, no average
    with pytest.raises(ValueError, match="ema_decay"):
        PhiPretraining(planner, optimizer, task, pool, lr=1e-2, ema_decay=1.0)
