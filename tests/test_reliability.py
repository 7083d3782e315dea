"""Checkpoints that cannot run code, saves that survive a kill, protected run folders, exact resume."""

import csv
import json
import os
import pickle
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch

from dscrl.checkpoint import CheckpointError, load_checkpoint, load_file, previous_path, save_atomic
from dscrl.cli import main as cli
from dscrl.recipes.colearn import main, parse_config
from dscrl.recipes.config import ConfigError
from run_locks import locked_by_another_process

TINY = ("--task sequence --horizon 8 --num-maps 4 --eval-maps 4 --eval-episodes 4 --num-envs 4 "
        "--resolution 64 --frames-per-batch 128 --minibatch-size 64 --ppo-epochs 1 --control-batches 1 "
        "--planner-updates 1 --planner-batch 2 --subgoal-budget 5 --planner-pretrain-steps 2 "
        "--planner-pretrain-batch 4 --control-pretrain-frames 256 --plot-episodes 0 --threads 1").split()


class Payload:
    """Pickles to a call that writes a file: what a crafted checkpoint would run on load."""

    def __init__(self, marker):
        self.marker = str(marker)

    def __reduce__(self):
        return (Path.write_text, (Path(self.marker), "ran"))


def test_a_crafted_checkpoint_is_refused_and_its_payload_never_runs(tmp_path):
    marker = tmp_path / "pwned"
    crafted = tmp_path / "run" / "checkpoint.pt"
    crafted.parent.mkdir()
    with open(crafted, "wb") as out:
        pickle.dump({"config": {}, "actor": Payload(marker)}, out)
    with pytest.raises(CheckpointError, match="refusing to load"):
        load_file(crafted)
    with pytest.raises(SystemExit) as ended:  # dscrl eval: one line, exit 2
        cli(["eval", str(crafted.parent), "--episodes", "1"])
    assert ended.value.code == 2
    with pytest.raises(SystemExit):
        cli(["train"] + TINY + ["--out-dir", str(crafted.parent), "--resume"])
    assert not marker.exists()


def test_a_corrupt_checkpoint_falls_back_to_the_previous_one_with_a_warning(tmp_path):
    path = tmp_path / "checkpoint.pt"
    save_atomic({"step": 1}, path)
    save_atomic({"step": 2}, path)
    assert load_file(previous_path(path))["step"] == 1
    path.write_bytes(path.read_bytes()[:20])  # truncated, as an unsafe writer leaves it
    with pytest.warns(UserWarning, match="previous checkpoint"):
        assert load_checkpoint(path)["step"] == 1
    with pytest.raises(CheckpointError, match="does not exist"):
        load_checkpoint(tmp_path / "other.pt")


def test_export_reads_a_run_folder_as_eval_does_falling_back_and_refusing(tmp_path):
    from dscrl.deploy.export import checkpoint_state

    run = tmp_path / "run"
    run.mkdir()
    path = run / "checkpoint.pt"
    save_atomic({"step": 1}, path)
    save_atomic({"step": 2}, path)
    assert checkpoint_state(run)["step"] == 2
    path.write_bytes(path.read_bytes()[:20])  # killed mid-save by an unsafe writer
    with pytest.warns(UserWarning, match="previous checkpoint"):
        assert checkpoint_state(run)["step"] == 1
    path.unlink()  # only the previous copy is left
    with pytest.warns(UserWarning, match="previous checkpoint"):
        assert checkpoint_state(run)["step"] == 1
    marker = tmp_path / "pwned"
    with open(path, "wb") as out:
        pickle.dump({"config": {}, "actor": Payload(marker)}, out)
    with pytest.raises(ValueError, match="refusing to load"):  # never bypassed by the fallback
        checkpoint_state(run)
    assert not marker.exists()


def test_a_failed_save_leaves_the_old_file_and_no_temporary(tmp_path):
    path = tmp_path / "weights.pt"
    save_atomic({"w": torch.ones(3)}, path)

    class Unsaveable:
        def __reduce__(self):
            raise OSError("No space left on device")

    with pytest.raises(OSError, match="No space"):
        save_atomic({"w": Unsaveable()}, path)
    assert torch.equal(load_file(path)["w"], torch.ones(3))
    assert [p.name for p in tmp_path.iterdir() if p.name.endswith(".tmp")] == []


# A writer that stops half-way through every save for a moment: the parent kills the run then.
SLOW_SAVE = """
import sys, time, torch, dscrl.checkpoint as checkpoint
real = torch.save
def half_then_wait(obj, out, *args, **kwargs):
    real(obj, out, *args, **kwargs)
    out.truncate(out.tell() // 2); out.flush()
    time.sleep(0.4)
    out.seek(0); real(obj, out, *args, **kwargs)
checkpoint.torch.save = half_then_wait
from dscrl.recipes.colearn import main, parse_config
main(parse_config(sys.argv[1:]))
"""


