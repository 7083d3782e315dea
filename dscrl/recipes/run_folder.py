"""A run folder: what a training run owns on disk, protected from other runs and from interruptions.

- A fresh run refuses a folder that already holds a run (unless ``overwrite``, which clears it).
- ``resume`` needs a checkpoint, and refuses one whose task, robot or sizes differ from the given
  config, naming each difference (:func:`~dscrl.recipes.config.resume_differences`).
- Checkpoints are written atomically with the previous one kept (:mod:`dscrl.checkpoint`); a corrupt
  latest checkpoint falls back to the previous one with a warning.
- Every checkpoint records how many rows each CSV log held when it was written; a resume cuts the
  logs back to those rows, so a kill between a log row and the next checkpoint duplicates nothing.
- The resolved config is written as ``config.yaml`` (``dscrl train --config`` reads it back).
- One process at a time: a run holds an exclusive lock on ``<out_dir>/.lock`` from the moment it
  opens the folder until its report is written; a second process that opens the folder meanwhile
  (a resume started twice, two seeds sent to one folder) is refused before it changes anything.
  The operating system drops the lock when the holder dies, so a killed run leaves none behind.
"""

from __future__ import annotations

import dataclasses
import fcntl
import json
import os
import shutil
from pathlib import Path

import torch
from torchrl.record.loggers import get_logger

from dscrl.checkpoint import CheckpointError, load_checkpoint, previous_path, random_states, save_atomic, set_random_states
from dscrl.recipes.config import Config, ConfigError, config_yaml, resume_differences
from dscrl.recipes.resume_state import collection_state, load_collection_state

# What a run writes: a folder holding any of these holds a run.
RUN_FILES = ("checkpoint.pt", "checkpoint.prev.pt", "planner_phi.pt", "control_random_goals.pt", "aligned_best.pt",
             "results.json", "logs")
LOCK_NAME = ".lock"
_HELD: dict[Path, int] = {}  # folders this process holds the lock of -> the lock file's descriptor


def lock_folder(path: Path, option: str = "--out-dir") -> None:
    """Takes the exclusive lock of the run folder ``path`` (created if missing) for this process, or
    raises :class:`ConfigError` naming the process that holds it (and ``option``, the command-line
    option that chose the folder). Taking it again in the same process is allowed (a recipe that
    trains a run in chunks opens its folder once per chunk)."""
    key = path.resolve()
    if key in _HELD:
        return
    path.mkdir(parents=True, exist_ok=True)
    fd = os.open(path / LOCK_NAME, os.O_RDWR | os.O_CREAT, 0o644)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        holder = os.pread(fd, 32, 0).decode(errors="replace").strip() or "unknown"
        os.close(fd)
        raise ConfigError(f"{option} {path} is in use by another training process (pid {holder}): wait for it "
                          f"to end, or choose another {option}") from None
    os.ftruncate(fd, 0)
    os.pwrite(fd, str(os.getpid()).encode(), 0)
    _HELD[key] = fd


def unlock_folder(path: Path) -> None:
    """Releases this process's lock of ``path`` (nothing when it holds none)."""
    fd = _HELD.pop(path.resolve(), None)
    if fd is not None:
        os.close(fd)  # closing the descriptor drops the flock


class RunLogger:
    """Scalars to a CSV torchrl logger always, and to TensorBoard or W&B besides (``cfg.logger``)."""

    def __init__(self, out_dir: Path, kind: str, config: dict):
        self.loggers = [get_logger("csv", logger_name=str(out_dir), experiment_name="logs")]
        if kind == "tensorboard":
            self.loggers.append(get_logger("tensorboard", logger_name=str(out_dir / "tensorboard"),
                                           experiment_name="logs"))
        elif kind == "wandb":
            self.loggers.append(get_logger("wandb", logger_name=str(out_dir), experiment_name=out_dir.name,
                                           wandb_kwargs={"config": config, "dir": str(out_dir)}))
        for logger in self.loggers[1:]:
            try:
                logger.log_hparams(config)
            except Exception:  # a logger without hyperparameter support still gets the scalars
                pass

    def log(self, scalars: dict, step: int) -> None:
        for name, value in scalars.items():
            for logger in self.loggers:
                logger.log_scalar(name, float(value), step=step)


