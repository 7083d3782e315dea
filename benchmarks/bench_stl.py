"""Benchmark of dscrl.stl robustness: forward + backward of the Loop spec (issues 2 and 32).

Workload: ``G[0,50](F[0,50] A & F[0,50] B & F[0,50] C) & G[0,100] ~O1 & G[0,100] ~O2`` with three
circle regions and two circle obstacles, B = 1024 paths of T = 100 steps (101 states), float32,
forward + backward. Prints trajectories per second for dscrl (exact, sound, logsumexp, and the
agm / dgmsr / cumulative semantics), and, from the same run, the peers that are installed:
stlcg++ (``pip install stlcgpp``; batched with ``torch.vmap`` since its signals are [T, d]),
stljax (``pip install jax stljax``; ``jax.jit`` of ``jax.value_and_grad`` of a ``jax.vmap``) and
rtamt (exact, offline, one trajectory at a time), the ratios, and checks that the exact values
agree. Then the machine's arithmetic rate and memory bandwidth on the same threads, the
workload's floor from them, and how far dscrl exact is above it.

Run:  python benchmarks/bench_stl.py --threads 1
      python benchmarks/bench_stl.py --device cuda --batch 65536      (dscrl only; peers stay on CPU)
Peers are optional and never dscrl dependencies.
"""

from __future__ import annotations

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).parent))
from timing import add_malloc_option, apply_malloc, best_time  # noqa: E402  (what the benchmarks share)

import argparse
import math
import os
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


def _sync(device):
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def dscrl_steps(paths, names=("exact", "sound", "logsumexp", "agm", "dgmsr", "cumulative")):
    """One forward + backward of a batch under each semantics: name -> step() -> robustness [B]."""
    predicates = {n: CirclePredicate(c, r) for n, (c, r) in {**REGIONS, **OBSTACLES}.items()}
    phi = parse(SPEC, predicates=predicates)
    steps = {}
    for name in names:
        def step(name=name):
            path = paths.detach().requires_grad_(True)
            rho = phi.robustness(path, semantics=name, temperature=TEMPERATURE)
            rho.sum().backward()
            _sync(paths.device)
            return rho.detach()

        steps[f"dscrl {name}"] = step
    return steps


def interleaved_rates(steps, rounds, batch, settle=0.0, block=0.0):
    """Trajectories per second of each step: the best of ``rounds`` rounds, each round timing
    every step once in turn (after one warm-up call each), so that a slow or fast phase of a
    shared machine hits all of them alike. A timed sample is ``n`` back-to-back calls of one
    step, ``n`` chosen from the warm-up so that a sample lasts about ``block`` seconds (``n = 1``
    when ``block`` is 0): the throughput a training loop sees, which calls the step again and
    again; a single call after a pause also pays for caches the pause let go cold, which weighs
    most on the fastest steps. Each sample starts ``settle`` seconds after the previous one ends:
    the work a step leaves running in the background (JAX frees its buffers on its own threads
    for about 0.2 s after a stljax step) then lands in its own samples, not in the next step's.
    Returns label -> (rate, output of the last call, rate by CPU time, n): the CPU time is the
    process's (every thread's) during the sample, which leaves out the time the scheduler gave
    to other processes on a shared machine."""
    outputs, calls = {}, {}
    for label, step in steps.items():
        start = time.perf_counter()
        outputs[label] = step()
        calls[label] = max(1, math.ceil(block / max(time.perf_counter() - start, 1e-9))) if block > 0 else 1
    best = {label: math.inf for label in steps}
    best_cpu = {label: math.inf for label in steps}
    for _ in range(rounds):
        for label, step in steps.items():
            time.sleep(settle)
            start, start_cpu = time.perf_counter(), time.process_time()
            for _ in range(calls[label]):
                outputs[label] = step()
            best[label] = min(best[label], (time.perf_counter() - start) / calls[label])
            best_cpu[label] = min(best_cpu[label], (time.process_time() - start_cpu) / calls[label])
    return {label: (batch / best[label], outputs[label], batch / max(best_cpu[label], 1e-9), calls[label])
            for label in steps}


def stlcgpp_steps(paths):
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
    steps = {}
    for method in ("true", "softmax"):
        batched = torch.vmap(lambda s, method=method: formula.robustness(s, approx_method=method,
                                                                         temperature=TEMPERATURE))

        def step(batched=batched):
            path = paths.detach().requires_grad_(True)
            rho = batched(path)
            rho.sum().backward()
            return rho.detach()

        steps[f"stlcg++ {method}"] = step
    return steps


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


