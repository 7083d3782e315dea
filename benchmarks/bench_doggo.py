"""Benchmark: Doggo env steps per second (issue 5), with torchrl's own MuJoCo Ant as the reference.

Run:  python benchmarks/bench_doggo.py [--steps 200] [--num-envs 1 16 64] [--threads 2]

For each ``num_envs`` it prints, on the same machine and in the same run:

* ``raw``: ``mujoco.rollout`` alone on the same compiled map models, frame skip 10, no LiDAR, no
  torch: the ceiling the env can reach;
* ``env``: ``DoggoEnv.step`` + ``step_mdp`` with random actions, LiDAR on, map entries on, no
  resets (robots keep stepping after a termination);
* ``env+resets``: ``env.step_and_maybe_reset`` (what torchrl's collectors call), so every robot
  that terminates is reset onto a new map (collisions are frequent under random actions), map
  entries on (224 x 224); ``no map``: the same with ``include_map=False``;
* ``ant``: torchrl's ``AntEnv(backend="mujoco")`` rollout with random actions (frame skip 5), the
  issue's reference (about 990 steps/s for one env on the quiet 2-core machine).

With ``--training`` it also times the controller's training loop as it runs: ``PlanFollowCollector``
batches of the Doggo behind ``TrotGait`` with the goal-conditioned gait actor in the loop
(``make_gait_modules``, random subgoals), and splits each batch's wall clock into physics
(``mujoco.rollout``), LiDAR (``mj_multiRay``), policy (the actor's forward) and the rest (the
collector, the env's torch side, the gait transform, subgoal drawing and resets).

An env step is one robot advanced by one control period (0.1 s = 10 physics steps for Doggo).
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).parent))
from timing import add_malloc_option, apply_malloc  # noqa: E402  (what the benchmarks share)


def doggo_figures(num_envs: int, steps: int, threads: int, pool) -> dict:
    from torchrl.envs.utils import step_mdp

    from dscrl.envs.doggo import DoggoEnv

    out = {}
    env = DoggoEnv(num_envs=num_envs, map_pool=pool, seed=0, max_episode_steps=None, num_threads=threads)
    td = env.reset()
    generator = torch.Generator().manual_seed(0)
    actions = torch.rand(steps, num_envs, 12, generator=generator) * 2 - 1
    for k in range(5):  # warm-up
        td = step_mdp(env.step(td.set("action", actions[k])))
    start = time.perf_counter()
    for k in range(steps):
        td = step_mdp(env.step(td.set("action", actions[k])))
    out["env"] = steps * num_envs / (time.perf_counter() - start)

    # Raw physics on the same models and states: the ceiling.
    state = env._state.copy()
    control = np.repeat(actions[0].double().numpy()[:, None, :], env.frame_skip, axis=1)
    state_out, sensor_out = env._state_out, env._sensor_out
    start = time.perf_counter()
    for k in range(steps):
        control[:] = actions[k].double().numpy()[:, None, :]
        env._rollout.rollout(
            env._robot_models, env._thread_data, state, control,
            nstep=env.frame_skip, state=state_out, sensordata=sensor_out, skip_checks=True,
        )
        state[:] = state_out[:, -1]
    out["raw"] = steps * num_envs / (time.perf_counter() - start)
    env.close()

    # With resets, as a collector steps: step_and_maybe_reset resets the robots that are done.
    for include_map in (True, False):
        env = DoggoEnv(num_envs=num_envs, map_pool=pool, seed=0, num_threads=threads, include_map=include_map)
        td = env.reset()
        resets = 0
        for k in range(5):
            _, td = env.step_and_maybe_reset(td.set("action", actions[k]))
        start = time.perf_counter()
        for k in range(steps):
            transition, td = env.step_and_maybe_reset(td.set("action", actions[k]))
            resets += int(transition["next", "done"].sum())
        out["env+resets" if include_map else "env+resets, no map"] = steps * num_envs / (time.perf_counter() - start)
        out["resets"] = resets
        env.close()
    return out


class _Stopwatch:
    """Seconds spent inside wrapped callables, per name."""

    def __init__(self):
        self.seconds = {}

    def wrap(self, name: str, function):
        def timed(*args, **kwargs):
            start = time.perf_counter()
            try:
                return function(*args, **kwargs)
            finally:
                self.seconds[name] = self.seconds.get(name, 0.0) + time.perf_counter() - start
        return timed


def training_loop_figures(num_envs: int, steps: int, batches: int, threads: int, pool, goal_clearance: float = 0.165,
                          subgoals: int = 80, subgoal_budget: int = 40) -> dict:
    """Env steps/s of the controller's collection loop (policy in the loop) and where its time goes."""
    from torchrl.envs import TransformedEnv

    from dscrl.collectors import PlanFollowCollector, RandomSubgoals
    from dscrl.envs.doggo import DoggoEnv
    from dscrl.planner.gait import TrotGait, make_gait_modules

    base = DoggoEnv(num_envs=num_envs, map_pool=pool, terminate_on_goal=False, max_episode_steps=None,
                    include_map=False, seed=0, num_threads=threads)
    env = TransformedEnv(base, TrotGait(2.0, base.control_period))
    actor, _, _ = make_gait_modules(74, 3, lidar=base.lidar_block)
    watch = _Stopwatch()
    base._rollout.rollout = watch.wrap("physics", base._rollout.rollout)
    base._lidar = watch.wrap("lidar", base._lidar)
    policy_start = {}
    actor.register_forward_pre_hook(lambda *_: policy_start.__setitem__("t", time.perf_counter()))
    actor.register_forward_hook(lambda *_: watch.seconds.__setitem__(
        "policy", watch.seconds.get("policy", 0.0) + time.perf_counter() - policy_start["t"]))
    collector = PlanFollowCollector(env, RandomSubgoals(subgoals, 0.2, goal_clearance,
                                                        generator=torch.Generator().manual_seed(0), segment_checks=4),
                                    actor, frames_per_batch=num_envs * steps, total_frames=-1,
                                    subgoal_budget=subgoal_budget)
    iterator = iter(collector)
    next(iterator)  # warm-up batch: first resets, lazy set-up
    watch.seconds.clear()
    start = time.perf_counter()
    for _ in range(batches):
        next(iterator)
    total = time.perf_counter() - start
    collector.shutdown()
    frames = batches * num_envs * steps
    parts = {name: watch.seconds.get(name, 0.0) for name in ("physics", "lidar", "policy")}
    parts["collector and rest"] = total - sum(parts.values())
    return {"steps_per_s": frames / total, "frames": frames, "seconds": total,
            "share": {name: seconds / total for name, seconds in parts.items()}}


