"""Figures people look at: an episode on its map, and training curves from the logs.

* :func:`plot_episode`: the obstacle mask, the task regions, the planned subgoals and the
  executed trajectory (the paper's figure 3 style).
* :func:`plot_training_curves`: a logged score against env samples, seeds as a mean and a band (figure 4)
  from torchrl ``CSVLogger`` folders.
* :func:`plot_alignment_curves`: the paper's figure 4, SR in % against env samples while the
  unaligned pair is aligned with each planner loss, with Table I's levels as dashed lines.
* :func:`plot_heldout_runs`: the paper's Table III as curves, held-out SR against env samples of
  runs trained from scratch, one line per seed, each loss in its colour, the target dashed.
* :func:`plot_solve_times`: the paper's section 5-E, a MILP's solve time against the horizon T
  beside the planner's latency, on a log scale.
* :func:`save_episode_clip`: one episode as a top-down clip (MP4 through OpenCV, or GIF), the
  robot walking its plan step by step; :func:`write_clip` writes any frames (e.g. MuJoCo's).
"""

from __future__ import annotations

import csv
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402


def _as_numpy(x):
    if x is None:
        return None
    if hasattr(x, "detach"):
        return x.detach().cpu().numpy()
    return np.asarray(x)


def _save(fig, path) -> Path:
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120, bbox_inches="tight")  # a legend placed outside the axes is kept
    plt.close(fig)
    return path


def plot_episode(ax, mask, extent, regions=(), plan=None, trajectory=None, title: str | None = None):
    """Draws one episode on ``ax``.

    Args:
        mask: ``[H, W]`` obstacle mask (True = obstacle), row 0 at the top of the map.
        extent: ``(xmin, ymin, xmax, ymax)`` in metres.
        regions: iterable of objects with ``name``, ``center`` and ``radius`` (``dscrl.tasks.Region``).
        plan: ``[T+1, 2]`` planned subgoals.
        trajectory: ``[S, 2]`` executed positions.
    """
    mask = _as_numpy(mask).astype(bool)
    xmin, ymin, xmax, ymax = [float(v) for v in _as_numpy(extent)]
    ax.imshow(~mask, cmap="gray", vmin=0, vmax=1, extent=(xmin, xmax, ymin, ymax), origin="upper")
    for region in regions:
        center = _as_numpy(region.center)
        ax.add_patch(plt.Circle(center, float(region.radius), color="tab:blue", alpha=0.35))
        ax.annotate(region.name, center, ha="center", va="center", fontsize=8)
    if plan is not None:
        plan = _as_numpy(plan)
        ax.plot(plan[:, 0], plan[:, 1], "o-", color="tab:orange", ms=2.5, lw=1, label="plan")
        ax.plot(plan[0, 0], plan[0, 1], "g^", ms=7, label="start")
    if trajectory is not None:
        trajectory = _as_numpy(trajectory)
        ax.plot(trajectory[:, 0], trajectory[:, 1], "-", color="tab:red", lw=1.2, label="robot")
    ax.set_xlim(xmin, xmax)
    ax.set_ylim(ymin, ymax)
    ax.set_aspect("equal")
    ax.set_xticks([])
    ax.set_yticks([])
    if title:
        ax.set_title(title, fontsize=9)
    return ax


def save_episodes(path, episodes, columns: int = 4, suptitle: str | None = None) -> Path:
    """Writes a grid of :func:`plot_episode` panels; ``episodes`` is a list of kwargs dicts."""
    rows = max(1, int(np.ceil(len(episodes) / columns)))
    fig, axes = plt.subplots(rows, columns, figsize=(3 * columns, 3 * rows), squeeze=False)
    for ax in axes.flat:
        ax.axis("off")
    for ax, episode in zip(axes.flat, episodes):
        ax.axis("on")
        plot_episode(ax, **episode)
    if axes.flat[0].get_legend_handles_labels()[0]:
        axes.flat[0].legend(loc="lower left", fontsize=6)
    if suptitle:
        fig.suptitle(suptitle)
    return _save(fig, path)