def stljax_steps(paths, threads):
    """stljax (JAX): ``jit(value_and_grad(vmap(robustness)))``, ``approx_method`` true and logsumexp."""
    if threads == 1:  # before jax is imported: one XLA CPU thread
        os.environ.setdefault("XLA_FLAGS", "--xla_cpu_multi_thread_eigen=false intra_op_parallelism_threads=1")
    try:
        import jax
        import jax.numpy as jnp
        from stljax.formula import Always, And, Eventually, Predicate
    except ImportError:
        return None
    import numpy as np

    def circle(center, radius, inside):
        c = jnp.asarray(center)
        if inside:
            return lambda s: radius - jnp.linalg.norm(s - c, axis=-1)
        return lambda s: jnp.linalg.norm(s - c, axis=-1) - radius

    atoms = {n: Predicate(n, circle(c, r, True)) > 0.0 for n, (c, r) in REGIONS.items()}
    avoid = [Predicate(n, circle(c, r, False)) > 0.0 for n, (c, r) in OBSTACLES.items()]
    visit = And(And(Eventually(atoms["A"], interval=[0, 50]), Eventually(atoms["B"], interval=[0, 50])),
                Eventually(atoms["C"], interval=[0, 50]))
    formula = And(And(Always(visit, interval=[0, 50]), Always(avoid[0], interval=[0, 100])),
                  Always(avoid[1], interval=[0, 100]))
    signals = jnp.asarray(np.asarray(paths.detach().cpu()))
    steps = {}
    for method in ("true", "logsumexp"):
        def loss(batch, method=method):
            rho = jax.vmap(lambda s: formula.robustness(s, approx_method=method, temperature=TEMPERATURE))(batch)
            return rho.sum(), rho

        compiled = jax.jit(jax.value_and_grad(loss, has_aux=True))

        def step(compiled=compiled):
            (_, rho), grad = compiled(signals)
            grad.block_until_ready()
            return torch.from_numpy(np.array(rho))

        steps[f"stljax {method}"] = step
    return steps


def machine_floor(threads):
    """This machine's arithmetic rate (float32 matmul) and memory bandwidth (a 64 MB copy) on the
    threads in use, and the Loop workload's floor from them (see docs/stl.md for the counts)."""
    a = torch.randn(1024, 1024)
    seconds = best_time(lambda: a @ a, 5)
    flops = 2 * 1024 ** 3 / seconds
    big = torch.empty(16 * 1024 * 1024)
    out = torch.empty_like(big)
    seconds = best_time(lambda: out.copy_(big), 5)
    bandwidth = 2 * big.numel() * 4 / seconds  # bytes read + written
    return flops, bandwidth


def loop_workload_counts(batch, horizon):
    """Least arithmetic and memory traffic of the Loop spec's robustness + gradient, per batch.

    Arithmetic: 5 circle predicates at every state (2 subtractions, 2 multiplications, an
    addition, a square root, a subtraction: 7 operations), three sliding maxima of width 51 for 51
    outputs by van Herk / Gil-Werman (3 comparisons per state), a minimum over 3 and over 51
    outputs, two minima over all states; the gradient of exact robustness is the gradient of one
    predicate at one state per path (about 10 operations). Traffic: read the path once and write
    its gradient once (float32), everything else can stay in cache.
    """
    states = batch * (horizon + 1)
    ops = states * (5 * 7 + 3 * 3 + 2) + batch * (51 * 4 + 10)
    traffic = 2 * states * 2 * 4
    return ops, traffic


