"""Scaling of dscrl.stl robustness: time per path against the horizon T and against formula size.

Three sweeps, forward + backward, float32, exact semantics (``--semantics`` for another):

* every operator, the full trace (every step 0..T) of ``F[0,10] A``, ``G[0,10] A``,
  ``A U[0,10] B``, ``A & B | C``, ``X ~A`` and the unbounded ``F A`` and ``A U B`` (whose window
  grows with T: ``O(T log T)``), for T = 25 .. 1000;
* the five task templates of dscrl.tasks (windows grow with T), robustness at step 0;
* nested random formulas of depth 1 .. 8 (windows [a, a + 10], Until included) at T = 100.

Prints a table, the exponent k of time ~ T^k fitted over the whole T sweep and over T >= 200
(1 = linear; at small T the per-call overhead, the same at every T, pulls k below 1), writes the
rows to ``--csv`` and a plot to ``--plot``.

Run:  python benchmarks/bench_stl_scaling.py --threads 1 --plot docs/stl_scaling.png
      python benchmarks/bench_stl_scaling.py --device cuda --batch 65536
"""

from __future__ import annotations

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).parent))
from timing import best_time  # noqa: E402  (the benchmarks' shared timer)

import argparse
import csv
import math
import random

import torch

from dscrl.stl import (
    Always, And, Atom, CirclePredicate, Eventually, Next, Not, Or, SDFPredicate, Until, parse,
)
from dscrl.tasks import TASK_NAMES, make_task

HORIZONS = (25, 50, 100, 200, 400, 1000, 2000)
LARGE_T = 200  # from here on per-element work, not per-call overhead, sets the time
PREDICATES = {"A": CirclePredicate((-0.3, 0.2), 0.3), "B": CirclePredicate((0.3, 0.2), 0.3),
              "C": CirclePredicate((0.0, -0.3), 0.3), "D": CirclePredicate((0.4, -0.4), 0.2)}
OPERATORS = ("F[0,10] A", "G[0,10] A", "A U[0,10] B", "A & B | C", "X ~A", "F A", "A U B")


def make_paths(batch, horizon, device, seed=0):
    g = torch.Generator().manual_seed(seed)
    steps = (torch.rand(batch, horizon, 2, generator=g) - 0.5) * 0.3
    start = (torch.rand(batch, 1, 2, generator=g) - 0.5) * 2.0
    return torch.cat([start, start + steps.cumsum(1)], 1).clamp(-1.5, 1.5).to(device)


def random_formula(depth, rng):
    """A formula of exactly ``depth`` nested operators (windows of width 11)."""
    if depth == 0:
        return Atom(rng.choice("ABCD"))
    kind = rng.choice(["and", "or", "not", "next", "F", "G", "U"])
    inner = random_formula(depth - 1, rng)
    other = random_formula(rng.randint(0, depth - 1), rng)
    a = rng.randint(0, 3)
    return {"and": lambda: And(inner, other), "or": lambda: Or(inner, other), "not": lambda: Not(inner),
            "next": lambda: Next(inner), "F": lambda: Eventually(inner, a, a + 10),
            "G": lambda: Always(inner, a, a + 10), "U": lambda: Until(inner, other, a, a + 10)}[kind]()


def seconds_per_path(phi, paths, semantics, full_trace, repeats, predicates):
    device = paths.device

    def step():
        path = paths.detach().requires_grad_(True)
        if full_trace:
            out = phi.trace(path, semantics=semantics, predicates=predicates)
        else:
            out = phi.robustness(path, semantics=semantics, predicates=predicates)
        out.sum().backward()
        if device.type == "cuda":
            torch.cuda.synchronize(device)

    return best_time(step, repeats) / paths.shape[0]


def exponent(horizons, times):
    """Least-squares slope of log(time) against log(T)."""
    xs, ys = [math.log(h) for h in horizons], [math.log(t) for t in times]
    mx, my = sum(xs) / len(xs), sum(ys) / len(ys)
    return sum((x - mx) * (y - my) for x, y in zip(xs, ys)) / sum((x - mx) ** 2 for x in xs)