def save_episode_clip(path, mask, extent, regions=(), plan=None, trajectory=None, title: str = "",
                      control_period: float = 0.1, robot_radius: float = 0.1, max_frames: int = 300,
                      fps: int = 10, beside=None) -> Path:
    """Writes one episode as a top-down clip: :func:`plot_episode`'s map, regions and plan, the
    executed path so far and the robot's footprint, a frame every few control steps (at most
    ``max_frames``), the time in seconds in the title. ``path`` ending in ``.mp4`` is written with
    OpenCV (``mp4v``), ``.gif`` with Pillow.

    Args:
        trajectory: ``[S, 2]`` executed positions, one per control step (``S >= 1``).
        control_period: seconds per control step (the env's ``control_period``).
        robot_radius: radius of the footprint drawn (metres).
        beside: optional RGB frames ``[H, W, 3]``, one after each control step (``S - 1`` of them,
            e.g. MuJoCo's camera on the robot), drawn to the right of the map at the same step.
    """
    path = clip_path(path)
    trajectory = _as_numpy(trajectory)
    if trajectory is None or trajectory.ndim != 2 or trajectory.shape[0] < 1 or trajectory.shape[1] != 2:
        raise ValueError(f"trajectory must be [S >= 1, 2] positions, got shape {getattr(trajectory, 'shape', None)}")
    if max_frames < 1 or fps < 1:
        raise ValueError(f"max_frames and fps must be >= 1, got {max_frames}, {fps}")
    stride = max(1, int(np.ceil(trajectory.shape[0] / max_frames)))
    steps = list(range(0, trajectory.shape[0], stride))
    if steps[-1] != trajectory.shape[0] - 1:
        steps.append(trajectory.shape[0] - 1)
    fig, ax = plt.subplots(figsize=(4.8, 4.8), dpi=100)
    plot_episode(ax, mask, extent, regions, plan)
    walked, = ax.plot([], [], "-", color="tab:red", lw=1.5, label="robot path")
    body = plt.Circle(trajectory[0], robot_radius, color="tab:red", alpha=0.6)
    ax.add_patch(body)
    ax.legend(loc="lower left", fontsize=7)
    frames = []
    for k in steps:
        walked.set_data(trajectory[: k + 1, 0], trajectory[: k + 1, 1])
        body.center = tuple(trajectory[k])
        ax.set_title(f"{title}  t = {k * control_period:5.1f} s" if title else f"t = {k * control_period:5.1f} s",
                     fontsize=9)
        fig.canvas.draw()
        frame = np.asarray(fig.canvas.buffer_rgba())[..., :3].copy()
        if beside is not None and len(beside):
            import cv2

            other = np.asarray(beside[min(max(k - 1, 0), len(beside) - 1)], dtype=np.uint8)
            scale = frame.shape[0] / other.shape[0]
            other = cv2.resize(other, (round(other.shape[1] * scale), frame.shape[0]), interpolation=cv2.INTER_AREA)
            frame = np.concatenate([frame, other], 1)
        frames.append(frame)
    plt.close(fig)
    return write_clip(path, frames, fps)


def clip_path(path) -> Path:
    """``path`` as a :class:`~pathlib.Path` if a clip can be written there (``.mp4`` or ``.gif``)."""
    path = Path(path)
    if path.suffix.lower() not in (".mp4", ".gif"):
        raise ValueError(f"a clip is written as .mp4 or .gif, got {path.name!r}")
    return path


