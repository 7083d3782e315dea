"""Run folders and map pools shared by the deployment tests (test_deploy.py, test_deploy_projection.py)."""

import dataclasses

import torch


def _run_folder(path, **options):
    """A checkpoint-shaped run folder of freshly built modules (the recipe's own builders)."""
    from dscrl.maps import LayoutGenerator, MapPool
    from dscrl.recipes.colearn import Config, make_controller, make_env, make_planner
    from dscrl.tasks import make_task

    cfg = Config(task="sequence", horizon=8, resolution=64, subgoal_budget=30, **options)
    task = make_task(cfg.task, preset=cfg.robot, horizon=cfg.horizon)
    pool = MapPool.generate(LayoutGenerator.from_preset("turtlebot3", keep_free=task.keep_free), num_maps=1,
                            resolution=cfg.resolution, seed=0, progress=False)
    torch.manual_seed(0)
    planner = make_planner(cfg, task)
    actor, critic = make_controller(cfg, make_env(cfg, pool, 1, seed=0))
    with torch.no_grad():  # a planner that moves: the decoder's heads start at zero
        for parameter in [*planner.decoder_parameters(), *actor.parameters()]:
            parameter.add_(0.1 * torch.randn_like(parameter))
    path.mkdir(parents=True, exist_ok=True)
    torch.save({"config": dataclasses.asdict(cfg), "planner": planner.state_dict(), "actor": actor.state_dict(),
                "critic": critic.state_dict()}, path / "checkpoint.pt")
    return path


def _pool(task, resolution, maps=4, seed=5):
    from dscrl.maps import LayoutGenerator, MapPool

    return MapPool.generate(LayoutGenerator.from_preset("turtlebot3", keep_free=task.keep_free), num_maps=maps,
                            resolution=resolution, seed=seed, progress=False)


def _projected_run(path):
    return _run_folder(path, plan_clearance=0.015, plan_segments=3, plan_preferred_clearance=0.1)
