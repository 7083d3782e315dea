"""Benchmark of plan-then-follow collection: env frames/s in one process and over torchrl's
multi-process and Ray collectors, with the collector's overhead and the bytes each frame moves.

Run (one thread per process; the machine's cores stated in the output):

    python benchmarks/bench_collectors.py                               # TurtleBot3, 64 robots per worker
    python benchmarks/bench_collectors.py --robot doggo --num-envs 16 --steps 25
    python benchmarks/bench_collectors.py --kinds single multisync --workers 1 2

Rows, on the same work (``--num-envs`` robots per worker, ``--steps`` steps per batch, a
``PlanningPolicy`` of horizon ``--horizon`` planning every new episode, the PPO actor of
``make_control_modules`` acting, ``--batches`` timed batches after one warm-up batch):

* ``bare env``: the robot env's own ``step_and_maybe_reset`` loop with the actor, one process:
  no planner, no plan-following transform, no collector (the peer figure for the overhead);
* ``single``: :class:`~dscrl.collectors.PlanFollowCollector` (torchrl ``Collector``) in-process;
  ``single, free plans``: the same with plans that cost nothing (straight lines), so that the
  planner's share of the overhead and the transform's + collector's show apart;
* ``parallel`` (W workers): the robot envs in a torchrl ``ParallelEnv``, planner and transform here;
* ``multisync`` (W workers): torchrl ``MultiSyncCollector``, one robot env, planner and actor per process;
* ``ray`` (W workers): ``torchrl.collectors.distributed.RayCollector`` on a local Ray cluster
  (skipped, with the reason, when ray is not installed).

Each row prints frames/s (env transitions per second, all workers together, startup excluded),
its ratio to the ``bare env`` and ``single`` rows, startup seconds, and the bytes per frame the
batch carries (the record slot's share apart): what a worker sends per frame.
"""

from __future__ import annotations

import argparse
import functools
import os
import time

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("MKL_NUM_THREADS", "1")

import torch  # noqa: E402


def make_env(robot: str, num_envs: int, pool, index: int):
    """Worker ``index``'s robot env (its own seed)."""
    if robot == "turtlebot3":
        from dscrl.envs.turtlebot import TurtleBotEnv

        return TurtleBotEnv(num_envs=num_envs, map_pool=pool, terminate_on_goal=False, max_episode_steps=None,
                            include_map=False, seed=100 + index)
    from dscrl.envs.doggo import DoggoEnv

    return DoggoEnv(num_envs=num_envs, map_pool=pool, terminate_on_goal=False, max_episode_steps=None,
                    include_map=False, num_threads=1, seed=100 + index)


class StraightPlans(torch.nn.Module):
    """Plans at no cost: subgoal t = x0 + t * (0.15, 0) (the planner's share of the overhead apart)."""

    def __init__(self, horizon: int):
        super().__init__()
        self.horizon = horizon

    def forward(self, td):
        x0 = td["x0"]
        steps = torch.arange(self.horizon + 1, dtype=torch.float32).view(1, -1, 1)
        td["plan"] = x0.unsqueeze(1) + steps * torch.tensor([0.15, 0.0])
        td["plan_noise"] = torch.zeros(x0.shape[0], self.horizon, 2)
        td["plan_log_prob"] = torch.zeros(x0.shape[0])
        return td


def tensor_bytes(td) -> int:
    return sum(v.numel() * v.element_size() for v in td.values(True, True))


def bare_env_rate(env, actor, steps: int, batches: int) -> float:
    """Frames/s of the robot env's step_and_maybe_reset loop with the actor (no planner, no collector)."""
    from torchrl.envs.utils import ExplorationType, set_exploration_type

    td = env.reset()
    with torch.no_grad(), set_exploration_type(ExplorationType.RANDOM):
        for _ in range(steps):  # warm-up
            _, td = env.step_and_maybe_reset(actor(td))
        start = time.perf_counter()
        for _ in range(steps * batches):
            _, td = env.step_and_maybe_reset(actor(td))
    return env.batch_size.numel() * steps * batches / (time.perf_counter() - start)


def time_collector(make, batches: int) -> dict:
    """Startup seconds, frames/s over ``batches`` batches after one warm-up, bytes per frame, last batch."""
    start = time.perf_counter()
    collector = make()
    iterator = iter(collector)
    batch, records = next(iterator)  # warm-up: first plans, process start, first transfer
    startup = time.perf_counter() - start
    frames, episodes = 0, 0
    start = time.perf_counter()
    for _ in range(batches):
        batch, records = next(iterator)
        frames += batch.numel()
        episodes += 0 if records is None else records.batch_size[0]
    elapsed = time.perf_counter() - start
    collector.shutdown()
    return {"startup_s": startup, "frames_per_s": frames / elapsed, "episodes": episodes, "frames": frames,
            "sent_bytes_per_frame": collector.batch_bytes / batch.numel(),
            "control_bytes_per_frame": tensor_bytes(batch) / batch.numel(), "batch": batch}