def write_clip(path, frames, fps: int = 10, captions=None) -> Path:
    """Writes RGB ``uint8 [H, W, 3]`` frames as a clip: ``.mp4`` with OpenCV (``mp4v``), ``.gif``
    with Pillow; ``captions`` (one string per frame) are drawn in the top-left corner."""
    import cv2

    path = clip_path(path)
    frames = [np.ascontiguousarray(frame, dtype=np.uint8) for frame in frames]
    if not frames or any(f.ndim != 3 or f.shape[2] != 3 or f.shape != frames[0].shape for f in frames):
        raise ValueError("frames must be a non-empty list of RGB images [H, W, 3] of one size")
    if captions is not None:
        if len(captions) != len(frames):
            raise ValueError(f"one caption per frame: {len(captions)} captions for {len(frames)} frames")
        frames = [cv2.putText(f.copy(), text, (8, 20), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (255, 255, 255), 1,
                              cv2.LINE_AA) for f, text in zip(frames, captions)]
    path.parent.mkdir(parents=True, exist_ok=True)
    if path.suffix.lower() == ".gif":
        from PIL import Image

        images = [Image.fromarray(frame) for frame in frames]
        images[0].save(path, save_all=True, append_images=images[1:], duration=round(1000 / fps), loop=0)
    else:
        height, width = frames[0].shape[:2]
        writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), fps, (width, height))
        if not writer.isOpened():
            raise RuntimeError(f"OpenCV cannot write {path} (no mp4v encoder here); write a .gif instead")
        for frame in frames:
            writer.write(cv2.cvtColor(frame, cv2.COLOR_RGB2BGR))
        writer.release()
    return path


def episode_panels(records, paths, regions, count: int) -> list[dict]:
    """:func:`save_episodes` panels for the first ``count`` episodes of an evaluation: its plan-level
    ``records`` and ``paths`` (``[steps + 1, >= count, 2]`` executed positions, as
    :func:`dscrl.eval.run_episodes` returns them), titled success or failure with the plan's phi."""
    from dscrl.eval import success_flags  # lazily: plots stay importable without the env stack

    _, _, success = success_flags(records)
    panels = []
    for i in range(min(count, records.batch_size[0])):
        rho, ok = float(records["robustness"][i]), bool(success[i])
        panels.append(dict(mask=records["map", "mask"][i], extent=records["map", "extent"][i], regions=regions,
                           plan=records["plan"][i], trajectory=paths[: int(records["steps"][i]) + 1, i],
                           title=f"{'success' if ok else 'failure'}, phi={rho:.3f}"))
    return panels


def read_scalar(log_dir, name: str) -> tuple[np.ndarray, np.ndarray]:
    """(steps, values) of one scalar written by torchrl's ``CSVLogger`` under ``log_dir``."""
    file = Path(log_dir) / "scalars" / f"{name}.csv"
    if not file.exists():
        raise FileNotFoundError(f"no scalar {name!r} in {log_dir} (looked for {file})")
    steps, values = [], []
    with open(file) as handle:
        for row in csv.reader(handle):
            if len(row) == 2:
                steps.append(float(row[0]))
                values.append(float(row[1]))
    return np.asarray(steps), np.asarray(values)


def normalised_score(values: np.ndarray, low: float, high: float) -> np.ndarray:
    """(value - low) / (high - low): 0 at the unaligned score, 1 at the aligned one (figure 4)."""
    if high == low:
        raise ValueError(f"normalised score needs distinct bounds, got low = high = {low}")
    return (values - low) / (high - low)


SCALAR_NAMES = {"train/success_rate": "SR of the sampled plans followed in training", "eval/success_rate": "held-out success rate",
                "train/reward_h": "r_h (steps to reach g_T, "
                "negated)", "pretrain/control_follow_rate": "random-goal paths followed",
                "train/planner_robustness": "mean exact phi of the sampled plans (m)",
                "train/planner_satisfaction": "sampled plans with phi > 0",
                "train/planner_lambda": "lambda (PID Lagrange multiplier)"}


def _is_rate(scalar: str) -> bool:
    return scalar.endswith(("_rate", "satisfaction"))


def _samples_axis(ax, xlabel: str) -> None:
    """The x axis of a curve against env samples: in millions on the ticks where they reach a million,
    said in the label (not a "1e6" in the corner)."""
    if ax.get_xlim()[1] >= 1e6:
        ax.xaxis.set_major_formatter(plt.FuncFormatter(lambda value, _: f"{value / 1e6:g}"))
        xlabel = f"{xlabel}, millions"
    ax.set_xlabel(xlabel)


