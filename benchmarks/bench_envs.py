"""Benchmark of the batched TurtleBot3 env: environment steps per second with random actions, LiDAR on.

Run (a quiet machine, two cores):

    python benchmarks/bench_envs.py                   # num_envs = 1, 64, 1024, 4096
    python benchmarks/bench_envs.py --threads 1 --num-envs 4096

For every batch size it prints steps/s (robots x steps per second) of three paths:

* ``_step``: the env's own step function on a prepared tensordict (physics + LiDAR + flags);
* ``step_and_maybe_reset``: torchrl's public step with auto-reset, as a collector drives it;
* ``rollout``: ``env.rollout(T, break_when_any_done=False)``, which also stacks the trajectory;

plus the public step behind the LiDAR collision monitor (``CollisionMonitor``, and with ``steer=True``; a safety filter on
the action), the per-step latency at one robot and, as the reference the issue names, the LiDAR alone
against a plain sphere-tracing cast (12 ``grid_sample`` iterations on the SDF) at the same batch.
No peer simulator of this robot is installed, so that sketch is the comparison figure.
"""

from __future__ import annotations

import argparse
import time

import torch
from tensordict import TensorDict


def timed(fn, steps: int, warmup: int = 3) -> float:
    for _ in range(warmup):
        fn()
    start = time.perf_counter()
    for _ in range(steps):
        fn()
    return (time.perf_counter() - start) / steps


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--num-envs", type=int, nargs="+", default=[1, 64, 1024, 4096])
    parser.add_argument("--steps", type=int, default=100)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--num-maps", type=int, default=64)
    parser.add_argument("--robot", choices=("turtlebot3", "doggo"), default="turtlebot3",
                        help="doggo runs benchmarks/bench_doggo.py (Doggo against torchrl's MuJoCo Ant)")
    args, rest = parser.parse_known_args()
    if args.robot == "doggo":
        import importlib.util
        from pathlib import Path

        spec = importlib.util.spec_from_file_location("bench_doggo", Path(__file__).with_name("bench_doggo.py"))
        bench_doggo = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(bench_doggo)
        return bench_doggo.main(rest)
    if rest:
        parser.error(f"unrecognized arguments: {' '.join(rest)}")
    torch.set_num_threads(args.threads)
    from torchrl.envs import TransformedEnv

    from dscrl.envs.collision_monitor import CollisionMonitor
    from dscrl.envs.lidar import sphere_trace_ranges
    from dscrl.envs.turtlebot import TurtleBotEnv, default_map_pool

    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads, {args.num_maps} maps, LiDAR 36 beams")
    start = time.perf_counter()
    pool = default_map_pool("turtlebot3", num_maps=args.num_maps, seed=0)
    TurtleBotEnv(num_envs=1, map_pool=pool)  # builds and caches the LiDAR table
    print(f"pool + LiDAR table build: {time.perf_counter() - start:.1f} s")
    header = f"{'num_envs':>8} | {'_step /s':>12} | {'step_and_maybe_reset /s':>24} | {'monitored /s':>12} | {'steered /s':>12} | {'rollout /s':>12} | {'LiDAR table':>12} | {'LiDAR grid_sample x12':>22} | ratio"
    print(header)
    print("-" * len(header))
    for n in args.num_envs:
        env = TurtleBotEnv(num_envs=n, map_pool=pool, include_map=False, seed=0)
        env.reset()
        actions = torch.rand(n, 2) * 2 - 1
        raw_in = TensorDict({"action": actions, "goal": env.goal.clone()}, [n])
        raw = timed(lambda: env._step(raw_in), args.steps)

        state = {"td": env.reset()}

        def public_step():
            state["td"].set("action", torch.rand(n, 2) * 2 - 1)
            _, state["td"] = env.step_and_maybe_reset(state["td"])

        public = timed(public_step, args.steps)
        monitored_env = TransformedEnv(env, CollisionMonitor())
        state["td"] = monitored_env.reset()

        def monitored_step():
            state["td"].set("action", torch.rand(n, 2) * 2 - 1)
            _, state["td"] = monitored_env.step_and_maybe_reset(state["td"])

        monitored = timed(monitored_step, args.steps)
        monitored_env = TransformedEnv(env, CollisionMonitor(steer=True))  # also turns: 81 candidate commands
        state["td"] = monitored_env.reset()
        steered = timed(monitored_step, args.steps)
        rollout_steps = max(args.steps // 2, 10)
        start = time.perf_counter()
        env.rollout(rollout_steps, break_when_any_done=False)
        rollout = (time.perf_counter() - start) / rollout_steps

        pose = env.pose
        table = timed(lambda: env.lidar_ranges(), args.steps)
        trace = timed(lambda: sphere_trace_ranges(env.maps.sdf, env.maps.extent, env.maps.map_index, pose[:, :2], pose[:, 2], iterations=12),
                      max(args.steps // 5, 5))
        print(f"{n:>8} | {n / raw:>12,.0f} | {n / public:>24,.0f} | {n / monitored:>12,.0f} | {n / steered:>12,.0f} | {n / rollout:>12,.0f} | {n / table:>12,.0f} | {n / trace:>22,.0f} | {trace / table:5.1f}x")
        if n == 1:
            print(f"{'':>8}   latency at 1 robot: _step {raw * 1e3:.3f} ms, step_and_maybe_reset {public * 1e3:.3f} ms")
    if 4096 in args.num_envs:
        env = TurtleBotEnv(num_envs=4096, map_pool=pool, include_map=True, seed=0)
        state = {"td": env.reset()}

        def step_with_maps():
            state["td"].set("action", torch.rand(4096, 2) * 2 - 1)
            _, state["td"] = env.step_and_maybe_reset(state["td"])

        with_maps = timed(step_with_maps, max(args.steps // 5, 5))
        print(f"4096 robots with the [N, 224, 224] map entries in every step: {4096 / with_maps:,.0f} steps/s")


if __name__ == "__main__":
    main()
