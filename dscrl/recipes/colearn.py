"""Co-learning of the planning and control policies (paper section 4-C), one file, top to bottom.

1. build the task phi, the training and held-out map pools, the batched robot env, the planning
   policy and the goal-conditioned control policy (:mod:`dscrl.recipes.build`);
2. ``--mode two-stage``: pre-train the planner on phi alone and the controller on random goals
   (the paper's *unaligned* pair, evaluated before alignment); ``--mode colearn``: start both from
   scratch; ``--mode unaligned``: stop after the pre-training;
3. align, alternating: the controller with PPO (torchrl ``ClipPPOLoss`` + ``GAE``) on goals from the
   frozen planner, then the planner with the chosen planner loss (``--loss stl|rs|rm``: eq. 4, eq. 5
   or the reward machine) against the frozen controller; with ``--align-keep-best`` the pair of the
   iteration with the highest SR on validation maps is kept (early stopping);
4. evaluate success rate and time to reach on held-out maps; write the table and the plots.

Every pre-training step block, PPO batch and alignment iteration ends with an atomic checkpoint
(weights, optimisers, PID state, counters, every random state and the robots' in-flight state), so
``--resume`` continues exactly where a kill stopped it (:mod:`dscrl.recipes.run_folder`). Options:
``dscrl train --help`` (:mod:`dscrl.recipes.config`); configs of the published runs: ``configs/``.
"""

from __future__ import annotations

import dataclasses
import time

import torch
from tqdm.auto import tqdm

from dscrl.checkpoint import load_file, set_random_states
from dscrl.collectors import RandomSubgoals
from dscrl.collectors.plan_follow import encode_pool_maps
from dscrl.eval import run_episodes, success_flags
from dscrl.losses import planner_step
from dscrl.losses.ppo import ppo_update
from dscrl.planner import plan_score
from dscrl.planner.deployment import deployed_planner
from dscrl.planner.phi_training import PhiPretraining, draw_random_starts
from dscrl.plots import episode_panels, save_episodes
from dscrl.provenance import git_commit
from dscrl.recipes.build import (HELD_OUT_SEED_OFFSET, evaluate_held_out, held_out_pool, load_planner, make_controller, make_env,  # noqa: F401
                                 make_follow_collector, make_losses, make_planner, phi_trained_planner,
                                 reward_h_scale, set_threads, training_pools)
from dscrl.recipes.config import Config, config_from_checkpoint, parse_config, resolve_device, validate  # noqa: F401
from dscrl.recipes.resume_state import load_collection_state
from dscrl.recipes.run_folder import RunFolder
from dscrl.tasks import make_task

PRETRAIN_SAVE_EVERY = 100  # planner pre-training steps between checkpoints
VALIDATION_SEED = 30_000  # + the run's seed: the maps align_keep_best chooses on (held-out maps: HELD_OUT_SEED_OFFSET + seed)
BEST_ALIGNED = "aligned_best.pt"  # align_keep_best's pair, with its iteration and validation SR


