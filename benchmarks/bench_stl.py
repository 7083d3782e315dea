"""Benchmark of dscrl.stl robustness: forward + backward of the Loop spec (issue 2).

Workload: ``G[0,50](F[0,50] A & F[0,50] B & F[0,50] C) & G[0,100] ~O1 & G[0,100] ~O2`` with three
circle regions and two circle obstacles, B = 1024 paths of T = 100 steps (101 states), float32,
forward + backward. Prints trajectories per second for dscrl exact and sound (and logsumexp),
stlcg++ (``pip install stlcgpp``; batched with ``torch.vmap`` since its signals are [T, d]) and
rtamt (exact, offline, one trajectory at a time) when installed, the ratios, and checks that the
exact values agree.

Run:  python benchmarks/bench_stl.py            (add --threads N to pin torch's thread count)
"""

from __future__ import annotations

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).parent))
from timing import best_time  # noqa: E402  (the benchmarks' shared timer)

import argparse
import math
import time

import torch

from dscrl.stl import CirclePredicate, parse

REGIONS = {"A": ((-0.5, 0.4), 0.25), "B": ((0.5, 0.4), 0.25), "C": ((0.0, -0.45), 0.25)}
OBSTACLES = {"O1": ((0.0, 0.25), 0.15), "O2": ((0.6, -0.4), 0.15)}
SPEC = "G[0,50](F[0,50] A & F[0,50] B & F[0,50] C) & G[0,100] ~O1 & G[0,100] ~O2"
TEMPERATURE = 10.0


def make_paths(batch, horizon, seed=0):
    g = torch.Generator().manual_seed(seed)
    steps = (torch.rand(batch, horizon, 2, generator=g) - 0.5) * 0.3
    start = (torch.rand(batch, 1, 2, generator=g) - 0.5) * 2.0
    return torch.cat([start, start + steps.cumsum(1)], 1)


def bench_dscrl(paths, repeats):
    predicates = {n: CirclePredicate(c, r) for n, (c, r) in {**REGIONS, **OBSTACLES}.items()}
    phi = parse(SPEC, predicates=predicates)
    results = {}
    for name in ("exact", "sound", "logsumexp"):
        def step():
            path = paths.detach().requires_grad_(True)
            rho = phi.robustness(path, semantics=name, temperature=TEMPERATURE)
            rho.sum().backward()
            return rho.detach()

        seconds = best_time(step, repeats)
        results[name] = (paths.shape[0] / seconds, step())
    return results