def main():
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--batch", type=int, default=1024, help="paths per batch (up to 65,536 on a GPU)")
    parser.add_argument("--horizon", type=int, default=100)
    parser.add_argument("--repeats", type=int, default=8, help="interleaved timing rounds")
    parser.add_argument("--settle", type=float, default=0.5,
                        help="seconds of pause before each timed sample (see interleaved_rates)")
    parser.add_argument("--block", type=float, default=0.05,
                        help="seconds of back-to-back calls per timed sample (0: one call after each pause; "
                             "see interleaved_rates)")
    parser.add_argument("--rtamt-paths", type=int, default=64, help="paths rtamt evaluates (it is slow)")
    parser.add_argument("--threads", type=int, default=None, help="torch (and XLA) threads; default torch's")
    parser.add_argument("--device", default="cpu", help="cpu or cuda (peers run on the CPU only)")
    parser.add_argument("--no-peers", action="store_true", help="dscrl alone")
    add_malloc_option(parser, "the dscrl commands do")
    args = parser.parse_args()
    if args.batch < 1 or args.horizon < 100:
        raise SystemExit("--batch must be >= 1 and --horizon >= 100 (the Loop spec reads 101 states)")
    device = torch.device(args.device)
    if device.type == "cuda" and not torch.cuda.is_available():
        raise SystemExit("--device cuda: no CUDA device is visible to torch")
    if args.threads:
        torch.set_num_threads(args.threads)
    threads = torch.get_num_threads()
    malloc = apply_malloc(args.malloc)
    paths = make_paths(args.batch, args.horizon).to(device)
    name = torch.cuda.get_device_name(device) if device.type == "cuda" else f"CPU, {threads} threads"
    print(f"workload: {SPEC}\nB={args.batch}, T={args.horizon}, float32, forward+backward, "
          f"torch {torch.__version__}, {name}, temperature {TEMPERATURE}, "
          f"malloc: {malloc}")

    steps = dscrl_steps(paths)
    missing = []
    if not args.no_peers and device.type == "cpu":
        for label, build in (("stlcg++ (pip install stlcgpp)", lambda: stlcgpp_steps(paths)),
                             ("stljax (pip install jax stljax)", lambda: stljax_steps(paths, threads))):
            peer = build()
            if peer is None:
                missing.append(label)
            else:
                steps.update(peer)
    sample = f"{args.block} s of back-to-back calls" if args.block > 0 else "one call"
    print(f"timing: best of {args.repeats} interleaved rounds (every implementation once per round, "
          f"a sample = {sample}, {args.settle} s after the previous sample)")
    rates = interleaved_rates(steps, args.repeats, args.batch, args.settle, args.block)
    ours = {label.split(" ", 1)[1]: value for label, value in rates.items() if label.startswith("dscrl ")}
    for label, (rate, _, cpu_rate, calls) in rates.items():
        print(f"{label:<20} {rate:12.0f} trajectories/s   ({cpu_rate:10.0f} by CPU time; {calls} calls per sample)")
    for label in missing:
        print(f"{label} not installed: no ratio")
    exact = ours["exact"][1].cpu()
    sound = ours["sound"][1].cpu()
    print(f"sound <= exact on every path: {bool((sound <= exact + 1e-5).all())}; "
          f"mean exact - sound = {(exact - sound).mean().item():.4f} m")
    for key in ("agm", "dgmsr", "cumulative"):
        agree = (torch.sign(ours[key][1].cpu()) == torch.sign(exact)).float().mean().item()
        print(f"sign of {key} = sign of exact on {100 * agree:.1f}% of paths")
    if "stlcg++ true" in rates:
        agree = (rates["stlcg++ true"][1] - exact).abs().max().item()
        print(f"exact values: max |dscrl - stlcg++| = {agree:.2e}")
        print(f"RATIO dscrl exact / stlcg++ true    = {ours['exact'][0] / rates['stlcg++ true'][0]:.1f}x (target >= 300x)")
        print(f"RATIO dscrl sound / stlcg++ softmax = {ours['sound'][0] / rates['stlcg++ softmax'][0]:.1f}x (target >= 300x)")
        print(f"  by CPU time: exact / true {ours['exact'][2] / rates['stlcg++ true'][2]:.1f}x, "
              f"sound / softmax {ours['sound'][2] / rates['stlcg++ softmax'][2]:.1f}x")
    if "stljax true" in rates:
        agree = (rates["stljax true"][1].to(exact.dtype) - exact).abs().max().item()
        print(f"exact values: max |dscrl - stljax| = {agree:.2e}")
        print(f"RATIO dscrl exact / stljax true          = {ours['exact'][0] / rates['stljax true'][0]:.1f}x (target >= 40x)")
        print(f"RATIO dscrl logsumexp / stljax logsumexp = {ours['logsumexp'][0] / rates['stljax logsumexp'][0]:.1f}x (target >= 40x)")
        print(f"  by CPU time: exact / true {ours['exact'][2] / rates['stljax true'][2]:.1f}x, "
              f"logsumexp / logsumexp {ours['logsumexp'][2] / rates['stljax logsumexp'][2]:.1f}x")
    if not args.no_peers and device.type == "cpu":
        rt = bench_rtamt(paths, min(args.rtamt_paths, args.batch))
        if rt is None:
            print("rtamt not installed (pip install rtamt): no ratio")
        else:
            rate, values = rt
            agree = (values - exact[: len(values)].double()).abs().max().item()
            print(f"rtamt exact      {rate:12.0f} trajectories/s (one at a time)")
            print(f"exact values: max |dscrl - rtamt| = {agree:.2e} over {len(values)} paths")
            print(f"RATIO dscrl exact / rtamt = {ours['exact'][0] / rate:.1f}x (target >= 100x)")
    if device.type == "cpu":
        flops, bandwidth = machine_floor(threads)
        ops, traffic = loop_workload_counts(args.batch, args.horizon)
        floor = max(ops / flops, traffic / bandwidth)
        ours_s = args.batch / ours["exact"][0]
        print(f"machine: {flops / 1e9:.1f} GFLOP/s (float32 matmul), {bandwidth / 1e9:.1f} GB/s (copy) on {threads} threads")
        print(f"floor: {ops / 1e6:.2f} M operations -> {1e3 * ops / flops:.3f} ms, {traffic / 1e6:.2f} MB -> "
              f"{1e3 * traffic / bandwidth:.3f} ms; dscrl exact {1e3 * ours_s:.2f} ms = {ours_s / floor:.0f}x the floor")
    if not math.isfinite(exact.sum().item()):
        raise SystemExit("non-finite robustness")


if __name__ == "__main__":
    main()