def main(cfg: Config) -> dict:
    cfg = validate(dataclasses.replace(cfg))
    run = RunFolder(cfg)  # refuses a folder holding another run, or a resume that does not fit
    threads = set_threads(cfg.threads)
    torch.manual_seed(cfg.seed)
    generator = torch.Generator().manual_seed(cfg.seed)
    start_time = time.time()

    cfg, phi_trained, decoder = phi_trained_planner(cfg)  # a phi-trained planner brings its own decoder
    run.cfg = cfg
    saved = run.load() if cfg.resume else None  # refuses a resume that does not fit; cuts the logs back

    # ---- the parts -------------------------------------------------------------------------
    task = make_task(cfg.task, preset=cfg.robot, horizon=cfg.horizon or None)
    train_pool, eval_pool = training_pools(cfg, task)  # kept between the chunks of a run trained in one process
    robustness_fn = plan_score(task)  # exact phi(tau), written to every plan record
    env = make_env(cfg, train_pool, cfg.num_envs, seed=cfg.seed)
    device = torch.device(resolve_device(cfg.device))
    planner = make_planner(cfg, task, decoder).to(device)
    actor, critic = (module.to(device) for module in make_controller(cfg, env))
    losses = make_losses(cfg, task, planner, actor, critic)  # PPO + GAE, the planner loss with its PID lambda
    ppo, gae, control_optim = losses["ppo"], losses["gae"], losses["control_optim"]
    planner_loss, planner_optim = losses["planner_loss"], losses["planner_optim"]
    grouped = cfg.planner_group_size > 1
    pretraining = PhiPretraining(planner, planner_optim, task, train_pool, cfg.lr_planner, cfg.planner_lr_end,
                                 cfg.temperature, cfg.planner_temperature_end, cfg.phi_margin,
                                 cfg.planner_avoid_weight, cfg.planner_avoid_margin, cfg.planner_avoid_segments,
                                 ema_decay=cfg.planner_ema)

    def ppo_phase(batch) -> dict:
        return ppo_update(batch, ppo, gae, control_optim, cfg.ppo_epochs, cfg.minibatch_size)

    counters = {"iteration": 0, "frames": 0, "stage": "pretrain_planner", "pretrain_step": 0, "pretrain_frames": 0}
    results: dict = {}
    modules = {"planner": planner, "actor": actor, "critic": critic, "planner_loss": planner_loss,
               "planner_optim": planner_optim, "control_optim": control_optim,
               **({"planner_pretraining": pretraining} if cfg.planner_ema > 0 else {})}  # its weights' average
    if saved is not None:
        run.restore_training(saved, modules, generator, env)
        counters.update(saved["counters"])
        results.update(saved["results"])
        if counters["stage"] == "done" and counters["iteration"] < cfg.iterations and cfg.mode != "unaligned":
            counters["stage"] = "align"  # a finished run resumed with more iterations trains on
        print(f"resumed {run.path} at {counters['stage']}, iteration {counters['iteration']}")
    commit = git_commit()  # the code this sitting trains with: a run resumed across commits lists each
    if not counters.get("commits") or counters["commits"][-1] != commit:
        counters["commits"] = [*counters.get("commits", []), commit]
    run.write_config()
    logger = run.logger()

    def checkpoint(collection=()):
        run.save_training(modules, counters, results, generator, env, collection)

    def resume_collection(*collection):  # the robots' in-flight state and the random states at the save
        if collection and saved is not None and saved.get("collection") and saved["counters"]["stage"] == counters["stage"]:
            load_collection_state(saved["collection"], *collection)
            set_random_states(saved["random_states"])
            generator.set_state(saved["generator"])

    def random_starts():  # a batch of (map, start) of the training maps for the planner's phi steps
        return draw_random_starts(train_pool, cfg.planner_pretrain_batch, 8, task.robot_radius + 0.02, generator)

    def follow(plans, **options):  # the plan-then-follow collector of cfg.collector over the training robots
        return make_follow_collector(cfg, env, train_pool, plans, actor, **options)

    exact = cfg.collector == "single"  # the robots' in-flight state is saved where it lives in this process

    def held_out(**options):  # the pair as it is on the held-out maps, deployed as cfg says
        return evaluate_held_out(cfg, planner.state_dict(), actor.state_dict(), cfg.eval_episodes,
                                 cfg.seed + HELD_OUT_SEED_OFFSET, pool=eval_pool, **options)

    def keep_if_best(iteration: int) -> None:  # early stopping: the best pair on the validation maps so far
        # map i of a pool depends on (seed, i): seed 30,000 + s shares no map with the held-out 10,000 + s
        seed = VALIDATION_SEED + cfg.seed
        score = evaluate_held_out(cfg, planner.state_dict(), actor.state_dict(), cfg.eval_episodes, seed,
                                  pool=held_out_pool(cfg, task, cfg.eval_maps, seed), progress=False)[0].success_rate
        logger.log({"eval/validation_success_rate": score}, step=counters["frames"])
        if score > counters.get("best_validation", -1.0):
            run.save_weights({"planner": planner.state_dict(), "actor": actor.state_dict(), "critic": critic.state_dict(),
                              "iteration": iteration, "validation_success_rate": score}, BEST_ALIGNED)
            counters["best_validation"] = score

    def evaluate_pair(label: str) -> dict:  # held_out, with episode plots
        result, records, paths, _, _ = held_out(trajectories=cfg.plot_episodes)
        save_episodes(run.path / f"episodes_{label}.png", episode_panels(records, paths, task.regions,
                      cfg.plot_episodes), suptitle=f"{cfg.task}: {label} pair, first {cfg.plot_episodes} held-out maps")
        return result.as_dict()

    # ---- stage 1: pre-training (the unaligned pair) --------------------------------------------
    pretrain = cfg.mode in ("two-stage", "unaligned")
    if not pretrain and counters["stage"].startswith("pretrain"):
        counters["stage"] = "align"
    if counters["stage"] == "pretrain_planner":
        print("planner on phi: the planner alone learns plans that satisfy phi on the training maps")
        if phi_trained is not None:
            planner.load_state_dict(phi_trained)
        steps = 0 if phi_trained is not None else cfg.planner_pretrain_steps
        # the frozen encoder's maps, only where steps are left (a phi-trained planner runs none)
        embeddings = encode_pool_maps(planner, train_pool.mask) if counters["pretrain_step"] < steps else None
        for step in tqdm(range(counters["pretrain_step"], steps), desc="planner on phi", initial=counters["pretrain_step"],
                         total=steps):
            maps, x0 = random_starts()
            _, rho = pretraining.step(step / max(steps - 1, 1), embeddings, maps, x0)
            if step % 50 == 0:
                logger.log({"pretrain/planner_satisfaction": (rho > 0).float().mean().item()}, step=step)
            counters["pretrain_step"] = step + 1
            if counters["pretrain_step"] % PRETRAIN_SAVE_EVERY == 0:
                checkpoint()
        if steps:
            planner.load_state_dict(pretraining.weights())
        run.save_weights(planner.state_dict(), "planner_phi.pt")
        counters["stage"] = "pretrain_control"
        checkpoint()

    if counters["stage"] == "pretrain_control":
        print("control on random goals: PPO teaches the controller to follow random subgoal paths")
        if cfg.control_checkpoint:
            reused = load_file(cfg.control_checkpoint, "--control-checkpoint")
            actor.load_state_dict(reused["actor"])
            if "critic" in reused:  # a shipped controller may come without its critic
                critic.load_state_dict(reused["critic"])
        else:
            # Random walks of subgoals from each start, at the spacing of a plan, as tight to obstacles as
            # deployed plans: a controller trained on goals 4.5 cm clear collided on 14% of deployed Sequence
            # plans, one trained at 1.5 cm on 7%.
            goal_clearance = cfg.random_goal_clearance or task.robot_radius + max(cfg.plan_clearance, 0.0)
            collector = follow(RandomSubgoals(task.horizon, cfg.delta_g, goal_clearance),
                               horizon=task.horizon)
            in_flight = (collector,) if exact else ()
            resume_collection(*in_flight)
            batches = iter(collector)
            total = cfg.control_pretrain_frames // cfg.frames_per_batch
            done = counters["pretrain_frames"] // cfg.frames_per_batch
            for _ in tqdm(range(done, total), desc="control on random goals", initial=done, total=total):
                tick = time.time()
                batch, records = next(batches)
                stats = ppo_phase(batch)
                counters["frames"] += batch.numel()
                counters["pretrain_frames"] += batch.numel()
                scalars = {f"pretrain/ppo_{k}": v for k, v in stats.items()}
                scalars["pretrain/frames_per_s"] = batch.numel() / (time.time() - tick)
                if records is not None:
                    scalars["pretrain/control_follow_rate"] = records["success"].float().mean().item()
                logger.log(scalars, step=counters["frames"])
                checkpoint(in_flight)
            collector.shutdown()
        run.save_weights({"actor": actor.state_dict(), "critic": critic.state_dict()}, "control_random_goals.pt")
        counters["stage"] = "evaluate_unaligned"
        checkpoint()

    if counters["stage"] == "evaluate_unaligned":
        print("evaluating the unaligned pair on held-out maps")
        results["unaligned"] = evaluate_pair("unaligned")
        if cfg.eval_every:  # the same maps as the alignment's evaluations: the curve starts at the unaligned pair
            logger.log({"eval/success_rate": results["unaligned"]["success_rate"]}, step=counters["frames"])
        counters["stage"] = "align" if cfg.mode != "unaligned" else "done"
        checkpoint()

    # ---- stage 2: alignment -----------------------------------------------------------------
    if counters["stage"] == "align" and counters["iteration"] < cfg.iterations:
        print(f"aligning: {cfg.iterations} iterations of PPO on the planner's goals, then the {cfg.loss} planner loss "
              "on the controller's outcomes")
        if cfg.mode == "two-stage":  # fine-tuning a pre-trained planner: smaller steps
            for group in planner_optim.param_groups:
                group["lr"] = cfg.lr_align
        planner.project_samples = cfg.align_projected_samples
        collector = follow(deployed_planner(cfg, planner, task, cfg.seed), robustness_fn=robustness_fn)
        # with groups, the planner phase's own robots: planner_group_size in a row share a map and start
        group_env = make_env(cfg, train_pool, cfg.planner_batch, seed=cfg.seed + 1,
                             start_groups=cfg.planner_group_size) if grouped else None
        in_flight = ((collector, group_env) if grouped else (collector,)) if exact else ()
        resume_collection(*in_flight)
        batches = iter(collector)
        reward_scale = reward_h_scale(cfg, task)
        phi_embeddings = encode_pool_maps(planner, train_pool.mask) if cfg.planner_phi_steps else None
        progress = tqdm(range(counters["iteration"], cfg.iterations), desc=f"aligning ({cfg.loss})",
                        initial=counters["iteration"], total=cfg.iterations)
        for iteration in progress:
            tick, frames_before = time.time(), counters["frames"]
            # control phase: the planner is frozen, PPO on goals drawn from its plans
            planner.eval()
            collector.transform.deployed_plans = cfg.align_on_deployed_plans
            plan_stats, control_stats = [], {}
            for _ in range(cfg.control_batches):
                control, records = next(batches)
                counters["frames"] += control.numel()
                control_stats = ppo_phase(control)
                if records is not None:
                    plan_stats.append(records.select("success", "robustness", "reward_h"))
            # planner phase: the controller is frozen, the planner loss on the plans it follows
            planner.train()
            collector.transform.deployed_plans = False  # policy gradients need sampled plans
            loss_stats = {}
            for _ in range(cfg.planner_updates):
                if grouped:  # one episode per sampled plan, planner_group_size plans per (map, start)
                    records, _ = run_episodes(group_env, planner, actor, cfg.subgoal_budget, robustness_fn,
                                              sample_plans=True)
                    records["plan_group"] = records["env_index"] // cfg.planner_group_size
                    counters["frames"] += int(records["steps"].sum())
                else:
                    pending = []
                    while sum(r.batch_size[0] for r in pending) < cfg.planner_batch:
                        control, records = next(batches)
                        counters["frames"] += control.numel()
                        if records is not None and records["plan_sampled"].any():
                            pending.append(records[records["plan_sampled"]])
                    records = torch.cat(pending, 0)
                plan_stats.append(records.select("success", "robustness", "reward_h"))
                records["reward_h"] = records["reward_h"] / reward_scale
                loss_stats = {k: float(v.float().mean()) for k, v in
                              planner_step(planner_loss, planner_optim, records, max_grad_norm=1.0).items()}
            for _ in range(cfg.planner_phi_steps):  # sample-free: phi and the obstacles need no robot
                _, rho = pretraining.hinge_step(phi_embeddings, *random_starts(), cfg.temperature)
                loss_stats["phi_steps_satisfaction"] = (rho > 0).float().mean().item()
            # a control-only iteration follows deployed plans: logged apart, so that train/success_rate (the
            # score samples_to_converge reads) keeps one meaning along the run
            prefix = "train/" if cfg.planner_updates else "train/control_"
            scalars = {f"train/planner_{k}": v for k, v in loss_stats.items()}
            scalars.update({f"train/ppo_{k}": v for k, v in control_stats.items()})
            scalars["train/frames_per_s"] = (counters["frames"] - frames_before) / (time.time() - tick)
            success = float("nan")
            if plan_stats:
                seen = torch.cat(plan_stats, 0)
                success = success_flags(seen)[2].float().mean().item()
                scalars.update({f"{prefix}success_rate": success, f"{prefix}reward_h": seen["reward_h"].mean().item()})
            logger.log(scalars, step=counters["frames"])
            progress.set_postfix(sr=f"{success:.3f}", lam=f"{float(planner_loss.lagrangian()):.2f}",
                                 frames=counters["frames"])
            counters["iteration"] = iteration + 1
            if cfg.eval_every and counters["iteration"] % cfg.eval_every == 0:
                # before the checkpoint: a run resumed from it continues with the random states after this
                logger.log({"eval/success_rate": held_out(progress=False)[0].success_rate}, step=counters["frames"])
                if cfg.align_keep_best:
                    keep_if_best(counters["iteration"])
            checkpoint(in_flight)
        collector.shutdown()
    if counters["stage"] == "align":
        if cfg.align_keep_best and (run.path / BEST_ALIGNED).exists():
            best = load_file(run.path / BEST_ALIGNED, BEST_ALIGNED)
            for module, key in ((planner, "planner"), (actor, "actor"), (critic, "critic")):
                module.load_state_dict(best[key])
            print(f"keeping the pair of alignment iteration {best['iteration']} "
                  f"(validation SR {best['validation_success_rate']:.3f}, the highest)")
        counters["stage"] = "evaluate_aligned"
        checkpoint()
    if counters["stage"] == "evaluate_aligned":
        print("evaluating the aligned pair on held-out maps")
        results["aligned"] = evaluate_pair("aligned")
        counters["stage"] = "done"
        checkpoint()

    # ---- report -----------------------------------------------------------------------------
    return run.write_report(results, {"frames": counters["frames"], "iteration": counters["iteration"],
                                      "trained_at_commits": counters["commits"],
                                      "resumed": saved is not None, "threads": threads,
                                      "wall_clock_s": time.time() - start_time})


if __name__ == "__main__":
    main(parse_config())
