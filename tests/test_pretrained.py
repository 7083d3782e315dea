"""Shipped pairs: quantised codes, pair files, `dscrl publish` and `dscrl eval --pretrained`."""

import json
import lzma
import pickle

import pytest
import torch

from dscrl.checkpoint import CheckpointError
from dscrl.pretrained import (PRETRAINED_DIR, SIZE_LIMIT_BYTES, available, decode_states, encode_states, load_pair,
                              publish, read_index, shipped_bytes, unpack_pair)


def test_codes_round_trip_within_half_a_step_per_row_and_tuned_weights_share_the_scale():
    generator = torch.Generator().manual_seed(0)
    base = {"w": torch.randn(64, 32, generator=generator), "b": torch.randn(64, generator=generator),
            "steps": torch.tensor(3)}
    tuned = {"w": base["w"] + 0.01 * torch.randn(64, 32, generator=generator), "b": base["b"] + 1.0,
             "steps": torch.tensor(4), "new": torch.randn(16, 32, generator=generator)}
    codes, tuned_codes = encode_states(base, tuned)
    assert codes["w"]["q"].dtype == torch.int8 and "dq" in tuned_codes["w"]
    decoded, decoded_tuned = decode_states(codes, tuned_codes)
    for original, back, code in ((base["w"], decoded["w"], codes["w"]), (tuned["w"], decoded_tuned["w"], codes["w"]),
                                 (tuned["new"], decoded_tuned["new"], tuned_codes["new"])):
        step = code["scale"][:, None]
        assert ((original - back).abs() <= step / 2 + 1e-7).all()
    assert torch.equal(decoded["b"], base["b"]) and torch.equal(decoded_tuned["b"], tuned["b"])  # vectors exact
    assert int(decoded_tuned["steps"]) == 4
    # fine-tuned codes are mostly small differences: they compress far better than fresh codes
    small = (tuned_codes["w"]["dq"].abs() <= 2).float().mean()
    assert small > 0.9


def test_a_pair_file_that_is_not_one_is_named(monkeypatch):
    with pytest.raises(CheckpointError, match="not an LZMA"):
        unpack_pair(b"not a pair", "x/y")

    class Payload:
        def __reduce__(self):
            return (print, ("ran",))

    with pytest.raises(CheckpointError, match="could run code"):
        unpack_pair(lzma.compress(pickle.dumps(Payload())), "x/y")
    with pytest.raises(CheckpointError, match="no pretrained pair 'nope/loop'"):
        load_pair("nope/loop")
    monkeypatch.setattr("dscrl.pretrained.MAX_UNPACKED_BYTES", 1000)
    with pytest.raises(CheckpointError, match="unpacks to more than"):  # a decompression bomb stops at the cap
        unpack_pair(lzma.compress(bytes(1001)), "x/y")


def test_publish_a_tiny_run_and_evaluate_it_shipped(tmp_path, capsys):
    from dscrl.cli import _eval, _publish
    from dscrl.recipes.colearn import main, parse_config

    tiny = ("--task sequence --horizon 8 --num-maps 4 --eval-maps 4 --eval-episodes 4 --num-envs 4 "
            "--resolution 64 --frames-per-batch 128 --minibatch-size 64 --ppo-epochs 1 --control-batches 1 "
            "--planner-updates 1 --planner-batch 2 --subgoal-budget 5 --planner-pretrain-steps 2 "
            "--planner-pretrain-batch 4 --control-pretrain-frames 128 --plot-episodes 0 --iterations 1").split()
    run = tmp_path / "run"
    main(parse_config(tiny + ["--mode", "two-stage", "--out-dir", str(run)]))
    shipped = tmp_path / "shipped"
    with pytest.raises(CheckpointError, match="does not match"):
        _publish([str(run), "--name", "turtlebot3/loop", "--no-check"])
    entry = publish(run, "turtlebot3/sequence", directory=shipped, episodes=6, seed=123)
    assert (shipped / entry["file"]).stat().st_size == entry["bytes"] < SIZE_LIMIT_BYTES
    assert list(read_index(shipped)) == ["turtlebot3/sequence"] and shipped_bytes(shipped) == entry["bytes"]
    json.loads((shipped / "index.json").read_text(), parse_constant=lambda name: pytest.fail(f"{name} in index.json"))
    for column in ("unaligned", "aligned"):
        assert 0.0 <= entry["check"][column]["sr_shipped"] <= 1.0
    pair = load_pair("turtlebot3/sequence", shipped)
    saved = torch.load(run / "checkpoint.pt", weights_only=True)
    planner, actor = pair.state_dicts("aligned")
    assert planner.keys() == saved["planner"].keys() and actor.keys() == saved["actor"].keys()
    for key, value in saved["planner"].items():  # int8 per row: within 1/254 of each row's largest entry
        if value.is_floating_point() and value.dim() >= 2:
            rows = value.reshape(value.shape[0], -1)
            error = (planner[key].reshape(rows.shape) - rows).abs().amax(1)
            assert (error <= rows.abs().amax(1) / 254 + 1e-6).all(), key
    # the shipped directory is the package's by default; point the CLI at the tiny one
    import dscrl.pretrained as pretrained

    original = pretrained.PRETRAINED_DIR
    pretrained.PRETRAINED_DIR = shipped
    try:
        result = _eval(["--pretrained", "turtlebot3/sequence", "--episodes", "6", "--seed", "123", "--deployment",
                        "paper"])
        assert result.episodes == 6
        assert result.success_rate == pytest.approx(entry["check"]["aligned"]["sr_shipped"])
        printed = capsys.readouterr().out
        assert f"plans with a segment inside the robot radius of an obstacle: {100 * result.plan_segments_blocked:.1f}%" \
            in printed
        with pytest.raises(SystemExit, match="one of them"):
            _eval([str(run), "--pretrained", "turtlebot3/sequence"])
        from dscrl.cli import _evaluate_shipped  # the quick start's part 2, on the same maps

        shipped_table = _evaluate_shipped(6, tmp_path, seed=123)
        assert shipped_table["turtlebot3"]["sequence"]["aligned"]["success_rate"] == result.success_rate
        assert "SR without alignment" in (tmp_path / "shipped_pairs.md").read_text()
        assert _evaluate_shipped(6, tmp_path, seed=123, robots=("doggo",)) == {}  # another robot's pairs only
    finally:
        pretrained.PRETRAINED_DIR = original


def test_the_shipped_weights_stay_small_and_every_indexed_pair_loads():
    assert shipped_bytes() <= SIZE_LIMIT_BYTES
    for name in available():
        pair = load_pair(name)
        entry = json.loads((PRETRAINED_DIR / "index.json").read_text())[name]
        assert pair.config["robot"] + "/" + pair.config["task"] == name and entry["bytes"] > 0