class RunFolder:
    """The folder ``cfg.out_dir`` of a run of ``cfg``, opened for a fresh run or a resume."""

    def __init__(self, cfg: Config):
        self.cfg, self.path = cfg, Path(cfg.out_dir)
        self.checkpoint_path = self.path / "checkpoint.pt"
        self.log_dir = self.path / "logs"
        if self.path.exists() and not self.path.is_dir():
            raise ConfigError(f"--out-dir {self.path} is a file, not a folder")
        held = [name for name in RUN_FILES if (self.path / name).exists()]
        if cfg.resume:
            if not (self.checkpoint_path.exists() or previous_path(self.checkpoint_path).exists()):
                raise ConfigError(f"--resume: {self.path} holds no checkpoint.pt to resume from"
                                  + (f" (it holds {', '.join(held)})" if held else ""))
        elif held and not cfg.overwrite:
            raise ConfigError(f"--out-dir {self.path} already holds a run ({', '.join(held)}): pass --resume to "
                              "continue it, --overwrite to replace it, or choose another --out-dir")
        lock_folder(self.path)  # before anything is cleared or written: one process per run folder
        if held and not cfg.resume:  # --overwrite
            for name in held + ["checkpoint.pt.tmp", "config.yaml", "table.md", "tensorboard"]:
                target = self.path / name
                if target.is_dir():
                    shutil.rmtree(target)
                elif target.exists():
                    target.unlink()

    # ------------------------------------------------------------------ checkpoints
    def load(self) -> dict:
        """The checkpoint to resume from, checked against the config, its logs cut back to it."""
        try:
            state = load_checkpoint(self.checkpoint_path)
        except CheckpointError as problem:
            raise ConfigError(f"--resume: {problem}") from None
        differences = resume_differences(state["config"], self.cfg)
        if differences:
            raise ConfigError(f"--resume: {self.path}'s run differs from the given options: "
                              + "; ".join(differences))
        self._cut_logs(state.get("log_rows"))
        return state

    def save(self, state: dict) -> None:
        """Write ``state`` as the run's checkpoint, atomically, with the rows each log holds now."""
        save_atomic({**state, "config": dataclasses.asdict(self.cfg), "log_rows": self._log_rows()},
                    self.checkpoint_path)

    def save_training(self, modules: dict, counters: dict, results: dict, generator: torch.Generator, env,
                      collection=()) -> None:
        """Checkpoint a training run: every module's and optimiser's state dict (``modules``, by
        name), the counters and results so far, the run's generator and every global random state,
        the training robots' state (``env``) and the in-flight state of the ``collection`` objects
        (collectors, envs) that live in this process (:mod:`dscrl.recipes.resume_state`)."""
        self.save({"counters": counters, "results": results, **{k: m.state_dict() for k, m in modules.items()},
                   "generator": generator.get_state(), "random_states": random_states(),
                   "env": collection_state(env), "collection": collection_state(*collection) if collection else {}})

    @staticmethod
    def restore_training(saved: dict, modules: dict, generator: torch.Generator, env) -> None:
        """The inverse of :meth:`save_training` for the modules, random states and training robots."""
        for key, module in modules.items():
            module.load_state_dict(saved[key])
        generator.set_state(saved["generator"])
        set_random_states(saved["random_states"])
        load_collection_state(saved["env"], env)

    def save_weights(self, obj, name: str) -> Path:
        save_atomic(obj, self.path / name)
        return self.path / name

    def write_config(self) -> None:
        resolved = dataclasses.replace(self.cfg, resume=False, overwrite=False)
        (self.path / "config.yaml").write_text(config_yaml(resolved))

    def logger(self) -> RunLogger:
        return RunLogger(self.path, self.cfg.logger, dataclasses.asdict(self.cfg))

    # ------------------------------------------------------------------ outputs
    def write_report(self, results: dict, facts: dict) -> dict:
        """The run's report: ``results.json`` (config, evaluation ``results``, ``facts`` such as frames
        and wall clock, and the samples to converge of ``train/success_rate``, the paper's Table III
        criterion), ``table.md`` (Table I's layout) and ``training_curve.png``. Returns the report."""
        from dscrl.eval import ROBOT_NAMES, EvalResult, format_table, samples_to_converge
        from dscrl.plots import plot_training_curves, read_scalar

        cfg = self.cfg
        pairs = {k: EvalResult(**v) for k, v in results.items() if k in ("unaligned", "aligned")}
        table = format_table({cfg.task: pairs}, robot=ROBOT_NAMES[cfg.robot])
        report = {"config": dataclasses.asdict(cfg), "results": results, **facts}
        if (self.log_dir / "scalars" / "train" / "success_rate.csv").exists():
            samples, scores = read_scalar(self.log_dir, "train/success_rate")
            report["samples_to_converge"] = samples_to_converge(samples, scores)
            levels = {f"{k} pair, held-out SR": v.success_rate for k, v in pairs.items()}
            plot_training_curves({f"{cfg.task}, {cfg.loss} loss": self.log_dir}, "train/success_rate",
                                 self.path / "training_curve.png", levels=levels)
        (self.path / "results.json").write_text(json.dumps(report, indent=2, default=float))
        (self.path / "table.md").write_text(table + "\n")
        print(table)
        print(f"frames: {report.get('frames', 0):,}  wall clock: {report.get('wall_clock_s', 0):.0f} s  outputs: {self.path}")
        unlock_folder(self.path)  # the run is over: another process may resume it
        return report

    # ------------------------------------------------------------------ logs
    def _csv_files(self):
        scalars = self.log_dir / "scalars"
        return sorted(scalars.rglob("*.csv")) if scalars.exists() else []

    def _log_rows(self) -> dict:
        return {str(path.relative_to(self.log_dir)): sum(1 for _ in path.open()) for path in self._csv_files()}

    def _cut_logs(self, rows: dict | None) -> None:
        if rows is None:  # a checkpoint from before log rows were recorded: logs kept as they are
            return
        for path in self._csv_files():
            keep = rows.get(str(path.relative_to(self.log_dir)), 0)
            lines = path.read_text().splitlines(keepends=True)
            if len(lines) > keep:
                path.write_text("".join(lines[:keep]))