def run_labels(runs) -> list[str]:
    """Legend labels of run folders: each folder's last path parts, as few as make every label
    unique (``a/rs/seed0`` and ``b/rs/seed0`` give ``a/rs/seed0`` and ``b/rs/seed0``; ``x/seed0`` and
    ``x/seed1`` give ``seed0`` and ``seed1``), so that runs of the same seed in two sweeps do not
    share one curve's label."""
    parts = [Path(r).resolve().parts for r in runs]
    for depth in range(1, max(map(len, parts), default=1) + 1):
        labels = ["/".join(p[-depth:]) for p in parts]
        if len(set(labels)) == len(labels):
            return labels
    raise ValueError(f"run folders are not distinct: {[str(r) for r in runs]}")


def plot_training_curves(runs: dict, scalar: str, path, levels: dict | None = None, title: str | None = None,
                         xlabel: str = "env samples (transitions)"):
    """Plots ``scalar`` against env samples into ``path`` for several runs, ``{label: log_dir}``, or
    ``{label: [log_dir, ...]}`` for seeds of one setting (their mean, and a band from their minimum
    to their maximum, as in the paper's figure 4). Rates are shown in %. ``levels`` ``{label:
    value}`` draws reference levels (e.g. the unaligned and aligned held-out SR) as labelled dashed
    lines."""
    rate = _is_rate(scalar)
    scale = 100.0 if rate else 1.0
    fig, ax = plt.subplots(figsize=(6, 3.8 + 0.18 * (len(runs) + len(levels or {}))))  # room for the legend below
    for label, log_dirs in runs.items():
        log_dirs = [log_dirs] if isinstance(log_dirs, (str, Path)) else list(log_dirs)
        curves = [read_scalar(d, scalar) for d in log_dirs]
        if len(curves) == 1:
            ax.plot(curves[0][0], curves[0][1] * scale, label=label)
            continue
        grid = np.linspace(0, min(c[0].max() for c in curves), 100)
        values = np.stack([np.interp(grid, steps, vals) for steps, vals in curves]) * scale
        line, = ax.plot(grid, values.mean(0), label=f"{label} (mean of {len(curves)} seeds)")
        ax.fill_between(grid, values.min(0), values.max(0), color=line.get_color(), alpha=0.2)
    for (label, value), style in zip((levels or {}).items(), ("--", ":", "-.")):
        ax.axhline(value * scale, ls=style, color="k", lw=0.9, label=f"{label}: {value * scale:.1f}" + ("%" if rate else ""))
    name = SCALAR_NAMES.get(scalar, scalar)
    ax.set_ylabel(f"{name} (%)" if rate else name)
    _samples_axis(ax, xlabel)
    ax.set_title(title or f"{name} against env samples")
    ax.legend(fontsize=7, loc="upper center", bbox_to_anchor=(0.5, -0.16))  # below the axes: no curve hidden
    ax.grid(alpha=0.3)
    return _save(fig, path)


def plot_solve_times(sweeps: dict, path, time_limit: float | None = None, title: str | None = None):
    """Seconds per plan against the horizon T (paper section 5-E): ``{label: rows}``, each row a
    sweep row of ``examples/milp_comparison.py`` (``horizon``, ``solve_s`` per map, ``planner_latency_s``);
    each label's MILP solves as points and their median as a line (a horizon where no path was found,
    e.g. proven infeasible, is left out and named in the legend), the planner's latency (that of the
    first label) as a second line, the solver's time limit dashed. Log scale in seconds."""
    fig, ax = plt.subplots(figsize=(6, 3.8))
    planner = None
    for label, rows in sweeps.items():
        rows = sorted(rows, key=lambda r: r["horizon"])
        planner = planner or ([r["horizon"] for r in rows], [r["planner_latency_s"] for r in rows])
        unsolved = [r["horizon"] for r in rows if not r.get("paths_found", 1)]  # infeasible: no solve time to show
        rows = [r for r in rows if r.get("paths_found", 1)]
        note = f" (no path at T = {', '.join(map(str, unsolved))})" if unsolved else ""
        line, = ax.plot([r["horizon"] for r in rows], [r["solve_s_median"] for r in rows], marker="o",
                        label=f"MILP (HiGHS), {label}: median{note}")
        for r in rows:
            ax.scatter([r["horizon"]] * len(r["solve_s"]), r["solve_s"], s=10, color=line.get_color(), alpha=0.4)
    if planner is not None:
        ax.plot(*planner, marker="s", color="k", label="planning policy (one plan, 1 thread)")
    if time_limit:
        ax.axhline(time_limit, ls="--", color="grey", lw=0.9, label=f"solver time limit: {time_limit:g} s")
    ax.set_yscale("log")
    ax.set_xlabel("horizon T (steps of the path)")
    ax.set_ylabel("seconds per plan (log scale)")
    ax.set_title(title or "Loop: MILP solve time against the planner's latency")
    ax.legend(fontsize=7)
    ax.grid(alpha=0.3, which="both")
    return _save(fig, path)


