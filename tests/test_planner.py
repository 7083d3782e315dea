"""Tests of dscrl.planner: PlanningPolicy (eq. 6), MapEncoder and its pre-training, control modules."""

import math

import cv2
import numpy as np
import pytest
import torch
from tensordict import TensorDict
from torchrl.envs.utils import ExplorationType, set_exploration_type

from dscrl.planner import MapEncoder, PlanningPolicy, make_control_modules, tanh_deviation_log_prob
from dscrl.planner.pretrain import pretrain_encoder, sdf_regression_loss
from dscrl.planner.policy import _field_and_slope

EXTENT = torch.tensor([-1.21, -1.21, 1.21, 1.21])


def synthetic_masks(n, size=224, seed=0):
    """Random discs and boxes, True = obstacle (independent of dscrl.maps)."""
    rng = np.random.default_rng(seed)
    masks = np.zeros((n, size, size), np.uint8)
    for m in masks:
        for _ in range(rng.integers(3, 8)):
            c = tuple(int(v) for v in rng.integers(0, size, 2))
            if rng.random() < 0.5:
                cv2.circle(m, c, int(rng.integers(size // 20, size // 8)), 1, -1)
            else:
                h = int(rng.integers(size // 20, size // 6))
                cv2.rectangle(m, c, (c[0] + h, c[1] + h // 2), 1, -1)
    return torch.from_numpy(masks.astype(bool))


def synthetic_sdf(masks, extent=EXTENT):
    """Signed distance in metres by OpenCV's distance transform, negative inside obstacles."""
    cell = float(extent[2] - extent[0]) / masks.shape[-1]
    out = []
    for m in masks.numpy().astype(np.uint8):
        outside = cv2.distanceTransform(1 - m, cv2.DIST_L2, 5)
        inside = cv2.distanceTransform(m, cv2.DIST_L2, 5)
        out.append((outside - inside) * cell)
    return torch.from_numpy(np.stack(out)).float()


def batch(b=6, same_map=False, seed=0):
    masks = synthetic_masks(1 if same_map else b, seed=seed)
    if same_map:
        masks = masks.expand(b, -1, -1)
    g = torch.Generator().manual_seed(seed)
    return TensorDict({("map", "mask"): masks, ("map", "extent"): EXTENT.expand(b, 4).clone(),
                       "x0": torch.rand(b, 2, generator=g) * 2 - 1}, [b])


@pytest.fixture(scope="module")
def encoder():
    torch.manual_seed(0)
    return MapEncoder()


def make_planner(encoder, horizon=12, **kw):
    torch.manual_seed(1)
    return PlanningPolicy(horizon=horizon, delta_g=0.2, encoder=encoder, d_model=32, nhead=4, num_layers=2, **kw)


@pytest.mark.parametrize("horizon", [1, 12, 40])
def test_plan_shapes_keys_and_start(encoder, horizon):
    planner = make_planner(encoder, horizon)
    td = planner(batch(5))
    assert td["plan"].shape == (5, horizon + 1, 2)
    for key in ("plan_loc", "plan_scale", "plan_noise", "plan_pretanh"):
        assert td[key].shape == (5, horizon, 2), key
    assert td["plan_log_prob"].shape == (5,)
    assert set(planner.out_keys) >= {"plan", "plan_loc", "plan_scale", "plan_noise", "plan_log_prob"}
    assert planner.in_keys == [("map", "mask"), ("map", "extent"), "x0"]
    assert torch.equal(td["plan"][:, 0], td["x0"])
    assert (td["plan_scale"] > 0).all()


def test_consecutive_subgoals_within_delta_g_per_coordinate(encoder):
    planner = make_planner(encoder, 30)
    with torch.no_grad():  # saturate tanh: huge loc and scale
        planner.head.bias.view(-1, 4)[:, :2] = 50.0
        planner.head.bias.view(-1, 4)[:, 2:] = 10.0
    td = planner(batch(8))
    step = td["plan"].diff(dim=1)
    assert (step.abs() <= planner.delta_g + 1e-6).all()
    assert (step.norm(dim=-1) <= math.sqrt(2) * planner.delta_g + 1e-6).all()
    assert step.abs().max() > 0.9 * planner.delta_g  # the bound is reached, not trivially small
    assert torch.isfinite(td["plan_log_prob"]).all()  # the stable Jacobian survives saturation


def test_log_prob_matches_transformed_normal(encoder):
    planner = make_planner(encoder, 10)
    td = planner(batch(4))
    dist = torch.distributions.TransformedDistribution(
        torch.distributions.Normal(td["plan_loc"], td["plan_scale"]),
        [torch.distributions.TanhTransform(), torch.distributions.AffineTransform(0.0, planner.delta_g)])
    expected = dist.log_prob(td["plan"].diff(dim=1).clamp(-0.2 + 1e-6, 0.2 - 1e-6)).sum(dim=(-2, -1))
    torch.testing.assert_close(td["plan_log_prob"], expected, rtol=1e-4, atol=1e-3)
    direct = tanh_deviation_log_prob(td["plan_pretanh"], td["plan_loc"], td["plan_scale"], planner.delta_g)
    torch.testing.assert_close(td["plan_log_prob"], direct)


def test_reparameterised_plan_carries_gradients_to_decoder_only(encoder):
    planner = make_planner(encoder, 10)
    td = planner(batch(4))
    (td["plan"][..., 0].sum() + td["plan_log_prob"].sum()).backward()
    decoder = [p for n, p in planner.named_parameters() if not n.startswith("encoder.")]
    assert all(p.grad is not None for p in decoder)
    assert any(float(p.grad.abs().sum()) > 0 for p in decoder)
    assert all(p.grad is None and not p.requires_grad for p in planner.encoder.parameters())
    assert not planner.encoder.training


def test_unfreeze_lets_gradients_reach_encoder():
    enc = MapEncoder(resolution=64, token_grid=4)
    planner = PlanningPolicy(horizon=5, encoder=enc, freeze_encoder=False, d_model=16, nhead=2, num_layers=1)
    td = batch(2)
    td["map", "mask"] = td["map", "mask"][:, ::4, ::4].contiguous()
    with torch.no_grad():
        planner.head.weight.normal_()
    planner(td)["plan"].sum().backward()
    assert any(p.grad is not None and float(p.grad.abs().sum()) > 0 for p in enc.features.parameters())


def test_evaluate_reproduces_the_sampled_plan_with_grad(encoder):
    planner = make_planner(encoder, 10)
    td = planner(batch(4)).detach()
    out = planner.evaluate(td)
    torch.testing.assert_close(out["plan"], td["plan"])
    torch.testing.assert_close(out["plan_log_prob"], td["plan_log_prob"])
    assert out["plan"].requires_grad and out["plan_log_prob"].requires_grad
    # Without the stored pre-tanh values the log-prob is recovered from the plan itself.
    td_plan_only = td.exclude("plan_pretanh")
    torch.testing.assert_close(planner.evaluate(td_plan_only)["plan_log_prob"], td["plan_log_prob"],
                               rtol=1e-3, atol=1e-2)
    # After a weight change, the stored plan keeps its noise but the new plan moves.
    with torch.no_grad():
        planner.head.bias.view(-1, 4)[:, 0] += 0.5
    moved = planner.evaluate(td)
    assert not torch.allclose(moved["plan"], td["plan"])
    assert not torch.allclose(moved["plan_log_prob"], td["plan_log_prob"])


def test_deterministic_mode_is_tanh_of_loc(encoder):
    planner = make_planner(encoder, 10)
    td = batch(4)
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        a = planner(td.clone())
        b = planner(td.clone())
    assert torch.equal(a["plan"], b["plan"])
    assert torch.equal(a["plan_noise"], torch.zeros_like(a["plan_noise"]))
    expected = planner.plan_from_pretanh(td["x0"], a["plan_loc"])
    torch.testing.assert_close(a["plan"], expected)
    torch.testing.assert_close(planner.plan(td["map", "mask"], td["map", "extent"], td["x0"]), expected)
    r1, r2 = planner(td.clone()), planner(td.clone())  # default: random
    assert not torch.equal(r1["plan"], r2["plan"])


def test_one_map_is_encoded_once_and_matches_per_row(encoder, monkeypatch):
    shared = make_planner(encoder, 10)
    td = batch(16, same_map=True)
    calls = []
    forward = encoder.forward
    monkeypatch.setattr(encoder, "forward", lambda m: (calls.append(m.shape[0]), forward(m))[1])
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        a = shared(td.clone())
        b = shared(TensorDict({**{k: v for k, v in td.items(True, True)},
                               ("map", "mask"): td["map", "mask"].clone()}, [16]))  # a copy, not a view
        shared.same_map = False
        c = shared(td.clone())
    assert calls == [1, 1, 16]
    torch.testing.assert_close(a["plan"], c["plan"], rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(b["plan"], c["plan"], rtol=1e-5, atol=1e-5)
    diff = batch(4)
    assert not PlanningPolicy._is_one_map(diff["map", "mask"], diff["map", "extent"])


def test_save_load_round_trip_gives_identical_plans(tmp_path, monkeypatch):
    monkeypatch.setenv("DSCRL_CACHE", str(tmp_path))
    torch.manual_seed(3)
    enc = MapEncoder()
    path = enc.save()
    assert path.parent == tmp_path
    planner = PlanningPolicy(horizon=20, encoder=MapEncoder.pretrained(on_missing="error"), d_model=32, nhead=4)
    with torch.no_grad():
        planner.head.weight.normal_(0, 0.1)
    torch.save(planner.state_dict(), tmp_path / "planner.pt")
    torch.manual_seed(99)
    other = PlanningPolicy(horizon=20, encoder=MapEncoder(), d_model=32, nhead=4)
    other.load_state_dict(torch.load(tmp_path / "planner.pt", weights_only=True))
    td = batch(5)
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        torch.testing.assert_close(planner(td.clone())["plan"], other(td.clone())["plan"], rtol=0, atol=0)
    assert torch.equal(MapEncoder.load(path).features[0].weight, enc.features[0].weight)


def test_packaged_weights_load_and_missing_weights_warn_or_raise(tmp_path, monkeypatch):
    monkeypatch.setenv("DSCRL_CACHE", str(tmp_path / "empty"))
    shipped = MapEncoder().packaged_weights_path()
    assert shipped.exists(), "dscrl ships pre-trained encoder weights for the default config"
    assert torch.equal(MapEncoder.pretrained(on_missing="error").features[0].weight,
                       MapEncoder.load(shipped).features[0].weight)
    monkeypatch.setattr(MapEncoder, "packaged_weights_path", lambda self: tmp_path / "none.pt")
    with pytest.raises(FileNotFoundError, match="dscrl.planner.pretrain"):
        MapEncoder.pretrained(on_missing="error")
    with pytest.warns(UserWarning, match="random frozen encoder"):
        enc = MapEncoder.pretrained(on_missing="random")
    assert enc.frozen
    with pytest.raises(ValueError, match="on_missing"):
        MapEncoder.pretrained(on_missing="download")


def test_encoder_pretraining_reduces_sdf_loss():
    masks = synthetic_masks(24, size=64, seed=5)
    sdf = synthetic_sdf(masks)
    extents = EXTENT.expand(24, 4)
    torch.manual_seed(0)
    enc = MapEncoder(resolution=64, token_grid=4)
    with torch.no_grad():
        before = float(sdf_regression_loss(enc, masks, sdf, extents))
    history = []
    pretrain_encoder(enc, masks, sdf, extents, steps=60, batch_size=8, lr=5e-3, progress=False, history=history)
    with torch.no_grad():
        after = float(sdf_regression_loss(enc, masks, sdf, extents))
    assert enc.frozen and not any(p.requires_grad for p in enc.parameters())
    assert after < 0.5 * before, (before, after)
    assert len(history) == 60


@pytest.mark.parametrize("bad, match", [
    (dict(horizon=0), "horizon"), (dict(horizon=5, delta_g=0.0), "delta_g"),
    (dict(horizon=5, d_model=30, nhead=4), "divisible"), (dict(horizon=5, min_scale=1.0), "min_scale"),
])
def test_bad_constructor_arguments_raise(encoder, bad, match):
    with pytest.raises(ValueError, match=match):
        PlanningPolicy(encoder=encoder, **bad)


def test_bad_inputs_raise_value_errors(encoder):
    planner = make_planner(encoder, 5)
    td = batch(3)
    with pytest.raises(ValueError, match="x0"):
        planner(TensorDict({("map", "mask"): td["map", "mask"], ("map", "extent"): td["map", "extent"],
                            "x0": torch.zeros(3, 3)}, [3]))
    with pytest.raises(ValueError, match="extent"):
        planner(TensorDict({("map", "mask"): td["map", "mask"], ("map", "extent"): torch.zeros(3, 4),
                            "x0": td["x0"]}, [3]))
    with pytest.raises(ValueError, match="mask"):
        MapEncoder()(torch.zeros(2, 3, 4, 5, dtype=torch.bool))


def test_control_modules_feed_clip_ppo_loss():
    from torchrl.data import Bounded
    from torchrl.objectives import ClipPPOLoss
    from torchrl.objectives.value import GAE

    spec = Bounded(low=torch.tensor([-0.2, -2.0]), high=torch.tensor([0.2, 2.0]), shape=(2,))
    actor, critic = make_control_modules(40, spec)
    n, t = 4, 8
    td = TensorDict({"observation": torch.randn(n, t, 40), "goal_obs": torch.randn(n, t, 2)}, [n, t])
    with torch.no_grad():
        actor(td)
    assert (td["action"][..., 0].abs() <= 0.2).all() and (td["action"][..., 1].abs() <= 2.0).all()
    td["next"] = TensorDict({"observation": torch.randn(n, t, 40), "goal_obs": torch.randn(n, t, 2),
                             "reward": torch.randn(n, t, 1), "done": torch.zeros(n, t, 1, dtype=torch.bool),
                             "terminated": torch.zeros(n, t, 1, dtype=torch.bool)}, [n, t])
    GAE(gamma=0.99, lmbda=0.95, value_network=critic)(td)
    loss_module = ClipPPOLoss(actor, critic)
    losses = loss_module(td)
    total = losses["loss_objective"] + losses["loss_critic"] + losses["loss_entropy"]
    total.backward()
    assert all(torch.isfinite(losses[k]) for k in ("loss_objective", "loss_critic", "loss_entropy"))
    assert any(p.grad is not None and float(p.grad.abs().sum()) > 0 for p in actor.parameters())
    assert any(p.grad is not None and float(p.grad.abs().sum()) > 0 for p in critic.parameters())
    with pytest.raises(ValueError, match="observation_dim"):
        make_control_modules(0, spec)


def test_control_modules_read_the_next_subgoal_and_the_near_range_lidar():
    from torchrl.data import Bounded

    from dscrl.planner.control import NearRangeLidar

    spec = Bounded(-1.0, 1.0, shape=(2,))
    actor, critic = make_control_modules(40, spec, next_goal_key="next_goal_obs", lidar=(slice(4, 40), 3.5),
                                         near_range=0.5)
    assert "next_goal_obs" in actor.in_keys and "next_goal_obs" in critic.in_keys
    td = TensorDict({"observation": torch.rand(3, 40), "goal_obs": torch.randn(3, 2),
                     "next_goal_obs": torch.randn(3, 2)}, [3])
    with torch.no_grad():
        actor(td)
        critic(td)
        moved = td.clone()
        moved["next_goal_obs"] = moved["next_goal_obs"] + 1.0
        # the next subgoal changes the value (the network reads it)
        assert not torch.allclose(critic(moved)["state_value"], td["state_value"])
    # the feature: 1 at the sensor, 0 from near_range on, linear in between
    features = NearRangeLidar(slice(1, 4), max_range=3.5, near_range=0.5)
    observation = torch.tensor([[9.0, 0.0, 0.25 / 3.5, 1.0]])
    out = features(observation)
    assert out.shape == (1, 7) and features.extra_features(4) == 3
    torch.testing.assert_close(out[0, 4:], torch.tensor([1.0, 0.5, 0.0]))
    torch.testing.assert_close(out[0, :4], observation[0])
    with pytest.raises(ValueError, match="lidar"):
        make_control_modules(40, spec, near_range=0.5)
    with pytest.raises(ValueError, match="near_range"):
        NearRangeLidar(slice(0, 2), 3.5, 0.0)


def test_control_modules_read_the_share_of_the_subgoal_budget_spent():
    from torchrl.data import Bounded

    actor, critic = make_control_modules(40, Bounded(-1.0, 1.0, shape=(2,)), time_key="subgoal_time")
    assert actor.in_keys[-1] == "subgoal_time" and critic.in_keys[-1] == "subgoal_time"
    td = TensorDict({"observation": torch.rand(3, 40), "goal_obs": torch.randn(3, 2),
                     "subgoal_time": torch.zeros(3, 1)}, [3])
    with torch.no_grad():
        early = actor(td.clone())["loc"]
        late = td.clone()
        late["subgoal_time"] = torch.full((3, 1), 0.9)
        assert not torch.allclose(actor(late)["loc"], early)  # a still robot's input changes with the clock


def test_grouped_embedding_matches_per_row_encoding(encoder):
    planner = make_planner(encoder, 10)
    td = batch(4)
    maps = td["map", "mask"]
    idx = torch.arange(4).repeat_interleave(3)        # 4 maps x 3 starts, map-major
    x0 = torch.rand(12, 2) - 0.5
    with torch.no_grad():
        emb = planner.encode_maps(maps)
        grouped = planner.sample(maps[idx], td["map", "extent"][idx], x0, embedding=emb, deterministic=True)
        planner.same_map = False
        per_row = planner.sample(maps[idx], td["map", "extent"][idx], x0, deterministic=True)
        via_td = planner(TensorDict({("map", "mask"): maps[idx], ("map", "extent"): td["map", "extent"][idx],
                                     ("map", "embedding"): emb[idx], "x0": x0}, [12]))
    torch.testing.assert_close(grouped["plan_loc"], per_row["plan_loc"], rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(via_td["plan_loc"], per_row["plan_loc"], rtol=1e-5, atol=1e-5)
    with pytest.raises(ValueError, match="does not divide"):
        planner.sample(maps[idx], td["map", "extent"][idx], x0, embedding=torch.cat([emb, emb[:1]]))


def test_refinement_probe_reads_the_maps_clearance_and_its_slope():
    from dscrl.maps import SignedDistanceField

    planner = PlanningPolicy(horizon=4, encoder=MapEncoder.pretrained(on_missing="error"), d_model=32, nhead=4)
    mask = torch.zeros(1, 224, 224, dtype=torch.bool)
    mask[0, 80:144, 80:144] = True                       # a 0.7 m square in the middle of the map
    emb = planner.encode_maps(mask)
    points = torch.tensor([[[0.0, 0.0], [0.9, 0.9], [-0.9, -0.9], [0.0, 0.55]]])
    lo, hi = EXTENT[None, :2], EXTENT[None, 2:]
    sdf = planner._map_sdf(mask, EXTENT[None], None, 1)  # from the mask by a distance transform
    exact = SignedDistanceField(mask, EXTENT)(points)[0]
    probe = planner._probe(emb, _field_and_slope(sdf, 1, lo, hi), points, lo, hi)
    p = planner.hparams["probe_channels"]
    torch.testing.assert_close(probe[0, :, p], (exact / 0.2).clamp(-2, 2), atol=0.03, rtol=0)
    # above the square (y = 0.55 m, 0.2 m clear of its top edge) clearance grows upwards: slope ~ (0, 1)
    torch.testing.assert_close(probe[0, 3, p + 1:], torch.tensor([0.0, 1.0]), atol=0.05, rtol=0)
    # a given ("map", "sdf") is what the probe reads
    torch.testing.assert_close(planner._map_sdf(mask, EXTENT[None], sdf * 2, 1), sdf * 2)


def _square_map():
    mask = torch.zeros(1, 224, 224, dtype=torch.bool)
    mask[0, 80:144, 80:144] = True                       # a 0.7 m square in the middle of the map
    return mask


def test_min_clearance_moves_subgoals_out_of_the_obstacle_band_and_keeps_the_step_bound():
    from dscrl.maps import SignedDistanceField

    torch.manual_seed(0)
    mask = _square_map().expand(64, -1, -1)
    extent = EXTENT[None].expand(64, 4)
    # starts left of the square (its top edge at y = 0.345 m): rows that graze it or pass within 0.12 m
    x0 = torch.stack([torch.full((64,), -0.9), torch.linspace(0.3, 0.6, 64)], dim=-1)
    kwargs = dict(horizon=12, encoder=MapEncoder(resolution=64, token_grid=4), d_model=16, nhead=2)
    free, clear = PlanningPolicy(**kwargs), PlanningPolicy(**kwargs, min_clearance=0.12)
    clear.load_state_dict(free.state_dict())
    with torch.no_grad():  # plans straight along x: deviations of delta_g * tanh(0.6) = 0.107 m
        for planner in (free, clear):
            planner.head.bias.view(-1, 4)[:, 0] = 0.6
            planner.head.bias.view(-1, 4)[:, 1] = 0.0
    exact = SignedDistanceField(mask[0], EXTENT)
    plan_free, plan_clear = free.plan(mask, extent, x0), clear.plan(mask, extent, x0)
    sdf_free = exact(plan_free[:, 1:].reshape(1, -1, 2)).view(64, -1)
    sdf_clear = exact(plan_clear[:, 1:].reshape(1, -1, 2)).view(64, -1)
    assert (sdf_free < 0).any() and (sdf_free < 0.12).float().mean() > 0.1  # the straight plans graze the square
    assert float(sdf_clear.min()) > 0.105                 # every subgoal keeps ~0.12 m (a corner: a bit less)
    torch.testing.assert_close(plan_clear[:, 0], x0)
    assert float((plan_clear[:, 1:] - plan_clear[:, :-1]).abs().max()) <= clear.delta_g + 1e-5
    # subgoals already clear stay where they were
    far = sdf_free > 0.2
    torch.testing.assert_close(plan_clear[:, 1:][far], plan_free[:, 1:][far], atol=2e-3, rtol=0)


def test_clear_segments_keeps_the_inside_of_a_segment_off_a_corner():
    from dscrl.maps import SignedDistanceField

    mask = _square_map()                                  # the square spans +-0.343 m
    x0 = torch.tensor([[-0.4, 1.1]])
    kwargs = dict(horizon=3, delta_g=0.4, encoder=MapEncoder(resolution=64, token_grid=4), d_model=16, nhead=2)
    subgoals_only = PlanningPolicy(**kwargs, min_clearance=0.12)
    segments = PlanningPolicy(**kwargs, min_clearance=0.12, clear_segments=3)
    segments.load_state_dict(subgoals_only.state_dict())
    with torch.no_grad():  # steps of (0.3, -0.3): subgoals at (0.2, 0.5) and (0.5, 0.2) jump the corner
        for planner in (subgoals_only, segments):
            planner.head.bias.view(-1, 4)[:, 0] = math.atanh(0.75)
            planner.head.bias.view(-1, 4)[:, 1] = -math.atanh(0.75)
            planner.head.weight.zero_()
            if planner.refine:
                planner.refine_head.weight.zero_()
                planner.refine_head.bias.zero_()
    exact = SignedDistanceField(mask[0], EXTENT)

    def along(plan):  # exact SDF at 21 points of every segment
        t = torch.linspace(0, 1, 21).view(1, -1, 1)
        points = plan[0, :-1].unsqueeze(1) + t * (plan[0, 1:] - plan[0, :-1]).unsqueeze(1)
        return exact(points.reshape(-1, 2))

    plain, cleared = subgoals_only.plan(mask, EXTENT[None], x0), segments.plan(mask, EXTENT[None], x0)
    assert float(exact(plain[0, 1:]).min()) > 0.12 and float(along(plain).min()) < 0.03  # clear subgoals, a clipped corner
    assert float(along(cleared).min()) > 0.09           # K = 3 inside points: the segment keeps off the corner
    torch.testing.assert_close(cleared[:, 0], x0)
    assert float((cleared[:, 1:] - cleared[:, :-1]).abs().max()) <= 0.4 + 1e-5
    with pytest.raises(ValueError, match="clear_segments"):
        PlanningPolicy(**kwargs, clear_segments=-1)


def test_preferred_clearance_widens_the_margin_where_the_map_allows_and_falls_back_where_not():
    from dscrl.maps import SignedDistanceField

    kwargs = dict(horizon=12, encoder=MapEncoder(resolution=64, token_grid=4), d_model=16, nhead=2,
                  min_clearance=0.12, clear_segments=1)
    narrow, wide = PlanningPolicy(**kwargs), PlanningPolicy(**kwargs, preferred_clearance=0.2)
    wide.load_state_dict(narrow.state_dict())
    assert wide.clearance_levels == pytest.approx([0.2, 0.18, 0.16, 0.14, 0.12])
    assert narrow.clearance_levels == [0.12]
    with torch.no_grad():  # plans straight along x
        for planner in (narrow, wide):
            planner.head.bias.view(-1, 4)[:, 0] = 0.6
            planner.head.bias.view(-1, 4)[:, 1] = 0.0
    # an open side of the square: the wide margin holds; a 0.3 m gap between two blocks: it cannot
    square = _square_map()
    gap = torch.zeros(1, 224, 224, dtype=torch.bool)
    gap[0, :98, 90:134] = True                            # blocks above and below y = 0, 0.3 m apart
    gap[0, 126:, 90:134] = True
    mask = torch.cat([square.expand(8, -1, -1), gap.expand(8, -1, -1)])
    x0 = torch.stack([torch.full((16,), -0.9), torch.cat([torch.linspace(0.40, 0.5, 8), torch.linspace(-0.03, 0.03, 8)])], -1)
    extent = EXTENT[None].expand(16, 4)
    fields = [SignedDistanceField(m, EXTENT) for m in (square[0], gap[0])]

    def clearance(plan):
        return torch.stack([fields[row // 8](plan[row, 1:]).min() for row in range(16)])

    c_narrow, c_wide = clearance(narrow.plan(mask, extent, x0)), clearance(wide.plan(mask, extent, x0))
    assert float(c_narrow[:8].max()) < 0.17 and float(c_wide[:8].min()) > 0.18   # open side: 0.2 m kept
    assert float(c_wide[8:].min()) > 0.105                                       # the gap: 0.12 m still kept
    with pytest.raises(ValueError, match="preferred_clearance"):
        PlanningPolicy(**{**kwargs, "min_clearance": None}, preferred_clearance=0.2)
    with pytest.raises(ValueError, match="preferred_clearance"):
        PlanningPolicy(**kwargs, preferred_clearance=0.1)


def test_min_clearance_passes_gradients_and_rejects_bad_values():
    kwargs = dict(horizon=6, encoder=MapEncoder(resolution=64, token_grid=4), d_model=16, nhead=2)
    planner = PlanningPolicy(**kwargs, min_clearance=0.12)
    mask = _square_map()
    x0 = torch.tensor([[-0.6, 0.0]])
    out = planner.sample(mask, EXTENT[None], x0, deterministic=True)   # the projected plan
    out["plan"].sum().backward()
    assert planner.head.weight.grad is not None and planner.head.weight.grad.abs().sum() > 0
    # sampled plans and their log-probabilities use the unprojected distribution
    torch.manual_seed(3)
    sampled = planner.sample(mask, EXTENT[None], x0)
    unprojected = PlanningPolicy(**kwargs)
    unprojected.load_state_dict(planner.state_dict())
    torch.manual_seed(3)
    torch.testing.assert_close(unprojected.sample(mask, EXTENT[None], x0)["plan"], sampled["plan"])
    with pytest.raises(ValueError, match="min_clearance"):
        PlanningPolicy(**kwargs, min_clearance=-0.1)
    with pytest.raises(ValueError, match="clearance_iterations"):
        PlanningPolicy(**kwargs, min_clearance=0.1, clearance_iterations=0)


def test_an_empty_batch_gives_empty_plans():
    # a collector's reset may plan for no robot at all
    planner = PlanningPolicy(horizon=6, encoder=MapEncoder(resolution=64, token_grid=4), d_model=16, nhead=2)
    td = TensorDict({("map", "mask"): torch.zeros(0, 64, 64, dtype=torch.bool),
                     ("map", "extent"): torch.zeros(0, 4), "x0": torch.zeros(0, 2)}, [0])
    assert planner(td)["plan"].shape == (0, 7, 2)


def test_project_samples_follows_the_projected_sample_and_keeps_the_samples_log_prob():
    from dscrl.maps import SignedDistanceField

    torch.manual_seed(0)
    mask = _square_map().expand(64, -1, -1)
    extent = EXTENT[None].expand(64, 4)
    x0 = torch.stack([torch.full((64,), -0.9), torch.linspace(0.3, 0.6, 64)], dim=-1)
    kwargs = dict(horizon=12, encoder=MapEncoder(resolution=64, token_grid=4), d_model=16, nhead=2,
                  min_clearance=0.12, init_scale=0.05)
    plain, projected = PlanningPolicy(**kwargs), PlanningPolicy(**kwargs, project_samples=True)
    projected.load_state_dict(plain.state_dict())
    with torch.no_grad():  # plans straight along x, through the square's band
        for planner in (plain, projected):
            planner.head.bias.view(-1, 4)[:, 0] = 0.6
            planner.head.bias.view(-1, 4)[:, 1] = 0.0
    exact = SignedDistanceField(mask[0], EXTENT)
    td = TensorDict({("map", "mask"): mask, ("map", "extent"): extent, "x0": x0}, [64])
    with torch.no_grad(), set_exploration_type(ExplorationType.RANDOM):
        torch.manual_seed(3)
        out_plain = plain(td.clone())
        torch.manual_seed(3)
        out = projected(td.clone())
    clearance = lambda plan: exact(plan[:, 1:].reshape(1, -1, 2)).view(64, -1)
    assert float(clearance(out_plain["plan"]).min()) < 0              # samples as drawn hit the square
    followed = clearance(out["plan"])                                  # followed as deployed: clear,
    assert float(followed.min()) > 0.05 and float((followed < 0.105).float().mean()) < 0.02  # a few corners short
    # the sample itself, and its log-prob, are the unprojected draw's
    torch.testing.assert_close(out["plan_pretanh"], out_plain["plan_pretanh"])
    torch.testing.assert_close(out["plan_log_prob"], out_plain["plan_log_prob"])
    torch.testing.assert_close(out["plan_pretanh"], out["plan_loc"] + out["plan_scale"] * out["plan_noise"])
    assert not torch.allclose(out["plan"], projected.plan_from_pretanh(x0, out["plan_pretanh"]))
    torch.testing.assert_close(out["plan"][:, 0], x0)
    assert float((out["plan"][:, 1:] - out["plan"][:, :-1]).abs().max()) <= projected.delta_g + 1e-5
    # evaluate() reads the stored sample, not the followed plan: the log-prob a loss sees is the sample's
    again = projected.evaluate(out)
    torch.testing.assert_close(again["plan_log_prob"], out["plan_log_prob"], rtol=1e-4, atol=1e-3)
    # deterministic plans are unchanged by the option
    torch.testing.assert_close(projected.plan(mask, extent, x0), plain.plan(mask, extent, x0))


def test_exploration_scale_fixes_the_spread_of_samples_and_is_validated(encoder):
    td = batch(4)
    planner = make_planner(encoder, exploration_scale=0.05)
    with torch.no_grad(), set_exploration_type(ExplorationType.RANDOM):
        out = planner(td.clone())
    torch.testing.assert_close(out["plan_scale"], torch.full_like(out["plan_loc"], 0.05))
    torch.testing.assert_close(out["plan_log_prob"], tanh_deviation_log_prob(
        out["plan_pretanh"], out["plan_loc"], out["plan_scale"], planner.delta_g))
    planner.exploration_scale = None   # back to the learnt scale
    with torch.no_grad(), set_exploration_type(ExplorationType.RANDOM):
        assert not torch.allclose(planner(td.clone())["plan_scale"], torch.full((4, 12, 2), 0.05))
    for bad in (0.0, -1.0, float("nan")):
        with pytest.raises(ValueError, match="exploration_scale"):
            make_planner(encoder, exploration_scale=bad)
    with pytest.raises(ValueError, match="project_samples needs min_clearance"):
        make_planner(encoder, project_samples=True)


def end_closeness(goal):
    """A hypothesis_score: minus the distance of a plan's last subgoal to ``goal``."""
    return lambda plan, field: -(plan[:, -1] - goal).norm(dim=-1)


@pytest.mark.parametrize("split, refine", [("queries", True), ("heads", True), ("heads", False)])
def test_hypotheses_propose_k_plans_and_the_policy_keeps_the_best_scored(encoder, split, refine):
    goal = torch.tensor([0.8, -0.4])
    planner = make_planner(encoder, 8, hypotheses=3, hypothesis_score=end_closeness(goal), init_scale=0.3,
                           hypothesis_split=split, refine=refine)
    with torch.no_grad():  # let the hypotheses' plans differ visibly
        planner.head.weight.normal_(0, 0.5)
        if refine:
            planner.refine_head.weight.normal_(0, 0.5)
    td = batch(5)
    loc, scale = planner.hypothesis_params(td["map", "mask"], td["map", "extent"], td["x0"])
    assert loc.shape == scale.shape == (5, 3, 8, 2)
    plans = planner.plan_from_pretanh(td["x0"].repeat_interleave(3, 0), loc.flatten(0, 1)).view(5, 3, 9, 2)
    assert (plans[:, 0] - plans[:, 1]).abs().amax() > 1e-2  # the hypotheses are different plans
    closeness = -(plans[:, :, -1] - goal).norm(dim=-1)      # [5, 3]
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        out = planner(td.clone())
    kept = -(out["plan"][:, -1] - goal).norm(dim=-1)
    torch.testing.assert_close(kept, closeness.amax(dim=1))
    assert torch.equal(out["plan"][:, 0], td["x0"])
    assert (out["plan"].diff(dim=1).abs() <= planner.delta_g + 1e-6).all()
    # a sample is drawn around the kept hypothesis, and its log-prob is that Normal's
    sampled = planner(td.clone())
    best = closeness.argmax(dim=1)
    torch.testing.assert_close(sampled["plan_loc"], loc[torch.arange(5), best])
    torch.testing.assert_close(sampled["plan_log_prob"], tanh_deviation_log_prob(
        sampled["plan_pretanh"], loc[torch.arange(5), best], scale[torch.arange(5), best], planner.delta_g))


@pytest.mark.parametrize("split", ["queries", "heads"])
def test_hypotheses_on_several_maps_match_one_map_at_a_time_and_survive_a_round_trip(encoder, tmp_path, split):
    goal = torch.tensor([-0.5, 0.5])
    planner = make_planner(encoder, 6, hypotheses=4, hypothesis_score=end_closeness(goal), hypothesis_split=split,
                           min_clearance=0.12)
    with torch.no_grad():
        planner.head.weight.normal_(0, 0.5)
        planner.refine_head.weight.normal_(0, 0.5)
    td = batch(4)
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        # several maps project one hypothesis at a time, one map all K plans at once: the same plans
        together = planner(td.clone())["plan"]
        alone = torch.cat([planner(td[i:i + 1].clone())["plan"] for i in range(4)])
        torch.testing.assert_close(together, alone, rtol=1e-5, atol=1e-5)
        assert planner.hypothesis_params(td["map", "mask"], td["map", "extent"], td["x0"], project=True)[0].ne(
            planner.hypothesis_params(td["map", "mask"], td["map", "extent"], td["x0"])[0]).any()  # it projected
        torch.save(planner.state_dict(), tmp_path / "planner.pt")
        other = make_planner(encoder, 6, hypotheses=4, hypothesis_score=end_closeness(goal), hypothesis_split=split,
                             min_clearance=0.12)
        other.load_state_dict(torch.load(tmp_path / "planner.pt", weights_only=True))
        torch.testing.assert_close(other(td.clone())["plan"], together, rtol=0, atol=0)
    assert planner.hparams["hypotheses"] == 4


def test_hypotheses_need_a_score_and_a_valid_count(encoder):
    with pytest.raises(ValueError, match="hypotheses must be an integer >= 1"):
        make_planner(encoder, 6, hypotheses=0)
    with pytest.raises(ValueError, match='hypothesis_split must be "queries" or "heads"'):
        make_planner(encoder, 6, hypotheses=2, hypothesis_split="layers")
    with pytest.raises(TypeError, match="hypothesis_score must be callable"):
        make_planner(encoder, 6, hypotheses=2, hypothesis_score="phi")
    planner = make_planner(encoder, 6, hypotheses=2)
    with pytest.raises(ValueError, match="needs hypothesis_score"):
        planner(batch(2))
    bad = make_planner(encoder, 6, hypotheses=2, hypothesis_score=lambda plan, field: plan[:1, 0, 0])
    with pytest.raises(ValueError, match="one score per plan"):
        bad(batch(2))


def test_projected_hypotheses_keep_a_plan_that_scores_above_zero_whenever_one_does(encoder):
    """Deterministic plans with min_clearance: the hypotheses are projected best-ranked first and a row
    stops at the first projected plan scoring > 0, so the kept plan scores > 0 exactly where one of the
    K projected plans does, and elsewhere it is the best of them."""
    from dscrl.maps import SignedDistanceField

    def clearance_score(plan, field):  # the least clearance of the subgoals beyond 15 cm
        return field(plan[:, 1:]).amin(dim=-1) - 0.15

    planner = make_planner(encoder, 10, hypotheses=3, hypothesis_score=clearance_score, min_clearance=0.12,
                           hypothesis_split="heads")
    with torch.no_grad():
        planner.head.weight.normal_(0, 0.5)
        planner.refine_head.weight.normal_(0, 1.0)
    td = batch(12, seed=3)
    mask, extent, x0 = td["map", "mask"], td["map", "extent"], td["x0"]
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        kept = planner(td.clone())["plan"]
    every = planner.hypothesis_params(mask, extent, x0, project=True)[0]                       # [12, 3, T, 2]
    sdf = planner._map_sdf(mask, extent, None, 12)
    scored = clearance_score(planner.plan_from_pretanh(x0.repeat_interleave(3, 0), every.flatten(0, 1)),
                             SignedDistanceField.from_field(sdf.repeat_interleave(3, 0), extent.repeat_interleave(3, 0)))
    scored = scored.view(12, 3)
    kept_score = clearance_score(kept, SignedDistanceField.from_field(sdf, extent))
    some = (scored > 0).any(dim=1)
    assert some.any() and (~some).any()          # the case where a plan is found, and the one where none is
    assert torch.equal(kept_score > 0, some)
    torch.testing.assert_close(kept_score[~some], scored[~some].amax(dim=1))


def test_compiled_decoder_matches_the_eager_one_and_sees_weight_changes(encoder):
    """compile_decoder(): plans under no_grad come from the torch.compile'd decoder, equal to the
    eager ones to float rounding; a batch above max_batch and anything with grad (evaluate,
    training) run the eager decoder; a weight change after compiling reaches the next plan."""
    planner = make_planner(encoder, 8)
    with torch.no_grad():
        planner.head.weight.normal_(0, 0.3)
        planner.refine_head.weight.normal_(0, 0.3)
    td = batch(3)
    mask, extent, x0 = td["map", "mask"], td["map", "extent"], td["x0"]
    eager = planner.plan(mask, extent, x0)
    planner.compile_decoder(max_batch=2)
    torch.testing.assert_close(planner.plan(mask, extent, x0), eager, atol=0, rtol=0)
    assert planner._compiled is None                # 3 rows > max_batch: the eager decoder ran
    with pytest.raises(ValueError, match="max_batch"):
        planner.compile_decoder(max_batch=0)
    planner.compile_decoder()
    compiled = planner.plan(mask, extent, x0)
    assert planner._compiled is not None            # the compiled decoder ran
    torch.testing.assert_close(compiled, eager, atol=1e-5, rtol=1e-5)
    with torch.no_grad():
        planner.refine_head.bias.add_(0.5)
    moved = planner.plan(mask, extent, x0)
    assert (moved - compiled).abs().max() > 1e-2
    options, planner._compile_options = planner._compile_options, None
    torch.testing.assert_close(moved, planner.plan(mask, extent, x0), atol=1e-5, rtol=1e-5)
    planner._compile_options = options
    out = planner.evaluate(planner(td.clone()))
    out["plan"].sum().backward()
    assert planner.refine_head.weight.grad.abs().sum() > 0


def test_a_projected_hypothesis_the_projection_leaves_unmoved_is_not_scored_again(encoder):
    """choose_hypothesis scores the K plans once to rank them; a best-ranked plan that is already
    clear comes out of the projection unchanged and keeps its score (one score call, not two)."""
    calls = []

    def counting_score(plan, field):
        calls.append(plan.shape[0])
        return field(plan[:, 1:]).amin(dim=-1)

    planner = make_planner(encoder, 6, hypotheses=2, hypothesis_score=counting_score, min_clearance=0.01,
                           hypothesis_split="heads", refine=False)
    td = TensorDict({("map", "mask"): torch.zeros(2, 224, 224, dtype=torch.bool),
                     ("map", "extent"): EXTENT.expand(2, 4).clone(), "x0": torch.zeros(2, 2)}, [2])
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        plan = planner(td)["plan"]                    # stays put in the middle of an empty map: clear
    assert calls == [4]
    torch.testing.assert_close(plan, torch.zeros_like(plan))



@pytest.mark.parametrize("side", [224, 100])
def test_the_folded_stem_is_the_two_channel_convolution(side):
    """MapEncoder._stem runs the stem as a product of patches with the ones channel in its bias:
    the same values and gradients as the convolution of [mask, ones] it replaces."""
    import torch.nn.functional as F

    torch.manual_seed(0)
    enc = MapEncoder().unfreeze()
    mask = torch.rand(3, side, side) > 0.7
    x = mask.float().unsqueeze(1)
    if side != enc.resolution:
        x = F.interpolate(x, size=(enc.resolution, enc.resolution), mode="area")
    stem = enc.features[0]
    reference = stem(torch.cat([x, torch.ones_like(x)], dim=1))
    folded = enc._stem(mask)
    assert folded.shape == reference.shape == (3, 16, 56, 56)
    torch.testing.assert_close(folded, reference, atol=2e-6, rtol=1e-5)
    (grad_ref,) = torch.autograd.grad(reference.square().sum(), stem.weight)
    (grad_folded,) = torch.autograd.grad(folded.square().sum(), stem.weight)
    torch.testing.assert_close(grad_folded, grad_ref, atol=1e-3, rtol=1e-4)
    # a float mask that is an expanded view (no copy of its own) reads the same
    shared = mask[:1].float().expand(3, -1, -1)
    torch.testing.assert_close(enc._stem(shared), enc._stem(mask[:1]).expand(3, -1, -1, -1))


@pytest.mark.parametrize("shape", [{}, {"num_layers": 1, "hypotheses": 4, "hypothesis_split": "heads"},
                                   {"hypotheses": 3, "hypothesis_split": "queries", "d_model": 32, "dim_feedforward": 40},
                                   {"max_queries": 6, "num_layers": 3}, {"refine": False, "num_layers": 1},
                                   {"refine_passes": 3, "num_layers": 1}, {"refine_local": True, "num_layers": 1}])
def test_the_architecture_read_from_weights_rebuilds_a_planner_they_load_into(encoder, shape):
    saved = PlanningPolicy(horizon=20, encoder=encoder, **shape).state_dict()
    read = PlanningPolicy.architecture(saved)
    for key in ("num_layers", "d_model", "hypotheses", "refine", "refine_passes", "refine_local"):
        if key in shape:
            assert read[key] == shape[key]
    rebuilt = PlanningPolicy(horizon=20, encoder=encoder, **read)
    rebuilt.load_state_dict(saved)  # strict: every key and shape matches
    assert rebuilt.num_queries == PlanningPolicy(horizon=20, encoder=encoder, **shape).num_queries


def test_each_refinement_pass_probes_the_plan_the_last_one_left(encoder):
    torch.manual_seed(0)
    one = PlanningPolicy(horizon=12, encoder=encoder, num_layers=1)
    for p in one.refine_head.parameters():  # a trained refinement: not the identity of its init
        torch.nn.init.normal_(p, std=0.3)
    three = PlanningPolicy(horizon=12, encoder=encoder, num_layers=1, refine_passes=3)
    three.load_state_dict({**one.state_dict(), "refine_passes_count": torch.tensor(3)})
    mask = torch.zeros(2, 224, 224, dtype=torch.bool)
    mask[:, 90:130, 120:160] = True
    extent, x0 = torch.tensor([[-1.5, -1.5, 1.5, 1.5]]).expand(2, 4), torch.tensor([[-1.0, 0.0], [0.5, -1.0]])
    loc_one, _ = one.distribution_params(mask, extent, x0)
    loc_three, _ = three.distribution_params(mask, extent, x0)
    assert not torch.allclose(loc_one, loc_three, atol=1e-4)
    # the same weights, three passes: one pass's output, refined twice more from where it stands
    assert torch.isfinite(loc_three).all() and loc_three.shape == (2, 12, 2)
    with pytest.raises(ValueError, match="refine_passes"):
        PlanningPolicy(horizon=12, encoder=encoder, refine=False, refine_passes=2)
    with pytest.raises(ValueError, match="refine_passes"):
        PlanningPolicy(horizon=12, encoder=encoder, refine_passes=0)


def test_a_local_refinement_moves_one_subgoal_and_leaves_the_later_ones(encoder):
    torch.manual_seed(0)
    # one query decodes all 12 steps, so its head's bias holds one correction per step
    planner = PlanningPolicy(horizon=12, encoder=encoder, num_layers=1, refine_local=True, max_queries=1)
    mask = torch.zeros(1, 224, 224, dtype=torch.bool)
    extent, x0 = torch.tensor([[-1.5, -1.5, 1.5, 1.5]]), torch.tensor([[-1.0, 0.0]])
    before = planner.plan(mask, extent, x0)
    # a correction of 0.01 on subgoal 5's x, through the head's bias (the first pass stays put)
    with torch.no_grad():
        planner.refine_head.bias.view(12, 4)[5, 0] = 0.01
    after = planner.plan(mask, extent, x0)
    moved = (after - before).abs().amax(dim=-1)[0]         # [T + 1]
    assert moved[6] > 1e-3                                  # g_6 (after deviation 5) moved ...
    assert moved[7:].max() < 0.05 * moved[6]                # ... and the later subgoals did not follow
    assert moved[:6].max() == 0
    with pytest.raises(ValueError, match="refine_local"):
        PlanningPolicy(horizon=12, encoder=encoder, refine=False, refine_local=True)


@pytest.mark.parametrize("side", [224, 30])  # whole int64 words of cells, and not
def test_one_map_detection_sees_a_single_cell_that_differs(side):
    mask = (torch.rand(1, side, side) > 0.8).expand(6, -1, -1).contiguous()
    extent = torch.tensor([[-1.0, -1.0, 1.0, 1.0]]).expand(6, 4)
    assert PlanningPolicy._is_one_map(mask, extent)
    for row in (1, 5):
        changed = mask.clone()
        changed[row, side - 1, side - 2] ^= True
        assert not PlanningPolicy._is_one_map(changed, extent)