def main():
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--batch", type=int, default=256)
    parser.add_argument("--repeats", type=int, default=7)
    parser.add_argument("--semantics", default="exact")
    parser.add_argument("--threads", type=int, default=None)
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--csv", default=None, help="write the rows here")
    parser.add_argument("--plot", default=None, help="write a PNG plot here")
    args = parser.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    device = torch.device(args.device)
    if device.type == "cuda" and not torch.cuda.is_available():
        raise SystemExit("--device cuda: no CUDA device is visible to torch")
    where = torch.cuda.get_device_name(device) if device.type == "cuda" else f"CPU, {torch.get_num_threads()} threads"
    print(f"dscrl.stl scaling: B={args.batch}, float32, forward+backward, {args.semantics}, "
          f"torch {torch.__version__}, {where}")
    avoid = SDFPredicate(lambda q: (q - torch.tensor([0.0, 0.9], dtype=q.dtype, device=q.device)).norm(dim=-1) - 0.2)
    rows = []

    series = {}
    for text in OPERATORS:
        phi = parse(text)
        series[f"trace of {text}"] = [
            seconds_per_path(phi, make_paths(args.batch, T, device), args.semantics, True, args.repeats, PREDICATES)
            for T in HORIZONS]
    for name in TASK_NAMES:
        times = []
        for T in HORIZONS:
            task = make_task(name, horizon=T)
            times.append(seconds_per_path(task.formula, make_paths(args.batch, T, device), args.semantics, False,
                                          args.repeats, {"avoid": avoid}))
        series[f"task {name} (robustness)"] = times
    large = [i for i, T in enumerate(HORIZONS) if T >= LARGE_T]
    print(f"\n| formula | {' | '.join(f'T={T}' for T in HORIZONS)} | k, all T | k, T >= {LARGE_T} |")
    print("|---|" + "---|" * len(HORIZONS) + "---|---|")
    for label, times in series.items():
        k = exponent(HORIZONS, times)
        k_large = exponent([HORIZONS[i] for i in large], [times[i] for i in large])
        cell = label.replace("|", "\\|")  # a markdown table cell
        print(f"| {cell} | {' | '.join(f'{1e6 * t:.2f}' for t in times)} | {k:.2f} | {k_large:.2f} |")
        rows += [{"sweep": "horizon", "formula": label, "T": T, "depth": "", "us_per_path": 1e6 * t}
                 for T, t in zip(HORIZONS, times)]
    print("(microseconds per path)")

    rng = random.Random(0)
    depths, depth_times = list(range(1, 9)), []
    paths = make_paths(args.batch, 100, device)
    for depth in depths:
        formulas = [random_formula(depth, rng) for _ in range(5)]
        times = [seconds_per_path(phi, paths, args.semantics, False, args.repeats, PREDICATES) for phi in formulas]
        depth_times.append(sum(times) / len(times))
        rows.append({"sweep": "depth", "formula": "random (mean of 5)", "T": 100, "depth": depth,
                     "us_per_path": 1e6 * depth_times[-1]})
    print(f"\n| depth | {' | '.join(map(str, depths))} |\n|---|" + "---|" * len(depths))
    print(f"| us per path, T=100 (mean of 5 random formulas) | {' | '.join(f'{1e6 * t:.2f}' for t in depth_times)} |")

    if args.csv:
        with open(args.csv, "w", newline="") as handle:
            writer = csv.DictWriter(handle, fieldnames=list(rows[0]))
            writer.writeheader()
            writer.writerows(rows)
    if args.plot:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        fig, (left, right) = plt.subplots(1, 2, figsize=(12, 4.8), gridspec_kw={"width_ratios": [2, 1]})
        colours = plt.get_cmap("tab20")
        for i, (label, times) in enumerate(series.items()):  # operators solid, tasks dashed
            left.loglog(HORIZONS, [1e6 * t for t in times], marker="o", color=colours(i % 20),
                        linestyle="--" if label.startswith("task") else "-", label=label)
        ref = series["trace of F[0,10] A"]
        left.loglog(HORIZONS, [1e6 * ref[0] * T / HORIZONS[0] for T in HORIZONS], "k:", lw=1.5, label="linear in T")
        left.set_xlabel("horizon T (path steps)")
        left.set_ylabel("time per path, forward + backward (µs)")
        left.set_title("dscrl.stl: time per path against the horizon")
        left.legend(fontsize=7)
        right.plot(depths, [1e6 * t for t in depth_times], marker="o", label="random formulas, T = 100")
        right.set_xlabel("operator nesting depth")
        right.set_ylabel("time per path, forward + backward (µs)")
        right.set_title("against formula size")
        right.legend(fontsize=8)
        fig.suptitle(f"{args.semantics} semantics, B = {args.batch}, float32, {where}", fontsize=9)
        fig.tight_layout()
        fig.savefig(args.plot, dpi=110)
        print(f"plot written to {args.plot}")


if __name__ == "__main__":
    main()
