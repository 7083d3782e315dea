"""Sample complexity of the planner objectives on a control-free toy (paper section 5, Table III).

The planner alone (no control policy) on one fixed TurtleBot3 map: r^h = -(path length of the
plan), phi = the Loop task. Each of STLConstrainedPGLoss (eq. 4, ours), RewardShapingLoss (eq. 5)
and RewardMachineLoss is trained from the same seeds, with the same planner, optimiser, batch
size, lambda controller and budget; the figure reported is the number of sampled plans until the
satisfaction rate (exact semantics) of the last ``--window`` batches reaches ``--target``. A run
that never gets there within ``--budget`` plans counts as "> budget" (the paper's "-").

Run (about 10-20 minutes on 2 cores: the baselines run their whole budget):

    python benchmarks/bench_losses.py

Prints a table (mean and standard deviation over seeds, with the ratio of each baseline to ours)
and writes ``docs/benchmarks/losses_samples.png`` (satisfaction against sampled plans).
"""

from __future__ import annotations

import argparse
import time
import warnings
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import torch  # noqa: E402
from tqdm import tqdm  # noqa: E402

from dscrl.losses import (
    planner_step,  # noqa: E402
    PIDLagrangian,
    RewardMachineLoss,
    RewardShapingLoss,
    STLConstrainedPGLoss,
)
from dscrl.losses.toy import sample_plan_batch, toy_setup  # noqa: E402

LOSSES = {
    "ours (eq. 4)": STLConstrainedPGLoss,
    "reward shaping (eq. 5)": RewardShapingLoss,
    "reward machine": RewardMachineLoss,
}


def parse_args():
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--seeds", type=int, default=5)
    p.add_argument("--batch", type=int, default=16, help="plans sampled per planner update")
    p.add_argument("--budget", type=int, default=16000, help="sampled plans per run before giving up")
    p.add_argument("--target", type=float, default=0.95, help="satisfaction rate to reach")
    p.add_argument("--window", type=int, default=3, help="batches averaged for the satisfaction rate")
    p.add_argument("--horizon", type=int, default=60)
    p.add_argument("--lr", type=float, default=1e-3)
    p.add_argument("--temperature", type=float, default=50.0)
    p.add_argument("--map-seed", type=int, default=0)
    p.add_argument("--path-length-weight", type=float, default=0.01, help="r_h = -w * path length")
    p.add_argument("--plot", type=Path, default=Path("docs/benchmarks/losses_samples.png"))
    return p.parse_args()


def run(loss_cls, seed: int, args) -> dict:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        planner, task, _ = toy_setup(batch=args.batch, seed=seed, horizon=args.horizon,
                                     map_seed=args.map_seed)
    lagrangian = PIDLagrangian(kp=1.0, ki=0.2, kd=0.0, initial_value=1.0, p_smoothing=0.5)
    loss = loss_cls(planner, task, lagrangian=lagrangian, semantics="sound",
                    temperature=args.temperature, baseline="mean")
    optimiser = torch.optim.Adam(planner.decoder_parameters(), lr=args.lr)
    torch.manual_seed(seed)
    samples, curve, reached = 0, [], None
    while samples < args.budget:
        batch = sample_plan_batch(planner, planner.toy_world, args.batch, args.path_length_weight)
        out = planner_step(loss, optimiser, batch)
        samples += args.batch
        curve.append((samples, float(out["satisfaction"])))
        recent = [s for _, s in curve[-args.window:]]
        if reached is None and len(recent) == args.window and np.mean(recent) >= args.target:
            reached = samples
            break
    return {"reached": reached, "curve": curve, "lambda": float(loss.lagrangian.value)}


def main():
    args = parse_args()
    torch.set_num_threads(2)
    results = {name: [] for name in LOSSES}
    start = time.time()
    jobs = [(name, seed) for name in LOSSES for seed in range(args.seeds)]
    for name, seed in tqdm(jobs, desc="runs"):
        results[name].append(run(LOSSES[name], seed, args))
    elapsed = time.time() - start

    def summary(runs):
        got = [r["reached"] if r["reached"] is not None else np.nan for r in runs]
        failed = sum(np.isnan(got))
        # A run that never reached the target counts at the budget: the mean is then a lower bound.
        censored = [args.budget if np.isnan(g) else g for g in got]
        return float(np.mean(censored)), float(np.std(censored)), failed

    print(f"\nToy: planner alone, Loop task, horizon {args.horizon}, batch {args.batch}, "
          f"target satisfaction {args.target:.0%} over {args.window} batches, budget {args.budget} plans, "
          f"{args.seeds} seeds ({elapsed:.0f} s)")
    print(f"{'loss':<24} {'plans to target (mean +- std)':>32} {'runs not reaching':>18} {'ratio to ours':>14}")
    ours_mean = summary(results["ours (eq. 4)"])[0]
    for name, runs in results.items():
        mean, std, failed = summary(runs)
        bound = ">=" if failed else ""
        print(f"{name:<24} {bound + f'{mean:.0f} +- {std:.0f}':>32} {f'{failed}/{len(runs)}':>18} "
              f"{bound + f'{mean / ours_mean:.1f}x':>14}")

    fig, ax = plt.subplots(figsize=(7, 4))
    for (name, runs), colour in zip(results.items(), ("tab:blue", "tab:orange", "tab:green")):
        grid = np.arange(args.batch, args.budget + 1, args.batch)
        curves = []
        for r in runs:
            x, y = np.array(r["curve"]).T
            y = np.convolve(y, np.ones(args.window) / args.window, mode="full")[: len(y)]
            # A run stops at the target; hold its last value for the rest of the budget.
            curves.append(np.interp(grid, x, y, right=y[-1]))
        curves = np.array(curves)
        ax.plot(grid, curves.mean(0), color=colour, label=name)
        ax.fill_between(grid, curves.min(0), curves.max(0), color=colour, alpha=0.2)
    ax.axhline(args.target, color="k", ls="--", lw=0.8)
    ax.set_xlabel("sampled plans")
    ax.set_ylabel(f"satisfaction (exact, mean of {args.window} batches)")
    ax.set_title(f"Loop toy, {args.seeds} seeds (line: mean, band: min-max)")
    ax.legend(loc="lower right")
    args.plot.parent.mkdir(parents=True, exist_ok=True)
    fig.tight_layout()
    fig.savefig(args.plot, dpi=120)
    print(f"plot: {args.plot}")


if __name__ == "__main__":
    main()
