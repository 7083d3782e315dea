"""Per-step latency of an exported pair on one CPU thread, against a 10 Hz control loop.

Times, for the same inputs:

* the controller's mean action (one control step): ``controller.onnx`` through onnxruntime, and
  the torchrl actor in torch (``ExplorationType.DETERMINISTIC``), the peer;
* a replan on the map of the previous replan (the robot's usual case): ``planner.onnx`` on the
  ``planner_map`` outputs ``ExportedPair`` kept, through onnxruntime; the peer is the
  ``PlanningPolicy`` in torch with the map's embedding given (``("map", "embedding")``, its own
  per-map cache) and the SDF;
* a replan on a new map: ``planner_map.onnx`` then ``planner.onnx``; the peer is the
  ``PlanningPolicy`` with the SDF only (the encoder runs);
* ``PolicyRuntime.replan`` on the same map (what a robot's replan call costs), and with phi of the
  plan read after it (``plan_robustness``, computed when read, in torch);

best of ``--repeats`` calls each (median too; a replan's calls round-robin over the starts), with
the goals (controller < 1 ms, replan < 10 ms, which is the same-map replan) and the 100 ms period of a 10 Hz loop, and the largest difference
between the onnxruntime and torch plans. Without ``--run`` it builds a run folder of the recipe's
sizes (``--resolution``, ``--horizon``; the default projection) with fresh weights: the cost does
not depend on the weights' values, but a projection that converges sooner is cheaper.

    python benchmarks/bench_deploy.py [--run RUN_CHECKPOINT_OR_PAIR | --resolution 64 --horizon 8]
                                      [--deployment default|paper] [--export-dir DIR] [--repeats 50]
"""

from __future__ import annotations

import argparse
import dataclasses
import statistics
import sys
import tempfile
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).parent))


def _times(fn, repeats: int) -> tuple[float, float]:
    fn()
    samples = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        samples.append(time.perf_counter() - start)
    return min(samples) * 1e3, statistics.median(samples) * 1e3