def learner_rate(batch, actor, critic, epochs: int = 4, minibatch: int = 4096) -> float:
    """Frames/s of one PPO phase on ``batch`` as the co-learning recipe runs it (GAE, then ``epochs``
    of clipped-surrogate minibatch steps with Adam): the learner the collectors feed."""
    from torchrl.objectives import ClipPPOLoss
    from torchrl.objectives.value import GAE

    from dscrl.losses.ppo import ppo_update

    ppo = ClipPPOLoss(actor, critic, clip_epsilon=0.2, entropy_coeff=1e-3, normalize_advantage=True)
    gae = GAE(gamma=0.99, lmbda=0.95, value_network=critic, average_gae=False)
    optimizer = torch.optim.Adam(ppo.parameters(), lr=3e-4)
    start = time.perf_counter()
    ppo_update(batch, ppo, gae, optimizer, epochs, minibatch)
    return batch.numel() / (time.perf_counter() - start)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--robot", choices=("turtlebot3", "doggo"), default="turtlebot3")
    parser.add_argument("--num-envs", type=int, default=64, help="robots per worker")
    parser.add_argument("--steps", type=int, default=50, help="steps per batch")
    parser.add_argument("--batches", type=int, default=4, help="timed batches (after one warm-up batch)")
    parser.add_argument("--workers", type=int, nargs="+", default=[1, 2])
    parser.add_argument("--kinds", nargs="+", default=["single", "parallel", "multisync", "ray"],
                        choices=("single", "serial", "parallel", "multisync", "ray"))
    parser.add_argument("--horizon", type=int, default=10)
    parser.add_argument("--num-maps", type=int, default=16)
    args = parser.parse_args()
    torch.set_num_threads(1)

    from dscrl.collectors import PlanFollowCollector, make_plan_follow_collector
    from dscrl.maps import LayoutGenerator, MapPool
    from dscrl.planner import PlanningPolicy, make_control_modules

    pool = MapPool.generate(LayoutGenerator.from_preset(args.robot), num_maps=args.num_maps,
                            resolution=224 if args.robot == "turtlebot3" else 64, seed=0, progress=False)
    env_fn = functools.partial(make_env, args.robot, args.num_envs, pool)
    probe = env_fn(0)
    torch.manual_seed(0)
    actor, critic = make_control_modules(probe.observation_spec["observation"].shape[-1], probe.action_spec)
    planner = PlanningPolicy(horizon=args.horizon)
    budget = 40
    print(f"# {args.robot}: {args.num_envs} robots per worker, {args.steps} steps per batch, {args.batches} timed "
          f"batches, planner horizon {args.horizon}; torch threads per process: {torch.get_num_threads()}; "
          f"cores on this machine: {os.cpu_count()}; date {time.strftime('%Y-%m-%d %H:%M')}")
    bare = bare_env_rate(probe, actor, args.steps, args.batches)
    print(f"{'row':<22}{'workers':>8}{'frames/s':>12}{'x bare':>8}{'x single':>9}{'startup s':>10}"
          f"{'B/frame sent':>13}{'B/frame PPO':>12}{'episodes':>9}")
    print(f"{'bare env':<22}{1:>8}{bare:>12,.0f}{1.0:>8.2f}")
    single = None
    for kind in args.kinds:
        for workers in ([1] if kind == "single" else args.workers):
            frames_per_batch = workers * args.num_envs * args.steps
            if kind == "single":
                make = functools.partial(PlanFollowCollector, env_fn(0), planner, actor, frames_per_batch=frames_per_batch,
                                         subgoal_budget=budget, map_pool=pool)
            else:
                if kind == "ray":
                    try:
                        import ray  # noqa: F401
                    except ImportError:
                        print(f"{'ray':<22}{workers:>8}  skipped: ray is not installed (pip install ray)")
                        continue
                make = functools.partial(make_plan_follow_collector, kind, env_fn, planner, actor,
                                         frames_per_batch=frames_per_batch, num_workers=workers, map_pool=pool,
                                         subgoal_budget=budget)
            result = time_collector(make, args.batches)
            if kind == "single":
                single = result["frames_per_s"]
                learner_batch = result["batch"]
            ratio = f"{result['frames_per_s'] / single:>9.2f}" if single else f"{'':>9}"
            print(f"{kind:<22}{workers:>8}{result['frames_per_s']:>12,.0f}{result['frames_per_s'] / bare:>8.2f}{ratio}"
                  f"{result['startup_s']:>10.1f}{result['sent_bytes_per_frame']:>13.0f}{result['control_bytes_per_frame']:>12.0f}"
                  f"{result['episodes']:>9}",
                  flush=True)
            if kind == "single":
                straight = time_collector(functools.partial(
                    PlanFollowCollector, env_fn(0), StraightPlans(args.horizon), actor,
                    frames_per_batch=frames_per_batch, subgoal_budget=budget, map_pool=pool), args.batches)
                print(f"{'single, free plans':<22}{1:>8}{straight['frames_per_s']:>12,.0f}"
                      f"{straight['frames_per_s'] / bare:>8.2f}{straight['frames_per_s'] / single:>9.2f}"
                      f"{straight['startup_s']:>10.1f}{straight['sent_bytes_per_frame']:>13.0f}"
                      f"{straight['control_bytes_per_frame']:>12.0f}{straight['episodes']:>9}", flush=True)
            if kind == "ray":
                import ray

                ray.shutdown()
    if single:
        learner = learner_rate(learner_batch.clone(), actor, critic)
        print(f"{'learner (PPO 4x4096)':<22}{1:>8}{learner:>12,.0f}   (GAE + 4 epochs of 4,096-frame minibatches on one "
              f"batch of {learner_batch.numel():,} frames)")
    print("# B/frame sent: the collected batch with its plan-record slots (what a worker sends per frame); "
          "B/frame PPO: the control batch the learner trains on")


if __name__ == "__main__":
    main()