def _rows(run: Path, scalar: str):
    with open(run / "logs" / "scalars" / f"{scalar}.csv") as rows:
        return [tuple(map(float, row)) for row in csv.reader(rows)]


def test_a_run_killed_during_a_save_resumes_and_logs_no_row_twice(tmp_path):
    run = tmp_path / "run"
    args = TINY + ["--mode", "colearn", "--iterations", "4", "--out-dir", str(run)]
    child = subprocess.Popen([sys.executable, "-c", SLOW_SAVE, *args], stdout=subprocess.DEVNULL,
                             stderr=subprocess.DEVNULL, env={**os.environ, "OMP_NUM_THREADS": "1"})
    seen = set()  # each save writes a temporary file of its own name: a save is counted once
    try:
        deadline = time.time() + 240
        while time.time() < deadline and child.poll() is None:
            seen.update(p.name for p in run.glob(".checkpoint.pt.*.tmp"))
            if len(seen) == 3:  # the third checkpoint save, caught half-written
                child.send_signal(signal.SIGKILL)
                break
            time.sleep(0.01)
    finally:
        child.kill()
        child.wait()
    assert len(seen) == 3, "the run ended before the kill"
    report = main(parse_config(args + ["--resume"]))
    assert report["iteration"] == 4
    steps = [step for step, _ in _rows(run, "train/success_rate")]
    assert len(steps) == len(set(steps)) == 4


WHOLE_RUN = """
import sys
from dscrl.recipes.colearn import main, parse_config
main(parse_config(sys.argv[1:]))
"""


def test_a_resumed_run_ends_bit_identical_to_an_uninterrupted_one_in_another_process(tmp_path, monkeypatch):
    """The uninterrupted run in a process of its own, the interrupted one and its resume here: the
    weights, frames, evaluation and logs agree bit for bit (the maps' distance transforms round
    alike in every process, :func:`dscrl.maps.sdf.precise_distance_transform`)."""
    from dscrl.recipes.run_folder import RunFolder

    args = TINY + ["--mode", "two-stage", "--iterations", "3", "--planner-updates", "1"]
    subprocess.run([sys.executable, "-c", WHOLE_RUN, *args, "--out-dir", str(tmp_path / "whole")], check=True,
                   stdout=subprocess.DEVNULL, env={**os.environ, "OMP_NUM_THREADS": "1"})
    whole = json.loads((tmp_path / "whole" / "results.json").read_text())

    real_save, saves = RunFolder.save, []

    def save_then_die(self, state):  # killed right after a save, in the control pre-training's PPO
        real_save(self, state)
        saves.append(state["counters"]["stage"])
        if state["counters"]["stage"] == "align" and state["counters"]["iteration"] == 2:
            raise KeyboardInterrupt

    monkeypatch.setattr(RunFolder, "save", save_then_die)
    monkeypatch.setattr("dscrl.recipes.colearn.git_commit", lambda: "1111111")
    with pytest.raises(KeyboardInterrupt):
        main(parse_config(args + ["--out-dir", str(tmp_path / "cut")]))
    monkeypatch.setattr(RunFolder, "save", real_save)
    monkeypatch.setattr("dscrl.recipes.colearn.git_commit", lambda: "2222222")  # resumed after a new commit
    resumed = main(parse_config(args + ["--out-dir", str(tmp_path / "cut"), "--resume"]))
    assert resumed["trained_at_commits"] == ["1111111", "2222222"]

    a = load_file(tmp_path / "whole" / "checkpoint.pt")
    b = load_file(tmp_path / "cut" / "checkpoint.pt")
    for key in ("actor", "critic", "planner", "planner_loss"):
        for name, value in a[key].items():
            assert torch.equal(value, b[key][name]), f"{key}.{name} differs after the resume"
    assert resumed["frames"] == whole["frames"]
    same = [json.dumps(r["results"]["aligned"], sort_keys=True, default=float) for r in (resumed, whole)]
    assert same[0] == same[1]  # as text: NaN (no success, no time to reach) equals itself
    assert _rows(tmp_path / "whole", "train/success_rate") == _rows(tmp_path / "cut", "train/success_rate")


def test_a_run_folder_in_use_by_another_process_is_refused_before_anything_changes(tmp_path):
    run = tmp_path / "run"
    run.mkdir()
    save_atomic({"config": {}}, run / "checkpoint.pt")
    before = sorted(p.name for p in run.iterdir())
    with locked_by_another_process(run) as holder:
        for extra in (["--resume"], ["--overwrite"]):
            with pytest.raises(ConfigError, match=f"in use by another training process \\(pid {holder}\\)"):
                main(parse_config(TINY + ["--out-dir", str(run), *extra]))
        assert sorted(p.name for p in run.iterdir()) == sorted(before + [".lock"])
        assert load_file(run / "checkpoint.pt") == {"config": {}}  # --overwrite cleared nothing
    # the holder is gone, and the operating system dropped its lock with it
    from dscrl.recipes.run_folder import lock_folder, unlock_folder

    lock_folder(run)
    unlock_folder(run)