def ant_figure(num_envs: int, steps: int) -> float | None:
    try:
        from torchrl.envs import AntEnv

        env = AntEnv(num_envs=num_envs, backend="mujoco")
        env.rollout(5, break_when_any_done=False)
        start = time.perf_counter()
        env.rollout(steps, break_when_any_done=False)
        figure = steps * num_envs / (time.perf_counter() - start)
        env.close()
        return figure
    except Exception as exc:  # the reference is optional: say why it is missing
        print(f"  (torchrl AntEnv(backend='mujoco'), num_envs={num_envs}, unavailable: {exc!r:.200})")
        return None


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--steps", type=int, default=200, help="control steps timed per figure")
    parser.add_argument("--num-envs", type=int, nargs="+", default=[1, 16, 64])
    parser.add_argument("--threads", type=int, default=min(2, os.cpu_count() or 1), help="mujoco.rollout threads")
    parser.add_argument("--maps", type=int, default=16, help="maps in the pool (one compiled model each)")
    parser.add_argument("--plot", default=None, help="write a matplotlib plot of the figures to this PNG")
    parser.add_argument("--training", action="store_true",
                        help="also time the controller's collection loop (gait actor in the loop) with a breakdown")
    parser.add_argument("--batches", type=int, default=3, help="--training: timed collector batches per num_envs")
    parser.add_argument("--goal-clearance", type=float, default=0.165,
                        help="--training: SDF the random subgoals keep (metres; the controller trains at 0.25, "
                             "examples/train_doggo_controller.py's GOAL_CLEARANCE)")
    parser.add_argument("--subgoals", type=int, default=80, help="--training: random subgoals per episode")
    parser.add_argument("--subgoal-budget", type=int, default=40,
                        help="--training: control steps allowed per subgoal before the episode ends")
    add_malloc_option(parser, "examples/train_doggo_controller.py does")
    args = parser.parse_args(argv)
    for name in ("steps", "threads", "maps", "batches"):
        if getattr(args, name) < 1:
            parser.error(f"--{name} must be >= 1, got {getattr(args, name)}")
    if args.steps < 5:
        parser.error(f"--steps must be >= 5 (the warm-up replays the first 5 of the timed actions), got {args.steps}")
    if min(args.num_envs) < 1:
        parser.error(f"--num-envs must be >= 1, got {min(args.num_envs)}")

    from dscrl.maps import LayoutGenerator, MapPool

    malloc = apply_malloc(args.malloc)
    torch.set_num_threads(1)
    pool = MapPool.generate(LayoutGenerator.from_preset("doggo"), num_maps=args.maps, resolution=224, seed=0)
    print(f"Doggo env steps/s (one step = one robot, 0.1 s = 10 physics steps), {os.cpu_count()} cores, "
          f"{args.threads} rollout threads, load average {os.getloadavg()[0]:.1f}, "
          f"malloc: {malloc}")
    print(f"{'num_envs':>8} {'raw':>9} {'env':>9} {'env+resets':>11} {'no map':>9} {'resets':>7} {'ant':>9} {'env/ant':>8}")
    table = []
    for num_envs in args.num_envs:
        figures = doggo_figures(num_envs, args.steps, args.threads, pool)
        ant = ant_figure(num_envs, args.steps)
        table.append((num_envs, figures, ant))
        ratio = f"{figures['env'] / ant:8.2f}" if ant else f"{'-':>8}"
        ant_text = f"{ant:9.0f}" if ant else f"{'-':>9}"
        print(f"{num_envs:>8} {figures['raw']:9.0f} {figures['env']:9.0f} {figures['env+resets']:11.0f} "
              f"{figures['env+resets, no map']:9.0f} {figures['resets']:7d} {ant_text} {ratio}", flush=True)
    if args.training:
        print(f"\ncontroller training loop: PlanFollowCollector, TrotGait + gait actor in the loop, "
              f"{args.batches} batches of num_envs x {args.steps} steps (torch threads 1)")
        print(f"{'num_envs':>8} {'steps/s':>9} {'physics':>8} {'lidar':>7} {'policy':>7} {'rest':>7} {'raw':>9} {'ratio':>6}")
        for num_envs, figures, _ in table:
            loop = training_loop_figures(num_envs, args.steps, args.batches, args.threads, pool, args.goal_clearance,
                                         args.subgoals, args.subgoal_budget)
            share = loop["share"]
            print(f"{num_envs:>8} {loop['steps_per_s']:9.0f} {share['physics']:8.1%} {share['lidar']:7.1%} "
                  f"{share['policy']:7.1%} {share['collector and rest']:7.1%} {figures['raw']:9.0f} "
                  f"{loop['steps_per_s'] / figures['raw']:6.2f}", flush=True)
        print("(raw: mujoco.rollout alone from the table above; ratio: loop / raw)")
    print(f"load average after the run: {os.getloadavg()[0]:.1f}")
    if args.plot:
        plot(table, args.plot)


def plot(table, path: str) -> None:
    """Steps per second against ``num_envs``, one line per column of the printed table."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    num_envs = [row[0] for row in table]
    fig, ax = plt.subplots(figsize=(6, 4))
    for key, style in (("raw", "k--"), ("env", "o-"), ("env+resets", "s-"), ("env+resets, no map", "^-")):
        ax.plot(num_envs, [row[1][key] for row in table], style, label=f"Doggo {key}")
    if all(row[2] for row in table):
        ax.plot(num_envs, [row[2] for row in table], "x:", label="torchrl AntEnv (mujoco)")
    ax.axhline(3000, color="grey", lw=0.8, label="issue target (3,000)")
    ax.set_xscale("log", base=2)
    ax.set_xlabel("num_envs")
    ax.set_ylabel("env steps / s")
    ax.set_title(f"Doggo env throughput, load average {os.getloadavg()[0]:.1f}")
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    print(f"plot written to {path}")


if __name__ == "__main__":
    main()