def plot_heldout_runs(runs: dict, path, levels: dict | None = None, title: str | None = None,
                      markers: dict | None = None):
    """Table III (paper section 5-C): held-out SR in % against env samples (transitions) of runs
    trained from scratch, ``{label: [(samples, success_rate), ...]}`` (one pair of sequences per
    seed), one thin line per seed in the label's colour (seeds stop where they converge, so they are
    not averaged), with ``levels`` ``{label: SR}`` as labelled dashed lines and ``markers``
    ``{label: [samples, ...]}`` (e.g. where each seed converged) as crosses on the label's
    lines."""
    runs = {label: list(seeds) for label, seeds in runs.items() if seeds}
    if not runs:
        raise ValueError("plot_heldout_runs needs at least one run")
    fig, ax = plt.subplots(figsize=(9, 3.8))
    for label, seeds in runs.items():
        color = None
        for k, (samples, sr) in enumerate(seeds):
            line, = ax.plot(np.asarray(samples, float), 100.0 * np.asarray(sr, float), lw=1.0, marker=".", ms=3,
                            color=color, label=f"{label} ({len(seeds)} seed{'s' if len(seeds) > 1 else ''})"
                            if k == 0 else None)
            color = line.get_color()
            for at in (markers or {}).get(label, [])[k:k + 1]:
                if at is not None and at == at:
                    ax.plot([at], [100.0 * float(np.interp(at, samples, sr))], "x", color=color, ms=7, mew=1.5)
    for (label, value), style in zip((levels or {}).items(), ("--", ":", "-.")):
        ax.axhline(100.0 * value, ls=style, color="k", lw=0.9, label=f"{label}: {100.0 * value:.1f}%")
    _samples_axis(ax, "env samples (transitions)")
    ax.set_ylabel("held-out success rate (%)")
    ax.set_title(title or "trained from scratch: held-out SR against env samples")
    ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1.0))  # beside: seeds start at 0 together
    ax.grid(alpha=0.3)
    return _save(fig, path)


def plot_alignment_curves(runs: dict, path, levels: dict | None = None, title: str | None = None):
    """Figure 4 (paper section 5-C): SR in % against env samples (transitions) while an unaligned
    pair is aligned, one curve per planner loss, ``{label: [log_dir, ...]}`` (seeds: their mean and
    a band from their minimum to their maximum), with ``levels`` (e.g. Table I's unaligned and
    aligned SR) as labelled dashed lines. The SR is the held-out ``eval/success_rate`` where every
    run logs it, else ``train/success_rate`` (the plans followed during alignment). Labels without
    runs are left out."""
    runs = {label: list(dirs) for label, dirs in runs.items() if dirs}
    if not runs:
        raise ValueError("plot_alignment_curves needs at least one run")
    every = [Path(d) for dirs in runs.values() for d in dirs]
    held_out = all((d / "scalars" / "eval" / "success_rate.csv").exists() for d in every)
    scalar = "eval/success_rate" if held_out else "train/success_rate"
    return plot_training_curves(runs, scalar, path, levels=levels,
                                title=title or "aligning the unaligned pair: SR against env samples")
