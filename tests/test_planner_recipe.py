"""examples/train_planner_stl.py end to end on a tiny budget: outputs, the weight average, resume."""

import importlib.util
import json
import sys
from pathlib import Path

import pytest
import torch

RECIPE = Path(__file__).resolve().parents[1] / "examples" / "train_planner_stl.py"


def _recipe():
    spec = importlib.util.spec_from_file_location("train_planner_stl", RECIPE)
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # dataclasses look their module up there
    spec.loader.exec_module(module)
    return module


def test_planner_recipe_trains_evaluates_and_resumes(tmp_path):
    recipe = _recipe()
    cfg = recipe.Config(task="cover", train_maps=8, val_maps=4, test_maps=6, maps_per_batch=4, starts_per_map=2,
                        max_steps=4, eval_every=2, threads=1, hard_fraction=0.5, out_dir=str(tmp_path / "run"),
                        pool_cache=str(tmp_path / "pools"))
    result = recipe.main(cfg)
    out = Path(cfg.out_dir)
    for name in ("checkpoint.pt", "planner_best.pt", "plans.png", "learning_curve.png", "result.json"):
        assert (out / name).exists(), name
    assert result["steps"] == 4 and result["test_maps"] == 6
    assert 0.0 <= result["test_satisfaction"] <= 1.0
    # the failure split adds up: a failed plan misses an obstacle's band or (only) the regions
    failed = 1.0 - result["test_satisfaction"]
    assert abs(result["test_fail_obstacle"] + result["test_fail_regions_only"] - failed) < 1e-6
    checkpoint = torch.load(out / "checkpoint.pt", weights_only=False)
    assert "ema" in checkpoint and checkpoint["step"] == 4
    # the replay's record: the last sound phi of every (map, bank start) drawn, inf for the others
    seen = torch.isfinite(checkpoint["last_rho"])
    assert checkpoint["last_rho"].shape == (8, 64) and 0 < int(seen.sum()) <= 4 * 4 * 2
    # the kept weights are the average, not the last step's
    best = torch.load(out / "planner_best.pt", weights_only=True)
    name = next(k for k in best if k.startswith("head."))
    assert not torch.equal(best[name], checkpoint["planner"][name])
    # an interrupted run resumes from its checkpoint and goes on to the new step budget
    cfg.max_steps, cfg.test_candidates = 6, 4
    resumed = recipe.main(cfg)
    assert resumed["steps"] == 6
    # the best of 4 plans by exact phi, reported beside (never instead of) the deterministic plan's
    assert resumed["test_satisfaction_best_of_4"] >= resumed["test_satisfaction"]
    # ... and the plans refined on phi (the default 200 steps), which never satisfy phi less often
    assert resumed["test_satisfaction_refined"] >= resumed["test_satisfaction"] and resumed["test_refined_s"] >= 0
    assert json.loads((out / "result.json").read_text())["steps"] == 6


def test_planner_recipe_starts_from_given_weights_and_trains_on_grown_obstacles(tmp_path):
    recipe = _recipe()
    small = dict(task="sequence", train_maps=6, val_maps=4, test_maps=4, maps_per_batch=3, starts_per_map=2,
                 eval_every=2, threads=1, test_refine_steps=0, pool_cache=str(tmp_path / "pools"))
    first = recipe.Config(max_steps=2, out_dir=str(tmp_path / "first"), **small)
    recipe.main(first)
    weights = tmp_path / "first" / "planner_best.pt"
    # no steps: the loaded weights are the ones tested, so the test figure is the first run's
    again = recipe.Config(max_steps=0, init_from=str(weights), out_dir=str(tmp_path / "again"), **small)
    assert recipe.main(again)["test_satisfaction"] == json.loads(
        (tmp_path / "first" / "result.json").read_text())["test_satisfaction"]
    grown = recipe.Config(max_steps=2, init_from=str(weights), avoid_inflation=0.05, out_dir=str(tmp_path / "grown"),
                          **small)
    result = recipe.main(grown)
    # phi with every obstacle grown by 5 cm is harder than the real map's: never satisfied more often
    assert result["avoid_inflation"] == 0.05
    assert result["test_satisfaction_inflated"] <= result["test_satisfaction"]
    bad = recipe.Config(max_steps=1, avoid_inflation=-0.01, out_dir=str(tmp_path / "bad"), **small)
    with pytest.raises(ValueError, match="--avoid-inflation must be >= 0"):
        recipe.main(bad)


@pytest.mark.parametrize("split", ["queries", "heads"])
def test_planner_recipe_trains_several_hypotheses_and_keeps_the_one_with_the_best_phi(tmp_path, split):
    recipe = _recipe()
    cfg = recipe.Config(task="branch", train_maps=6, val_maps=4, test_maps=5, maps_per_batch=3, starts_per_map=2,
                        max_steps=2, eval_every=2, threads=1, test_refine_steps=0, hypotheses=3,
                        hypothesis_split=split, out_dir=str(tmp_path / "run"), pool_cache=str(tmp_path / "pools"))
    result = recipe.main(cfg)
    assert result["hypotheses"] == 3 and result["steps"] == 2
    # the kept plan satisfies phi wherever one of the hypotheses does, and no more often
    assert result["test_satisfaction"] == pytest.approx(result["test_satisfaction_any_hypothesis"])
    assert result["test_satisfaction"] >= max(result["test_satisfaction_per_hypothesis"]) - 1e-6
    assert sum(result["test_kept_share_per_hypothesis"]) == pytest.approx(1.0)
    assert (Path(cfg.out_dir) / "hypotheses.png").exists()
    best = torch.load(Path(cfg.out_dir) / "planner_best.pt", weights_only=True)
    if split == "queries":  # K rows of query offsets; "heads": a refinement head three times as wide
        assert best["hypothesis_queries"].shape[1] == 3
    else:
        assert "hypothesis_queries" not in best and best["refine_head.weight"].shape[0] == 3 * best["head.weight"].shape[0]