def bench_stlcgpp(paths, repeats):
    try:
        from stlcgpp import formula as stl
    except ImportError:
        return None

    def circle(center, radius, inside):
        c = torch.tensor(center)
        if inside:
            return lambda s: radius - (s - c).norm(dim=-1)
        return lambda s: (s - c).norm(dim=-1) - radius

    atoms = {n: stl.GreaterThan(stl.Predicate(n, circle(c, r, True)), 0.0) for n, (c, r) in REGIONS.items()}
    avoid = [stl.GreaterThan(stl.Predicate(n, circle(c, r, False)), 0.0) for n, (c, r) in OBSTACLES.items()]
    visit = stl.And(stl.And(stl.Eventually(atoms["A"], [0, 50]), stl.Eventually(atoms["B"], [0, 50])),
                    stl.Eventually(atoms["C"], [0, 50]))
    formula = stl.And(stl.And(stl.Always(visit, [0, 50]), stl.Always(avoid[0], [0, 100])),
                      stl.Always(avoid[1], [0, 100]))
    results = {}
    for method in ("true", "softmax"):
        batched = torch.vmap(lambda s: formula.robustness(s, approx_method=method, temperature=TEMPERATURE))

        def step():
            path = paths.detach().requires_grad_(True)
            rho = batched(path)
            rho.sum().backward()
            return rho.detach()

        seconds = best_time(step, max(1, repeats // 3))
        results[method] = (paths.shape[0] / seconds, step())
    return results


def bench_rtamt(paths, count):
    try:
        import rtamt
    except ImportError:
        return None
    spec = rtamt.StlDiscreteTimeSpecification()
    spec.declare_var("x", "float")
    spec.declare_var("y", "float")

    def inside(c, r):
        return f"({r} - sqrt(pow(x - {c[0]}, 2) + pow(y - {c[1]}, 2)) >= 0)"

    def outside(c, r):
        return f"(sqrt(pow(x - {c[0]}, 2) + pow(y - {c[1]}, 2)) - {r} >= 0)"

    a, b, c = (inside(*REGIONS[n]) for n in "ABC")
    o1, o2 = (outside(*OBSTACLES[n]) for n in ("O1", "O2"))
    spec.spec = (f"(always[0:50]((eventually[0:50] {a}) and (eventually[0:50] {b}) and (eventually[0:50] {c})))"
                 f" and (always[0:100] {o1}) and (always[0:100] {o2})")
    spec.parse()
    times = list(range(paths.shape[1]))
    values = []
    start = time.perf_counter()
    for i in range(count):
        result = spec.evaluate({"time": times, "x": paths[i, :, 0].tolist(), "y": paths[i, :, 1].tolist()})
        values.append(result[0][1])
    seconds = time.perf_counter() - start
    return count / seconds, torch.tensor(values)


def main():
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--batch", type=int, default=1024)
    parser.add_argument("--horizon", type=int, default=100)
    parser.add_argument("--repeats", type=int, default=10)
    parser.add_argument("--rtamt-paths", type=int, default=64, help="paths rtamt evaluates (it is slow)")
    parser.add_argument("--threads", type=int, default=None)
    args = parser.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    paths = make_paths(args.batch, args.horizon)
    print(f"workload: {SPEC}\nB={args.batch}, T={args.horizon}, float32, forward+backward, "
          f"torch {torch.__version__}, {torch.get_num_threads()} threads, temperature {TEMPERATURE}")

    ours = bench_dscrl(paths, args.repeats)
    for name, (rate, _) in ours.items():
        print(f"dscrl {name:<10} {rate:12.0f} trajectories/s")
    exact = ours["exact"][1]
    sound = ours["sound"][1]
    print(f"sound <= exact on every path: {bool((sound <= exact + 1e-5).all())}; "
          f"mean exact - sound = {(exact - sound).mean().item():.4f} m")

    peers = bench_stlcgpp(paths, args.repeats)
    if peers is None:
        print("stlcg++ not installed (pip install stlcgpp): no ratio")
    else:
        for method, (rate, _) in peers.items():
            print(f"stlcg++ {method:<8} {rate:12.0f} trajectories/s")
        agree = (peers["true"][1] - exact).abs().max().item()
        print(f"exact values: max |dscrl - stlcg++| = {agree:.2e}")
        print(f"RATIO dscrl sound / stlcg++ softmax = {ours['sound'][0] / peers['softmax'][0]:.1f}x "
              f"(target >= 100x)")
        print(f"RATIO dscrl exact / stlcg++ true    = {ours['exact'][0] / peers['true'][0]:.1f}x")

    rt = bench_rtamt(paths, min(args.rtamt_paths, args.batch))
    if rt is None:
        print("rtamt not installed (pip install rtamt): no ratio")
    else:
        rate, values = rt
        agree = (values - exact[: len(values)].double()).abs().max().item()
        print(f"rtamt exact      {rate:12.0f} trajectories/s (one at a time)")
        print(f"exact values: max |dscrl - rtamt| = {agree:.2e} over {len(values)} paths")
        print(f"RATIO dscrl exact / rtamt = {ours['exact'][0] / rate:.1f}x (target >= 100x)")
    if not math.isfinite(exact.sum().item()):
        raise SystemExit("non-finite robustness")


if __name__ == "__main__":
    main()