def test_run_folders_are_protected(tmp_path):
    run = tmp_path / "run"
    with pytest.raises(ConfigError, match="holds no checkpoint"):
        main(parse_config(TINY + ["--out-dir", str(run), "--resume"]))
    run.mkdir()
    save_atomic({"config": {}}, run / "checkpoint.pt")
    with pytest.raises(ConfigError, match="already holds a run"):
        main(parse_config(TINY + ["--out-dir", str(run)]))
    args = TINY + ["--mode", "unaligned", "--out-dir", str(run), "--overwrite"]
    main(parse_config(args))
    with pytest.raises(ConfigError, match="--task: the run has 'sequence', given 'cover'"):
        main(parse_config(TINY + ["--mode", "unaligned", "--out-dir", str(run), "--resume", "--task", "cover"]))


@pytest.mark.parametrize("flags,named", [
    (["--iterations", "-1"], "--iterations must be >= 0"),
    (["--num-envs", "0"], "--num-envs must be >= 1"),
    (["--delta-g", "nan"], "--delta-g must be a finite number"),
    (["--resume", "--overwrite"], "contradict"),
    (["--config", "/nonexistent.yaml"], "does not exist"),
])
def test_bad_options_end_with_one_line_naming_them(flags, named, capsys):
    with pytest.raises(SystemExit) as ended:
        cli(["train", *flags])
    assert ended.value.code == 2
    err = capsys.readouterr().err
    assert named in err and "Traceback" not in err


def test_a_config_file_is_read_by_group_and_overridden_by_flags(tmp_path):
    from dscrl.recipes.config import config_yaml

    config = tmp_path / "loop.yaml"
    config.write_text("task:\n  task: loop\n  num_maps: 32\ncontroller:\n  num_envs: 8\n")
    cfg = parse_config(["--config", str(config), "--num-envs", "16"])
    assert (cfg.task, cfg.num_maps, cfg.num_envs) == ("loop", 32, 16)
    config.write_text(config_yaml(cfg))
    assert parse_config(["--config", str(config)]) == cfg  # a saved config reads back unchanged
    config.write_text("planner:\n  num_maps: 32\n")
    with pytest.raises(SystemExit):
        parse_config(["--config", str(config)])
    config.write_text("task: [unclosed\n")
    with pytest.raises(SystemExit):
        parse_config(["--config", str(config)])


def test_a_config_file_inherits_its_base_and_a_cycle_or_missing_base_is_named(tmp_path):
    from dscrl.recipes.config import read_config_file

    (tmp_path / "sub").mkdir()
    (tmp_path / "base.yaml").write_text("task:\n  task: loop\n  num_maps: 32\ncontroller:\n  num_envs: 8\n")
    variant = tmp_path / "sub" / "variant.yaml"
    variant.write_text("base: ../base.yaml\ncontroller:\n  num_envs: 16\n")  # relative to its own folder
    assert read_config_file(variant) == {"task": "loop", "num_maps": 32, "num_envs": 16}
    cfg = parse_config(["--config", str(variant), "--num-maps", "64"])
    assert (cfg.task, cfg.num_maps, cfg.num_envs) == ("loop", 64, 16)
    (tmp_path / "base.yaml").write_text("base: sub/variant.yaml\n")
    with pytest.raises(ConfigError, match="cycle"):
        read_config_file(variant)
    variant.write_text("base: missing.yaml\n")
    with pytest.raises(ConfigError, match="its base .*missing.yaml does not exist"):
        read_config_file(variant)
    variant.write_text("base: 3\n")
    with pytest.raises(ConfigError, match="base must name a config file"):
        read_config_file(variant)


def test_the_commit_says_when_the_package_code_differs_from_it(monkeypatch):
    import subprocess

    from dscrl import provenance

    def git(status):
        def run(argv, **kwargs):
            out = "abc1234\n" if "rev-parse" in argv else status
            return subprocess.CompletedProcess(argv, 0, stdout=out, stderr="")
        return run

    for status, expected in (("", "abc1234"), (" M dscrl/eval.py\n", "abc1234-dirty")):
        provenance.git_commit.cache_clear()
        monkeypatch.setattr(provenance.subprocess, "run", git(status))
        assert provenance.git_commit() == expected
    provenance.git_commit.cache_clear()
    monkeypatch.undo()


def test_the_commit_is_read_once_per_process(monkeypatch):
    from dscrl import provenance

    provenance.git_commit.cache_clear()
    first = provenance.git_commit()

    def moved(*args, **kwargs):  # the checkout moved on while the process runs the code it imported
        raise AssertionError("git asked again")

    monkeypatch.setattr(provenance.subprocess, "run", moved)
    assert provenance.git_commit() == first
    provenance.git_commit.cache_clear()
    monkeypatch.undo()
    assert provenance.git_commit() == first