def default_run(folder: Path, resolution: int, horizon: int, paper: bool = False) -> Path:
    from dscrl.maps import LayoutGenerator, MapPool
    from dscrl.planner.deployment import deployment_for
    from dscrl.recipes.colearn import Config, make_controller, make_env, make_planner
    from dscrl.tasks import make_task

    # paper: the plan as the decoder gives it (no clearance projection in the exported planner)
    cfg = Config(resolution=resolution, horizon=horizon, **(deployment_for("paper", "turtlebot3") if paper else {}))
    task = make_task(cfg.task, preset=cfg.robot, horizon=cfg.horizon or None)
    pool = MapPool.generate(LayoutGenerator.from_preset("turtlebot3", keep_free=task.keep_free), num_maps=1,
                            resolution=cfg.resolution, seed=0, progress=False)
    torch.manual_seed(0)
    planner = make_planner(cfg, task)
    actor, critic = make_controller(cfg, make_env(cfg, pool, 1, seed=0))
    with torch.no_grad():
        for parameter in planner.decoder_parameters():
            parameter.add_(0.1 * torch.randn_like(parameter))
    folder.mkdir(parents=True, exist_ok=True)
    torch.save({"config": dataclasses.asdict(cfg), "planner": planner.state_dict(), "actor": actor.state_dict(),
                "critic": critic.state_dict()}, folder / "checkpoint.pt")
    return folder


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--run", default=None, help="run folder, checkpoint or shipped pair (turtlebot3/loop) (default: fresh weights of the sizes below)")
    parser.add_argument("--resolution", type=int, default=224, help="map side of the fresh run (default: the recipe's)")
    parser.add_argument("--horizon", type=int, default=0, help="plan steps T of the fresh run (0: the task's)")
    parser.add_argument("--deployment", choices=("default", "paper"), default="default",
                        help="the fresh run's planner: the recipe's default (deterministic plans projected to "
                             "the plan clearance) or the paper's (the plan as the decoder gives it)")
    parser.add_argument("--export-dir", default=None, help="reuse this `dscrl export` folder of --run")
    parser.add_argument("--repeats", type=int, default=50)
    parser.add_argument("--starts", type=int, default=5, help="replans timed from this many starts")
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    import onnxruntime as ort
    from tensordict import TensorDict
    from torchrl.envs.utils import ExplorationType, set_exploration_type

    from dscrl.deploy import ExportedPair
    from dscrl.deploy.export import example_inputs, export_pair, load_pair

    scratch = Path(tempfile.mkdtemp(prefix="bench_deploy_"))
    run = Path(args.run) if args.run else default_run(scratch / "run", args.resolution, args.horizon,
                                                          args.deployment == "paper")
    export_dir = Path(args.export_dir) if args.export_dir else scratch / "exported"
    if not (export_dir / "deploy.json").exists():
        start = time.perf_counter()
        export_pair(run, export_dir, "onnx")
        print(f"exported in {time.perf_counter() - start:.0f} s")
    cfg, task, env, planner, actor = load_pair(run)
    pair = ExportedPair(export_dir, threads=1)
    print(f"torch {torch.__version__}, onnxruntime {ort.__version__}; 1 thread (torch.set_num_threads(1), "
          f"onnxruntime intra/inter-op 1); {cfg.resolution} x {cfg.resolution} map, T = {planner.horizon}, "
          f"{len(planner.clearance_levels)} clearance levels, {planner.clear_segments} segment points")

    # ---- controller
    from dscrl.deploy.export import MeanActionController

    controller = MeanActionController(actor)
    _, controller_args = example_inputs(cfg, task, env, planner, controller)
    inputs = {name: value.numpy() for name, value in zip(controller.input_keys, controller_args)}
    td = TensorDict({name: value for name, value in zip(controller.input_keys, controller_args)}, [1])

    def torch_action():
        with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
            actor(td.clone())

    rows = [("controller step", _times(lambda: pair.act(inputs), args.repeats), _times(torch_action, args.repeats), 1.0)]

    # ---- replans
    from dscrl.deploy import PolicyRuntime

    pool = env.base_env.map_pool if hasattr(env, "base_env") else env.map_pool
    mask, sdf, extent = pool.mask[:1], pool.sdf[:1], pool.extent[:1].float()
    with torch.no_grad():
        embedding = planner.encode_maps(mask, extent)
    runtime = PolicyRuntime(pair, (mask[0].numpy(), extent[0].tolist()))
    generator = torch.Generator().manual_seed(0)
    times = {name: [] for name in ("same onnx", "same torch", "new onnx", "new torch", "runtime", "runtime phi")}
    difference = 0.0
    repeats = max(5, args.repeats // 5)
    jobs = {name: [] for name in times}  # each step's calls, one per start, timed round-robin below
    for _ in range(args.starts):
        x0 = torch.as_tensor(pool.sample_free_points(torch.zeros(1, dtype=torch.int64), task.robot_radius + 0.02,
                                                     generator), dtype=torch.float32)
        plan_td = TensorDict({("map", "mask"): mask, ("map", "sdf"): sdf, ("map", "extent"): extent, "x0": x0}, [1])
        kept_td = plan_td.clone().set(("map", "embedding"), embedding)

        def torch_plan(td):
            with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
                return planner(td.clone())["plan"]

        def new_map_plan(arrays):
            pair.forget_map()
            return pair.plan(*arrays)

        arrays = (mask[0].float().numpy(), sdf[0].numpy(), extent[0].numpy(), x0[0].numpy())
        difference = max(difference, float(abs(pair.plan(*arrays) - torch_plan(plan_td)[0].numpy()).max()))
        pose = (*x0[0].tolist(), 0.0)
        for name, fn in (("same onnx", lambda arrays=arrays: pair.plan(*arrays)),
                         ("same torch", lambda td=kept_td: torch_plan(td)),
                         ("new onnx", lambda arrays=arrays: new_map_plan(arrays)),
                         ("new torch", lambda td=plan_td: torch_plan(td)),
                         ("runtime", lambda pose=pose: runtime.replan(pose)),
                         ("runtime phi", lambda pose=pose: (runtime.replan(pose), runtime.plan_robustness))):
            jobs[name].append(fn)
    # each step round-robin over the starts, in blocks of 5 calls a start, the steps' blocks in
    # turn until every start has its repeats: a slow spell of a shared host (tens of seconds on
    # ours) then spoils one block of each start instead of every sample of one start or one step.
    # One step a block, the first call of it untimed: mixing the steps, torch's among
    # onnxruntime's, would time every call with cold caches.
    samples = {name: [[] for _ in fns] for name, fns in jobs.items()}
    for block in range(0, repeats, 5):
        for name, fns in jobs.items():
            fns[0]()
            for _ in range(min(5, repeats - block)):
                for sample, fn in zip(samples[name], fns):
                    start = time.perf_counter()
                    fn()
                    sample.append(time.perf_counter() - start)
    for name in times:
        times[name] = [(min(sample) * 1e3, statistics.median(sample) * 1e3) for sample in samples[name]]

    def over_starts(name):  # each start's best and median, the median over the starts
        return tuple(statistics.median(sample[k] for sample in times[name]) for k in (0, 1))

    rows += [("replan, same map", over_starts("same onnx"), over_starts("same torch"), 10.0),
             ("replan, new map", over_starts("new onnx"), over_starts("new torch"), None)]
    print("| step | onnxruntime best / median (ms) | torch best / median (ms) | torch / onnxruntime | goal | "
          "share of a 10 Hz period (onnxruntime) |")
    print("|---|---|---|---|---|---|")
    for name, (ob, om), (tb, tm), goal in rows:
        target = "-" if goal is None else f"< {goal:g} ms ({'met' if ob < goal else 'not met'})"
        print(f"| {name} | {ob:.3f} / {om:.3f} | {tb:.3f} / {tm:.3f} | x{tb / ob:.2f} | {target} | {om / 100:.1%} |")
    print()
    for name in ("same onnx", "new onnx"):
        print(f"onnxruntime replan, {name.split()[0]} map, best of each start (ms): "
              + ", ".join(f"{best:.2f}" for best, _ in times[name]))
    for name, label in (("runtime", "PolicyRuntime.replan"), ("runtime phi", "PolicyRuntime.replan + plan_robustness")):
        best, median = over_starts(name)
        print(f"{label} on the same map: best {best:.3f} ms, median {median:.3f} ms")
    print(f"largest |onnxruntime plan - torch plan| over the {args.starts} starts: {difference:.2e} m")


if __name__ == "__main__":
    main()
