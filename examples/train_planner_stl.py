"""Planner-only training on phi (the "unaligned" planner of the paper's Table I; section 4-A-1).

Gradient ascent on the sound smooth robustness phi(tau) of a task spec, ``task & G[0,T] avoid``
(eq. 8, ``avoid`` from each map's SDF), for the planning policy of eq. 6 on random maps: the
lambda * phi(tau) term of eq. 4 without the control feedback. Evaluation uses the *exact*
robustness of the deterministic plan (``tanh(loc)``) on held-out maps and starts.

    python examples/train_planner_stl.py --task loop --preset turtlebot3
    python examples/train_planner_stl.py --task signal --time-budget-s 900 --out-dir runs/planner_signal

Reads top to bottom: config, maps (train / validation / test pools), planner, the loop (sample
starts -> plan -> phi -> step), then the held-out test, a CSV log (torchrl ``CSVLogger``),
checkpoints (resumed automatically) and a plot of sample plans on held-out maps.
"""

from __future__ import annotations

import argparse
import dataclasses
import hashlib
import json
import math
import os
import time
from dataclasses import dataclass, field
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import torch  # noqa: E402
from tensordict import TensorDict  # noqa: E402
from torchrl.envs.utils import ExplorationType, set_exploration_type  # noqa: E402
from torchrl.record.loggers.csv import CSVLogger  # noqa: E402
from tqdm.auto import tqdm  # noqa: E402

from dscrl.checkpoint import load_checkpoint, load_file, save_atomic  # noqa: E402
from dscrl.maps import PRESETS, LayoutGenerator, MapPool, pixel_to_world  # noqa: E402
from dscrl.memory import keep_freed_memory  # noqa: E402
from dscrl.planner import BestOfNPlans, MapEncoder, PlanningPolicy, RefinedPlans, exact_phi_score, plan_score  # noqa: E402
from dscrl.planner.phi_training import PhiPretraining, draw_hard_starts  # noqa: E402
from dscrl.tasks import TASK_NAMES, make_task  # noqa: E402


GROUPS = {
    "task": "the task and its maps",
    "planner": "the planning policy (eq. 6) and its deployed plan",
    "training": "the training loop: gradient ascent on phi",
    "loss": "what the loss asks of a plan",
    "evaluation": "held-out evaluation and kept weights",
    "run": "threads, output folder, resuming",
}


def option(default, group: str, help: str):
    """A Config field with its --help text and its argument group."""
    return field(default=default, metadata={"group": group, "help": help})


@dataclass
class Config:
    task: str = option("sequence", "task", f"the task spec, one of {', '.join(TASK_NAMES)}")
    preset: str = option("turtlebot3", "task", "the map preset (dscrl.maps.PRESETS): turtlebot3 or doggo")
    horizon: int = option(0, "task", "subgoals per plan, T (0: the task's default horizon)")
    train_maps: int = option(1024, "task", "maps the planner trains on")
    val_maps: int = option(512, "task", "validation maps: picking the kept weights looks at these, never at the test maps")
    test_maps: int = option(1000, "task", "held-out test maps, each with one start")
    delta_g: float = option(0.2, "planner", "metres: the largest deviation per coordinate between subgoals (eq. 6)")
    d_model: int = option(64, "planner", "width of the planner's decoder")
    dim_feedforward: int = option(128, "planner", "width of the decoder's feed-forward layers")
    num_layers: int = option(2, "planner", "decoder layers")
    refine_passes: int = option(1, "planner", "refinement passes: each probes the map at the plan the last one left "
                                "and corrects it (PlanningPolicy(refine_passes=N))")
    refine_local: bool = option(False, "planner", "the refinement's corrections move single subgoals, not the path "
                                "after them (PlanningPolicy(refine_local=True))")
    max_queries: int = option(12, "planner", "learned step queries at most (each decodes ceil(T / this) steps)")
    hypotheses: int = option(1, "planner", "> 1: K plans per start from one decoder pass, trained winner-takes-all, the "
                             "one with the highest exact phi deployed (PlanningPolicy(hypotheses=K))")
    others_weight: float = option(0.05, "planner", "with --hypotheses > 1: weight of the mean over all K beside the "
                                  "winner's hinge")
    hypothesis_split: str = option("queries", "planner", "with --hypotheses > 1: K rows through the whole decoder "
                                   "(queries) or one pass whose last head emits K plans (heads: the cost of one plan)")
    init_scale: float = option(0.1, "planner", "initial std of the pre-tanh deviations")
    plan_clearance: float = option(0.015, "planner", "metres beyond the robot radius every deterministic subgoal keeps "
                                   "(PlanningPolicy's min_clearance; < 0: no projection, the paper's deployment)")
    plan_segments: int = option(3, "planner", "with the projection: points inside every segment it also keeps clear "
                                "(1: the midpoint; 0: subgoals only)")
    maps_per_batch: int = option(32, "training", "train maps per step ...")
    starts_per_map: int = option(8, "training", "... times this many random starts on each")
    hard_fraction: float = option(0.0, "training", "> 0: this share of each step's maps are replayed (map, start) "
                                  "pairs whose last sampled plan fell short of the margin (0: all at random)")
    lr: float = option(3e-3, "training", "Adam learning rate at the start")
    lr_end: float = option(3e-4, "training", "learning rate at the end of the budget (geometric decay from --lr)")
    max_steps: int = option(4000, "training", "gradient steps at most")
    time_budget_s: float = option(840.0, "training", "seconds of training wall clock at most")
    temperature_start: float = option(100.0, "training", "sound-semantics temperature at the start, 1/m (a soft-min "
                                      "over n steps sits up to log(n)/T below the exact min) ...")
    temperature_end: float = option(400.0, "training", "... ramped geometrically to this at the end")
    seed: int = option(0, "training", "seed of the maps' split, the starts and the weights")
    margin: float = option(0.03, "loss", "metres: train on min(phi - margin, 0), pushing every plan past a margin")
    avoid_weight: float = option(3.0, "loss", "weight of the per-subgoal obstacle hinge (dscrl.planner.phi_training)")
    avoid_margin: float = option(0.07, "loss", "metres beyond the robot radius the hinge asks (< 0: --margin)")
    avoid_segments: int = option(0, "loss", "the hinge also at this many points inside every segment (0: subgoals only)")
    avoid_inflation: float = option(0.0, "loss", "metres: > 0 trains on phi with every obstacle grown by this, so plans "
                                    "take routes with that much room; phi is still reported on the real map")
    init_from: str = option("", "training", "start from these PlanningPolicy weights (e.g. a planner_best.pt)")
    ema_decay: float = option(0.995, "evaluation", "> 0: evaluate and keep an exponential moving average of the weights")
    eval_every: int = option(100, "evaluation", "steps between two validation evaluations")
    stop_at: float = option(0.0, "evaluation", "> 0: stop once this fraction of validation plans satisfy phi "
                            "(0: use the whole budget)")
    test_candidates: int = option(0, "evaluation", "> 1: also report the best of this many plans by exact phi "
                                  "(BestOfNPlans: sample and verify) beside the deterministic plan")
    test_refine_steps: int = option(200, "evaluation", "> 0: also report the deterministic plans refined by this many "
                                    "Adam steps on phi where they fall short of the margin (RefinedPlans)")
    threads: int = option(2, "run", "torch threads")
    out_dir: str = option("", "run", "output folder (default runs/planner_<task>_<preset>)")
    pool_cache: str = option("runs/map_pools", "run", "folder where generated map pools are kept for reruns")
    resume: bool = option(True, "run", "resume from the output folder's checkpoint when there is one (true/false)")


def parse_config() -> Config:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    types = {"int": int, "float": float, "str": str, "bool": lambda s: s.lower() in ("1", "true", "yes")}
    sections = {name: parser.add_argument_group(name, text) for name, text in GROUPS.items()}
    for f in dataclasses.fields(Config):
        sections[f.metadata["group"]].add_argument(
            "--" + f.name.replace("_", "-"), type=types[str(f.type)], default=f.default,
            help=f"{f.metadata['help']} (default: {f.default!r})")
    cfg = Config(**vars(parser.parse_args()))
    if cfg.task not in TASK_NAMES:
        parser.error(f"--task must be one of {', '.join(TASK_NAMES)}, got {cfg.task!r}")
    if cfg.preset not in PRESETS:
        parser.error(f"--preset must be one of {', '.join(PRESETS)}, got {cfg.preset!r}")
    cfg.out_dir = cfg.out_dir or f"runs/planner_{cfg.task}_{cfg.preset}"
    return cfg


def batch_of(pool: MapPool, embedding: torch.Tensor, idx: torch.Tensor, x0: torch.Tensor) -> TensorDict:
    return TensorDict({("map", "mask"): pool.mask[idx], ("map", "extent"): pool.extent[idx],
                       ("map", "sdf"): pool.sdf[idx], ("map", "embedding"): embedding[idx], "x0": x0}, [len(idx)])


def free_start_bank(pool: MapPool, per_map: int, clearance: float, generator) -> torch.Tensor:
    """``per_map`` random starts per map with SDF >= clearance, ``[N * per_map, 2]`` (map-major), drawn
    once: pixel centres of free cells (a half-cell safety added to the clearance) jittered in their cell."""
    h, w = pool.mask.shape[-2:]
    out = []
    for n in range(len(pool.mask)):
        cell = float(pool.extent[n, 2] - pool.extent[n, 0]) / w
        free = torch.nonzero(pool.sdf[n] >= clearance + cell).float()
        pick = free[torch.randint(len(free), (per_map,), generator=generator)]
        pick = pick + (torch.rand(per_map, 2, generator=generator) - 0.5)
        out.append(pixel_to_world(pick, pool.extent[n].float(), (h, w)))
    return torch.cat(out).float()


@torch.no_grad()
def satisfaction(planner, task, pool, embedding, chunk=250):
    """Exact phi(tau) of the deterministic plan from each map's own start -> ([N] robustness, plans)."""
    rho, plans = [], []
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        for lo in range(0, len(pool.mask), chunk):
            idx = torch.arange(lo, min(lo + chunk, len(pool.mask)))
            td = planner(batch_of(pool, embedding, idx, pool.starts[idx].float()))
            rho.append(task.robustness(td["plan"], pool.sdf_at(idx), semantics="exact"))
            plans.append(td["plan"])
    return torch.cat(rho), torch.cat(plans)


@torch.no_grad()
def hypothesis_satisfaction(planner, task, pool, embedding, chunk=250):
    """Exact phi(tau) > 0 of each hypothesis' own deterministic plan, ``[N, K]`` bool, the
    hypothesis the planner keeps per map ``[N]`` (how much the choice among K adds to any one
    plan), and the plans ``[N, K, T+1, 2]``."""
    held, kept, every = [], [], []
    for lo in range(0, len(pool.mask), chunk):
        idx = torch.arange(lo, min(lo + chunk, len(pool.mask)))
        x0, extent = pool.starts[idx].float(), pool.extent[idx].float()
        raw, _, maps = planner.hypothesis_params(pool.mask[idx], extent, x0, embedding[idx], pool.sdf[idx],
                                                 with_maps=True)
        k = raw.shape[1]
        loc = torch.stack([planner.project_deployed(x0, raw[:, h], pool.sdf[idx], extent) for h in range(k)], dim=1)
        plans = planner.plan_from_pretanh(x0.repeat_interleave(k, 0), loc.flatten(0, 1))
        held.append(task.robustness(plans, pool.sdf_at(idx.repeat_interleave(k)), semantics="exact").view(-1, k) > 0)
        kept.append(planner.choose_hypothesis(x0, raw, *maps, project=True)[0])
        every.append(plans.view(len(idx), k, *plans.shape[1:]))
    return torch.cat(held), torch.cat(kept), torch.cat(every)


def plot_plans(path, task, pool, plans, rho, n=8, maps=None, hypotheses=None, held=None):
    """The kept plan of ``n`` held-out maps (``maps``: which; default the first), green where phi > 0;
    with ``hypotheses [N, K, T+1, 2]`` and ``held [N, K]`` also every hypothesis, thin (dashed
    where it violates phi)."""
    maps = list(range(min(n, len(pool.mask)))) if maps is None else list(maps)[:n]
    n = len(maps)
    cols = 4
    fig, axes = plt.subplots(math.ceil(n / cols), cols, figsize=(3.2 * cols, 3.2 * math.ceil(n / cols)))
    for cell, ax in enumerate(axes.flat):
        if cell >= n:  # a grid cell with no map left to show
            ax.axis("off")
            continue
        k = maps[cell]
        xmin, ymin, xmax, ymax = pool.extent[k].tolist()
        ax.imshow(pool.mask[k].numpy(), extent=(xmin, xmax, ymin, ymax), origin="upper", cmap="Greys")
        for region in task.regions:
            ax.add_patch(plt.Circle(region.center, region.radius, color="tab:blue", alpha=0.35))
            ax.text(*region.center, region.name, ha="center", va="center", fontsize=8)
        for h in range(0 if hypotheses is None else hypotheses.shape[1]):
            q = hypotheses[k, h].numpy()
            ax.plot(q[:, 0], q[:, 1], "-" if held[k, h] else "--", color="tab:gray", lw=0.7, alpha=0.8)
        p = plans[k].numpy()
        ax.plot(p[:, 0], p[:, 1], ".-", color="tab:red" if rho[k] <= 0 else "tab:green", ms=3, lw=1)
        ax.plot(p[0, 0], p[0, 1], "k^", ms=6)
        ax.set_title(f"map {k}: phi = {rho[k]:+.3f}", fontsize=9)
        ax.set_xlim(xmin, xmax), ax.set_ylim(ymin, ymax), ax.set_xticks([]), ax.set_yticks([])
    fig.suptitle(f"{task.name}: deterministic plans on held-out maps (green: phi > 0)" + (
        "" if hypotheses is None else f"\nthe kept one of {hypotheses.shape[1]} hypotheses (grey; dashed: phi <= 0), "
                                      "maps where one of them fails (if any)"))
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def plot_learning_curve(out: Path, title: str):
    """Validation satisfaction and training loss against steps, from the CSV log."""
    def read(name):
        f = out / "train" / "scalars" / f"{name}.csv"
        rows = [line.split(",") for line in f.read_text().split()] if f.exists() else []
        return [int(float(r[0])) for r in rows], [float(r[1]) for r in rows]

    fig, ax = plt.subplots(figsize=(6, 3.5))
    ax.plot(*read("val_satisfaction"), "o-", ms=3, label="validation: exact phi > 0 (deterministic)")
    ax.plot(*read("sound_satisfaction"), lw=0.8, alpha=0.6, label="train batch: sound phi > 0 (sampled)")
    ax.set_xlabel("step"), ax.set_ylabel("fraction satisfied"), ax.set_ylim(0, 1.02)
    loss_ax = ax.twinx()
    loss_ax.plot(*read("loss"), color="tab:gray", lw=0.8, label="loss")
    loss_ax.set_ylabel("loss (m)")
    ax.legend(loc="center right", fontsize=8)
    ax.set_title(title, fontsize=10)
    fig.tight_layout()
    fig.savefig(out / "learning_curve.png", dpi=110)
    plt.close(fig)


def main(cfg: Config) -> dict:
    t_script = time.perf_counter()
    torch.set_num_threads(cfg.threads)
    torch.manual_seed(cfg.seed)
    keep_freed_memory()  # tensors reuse freed memory instead of page-faulting (dscrl.memory)
    out = Path(cfg.out_dir)
    out.mkdir(parents=True, exist_ok=True)
    task = make_task(cfg.task, preset=cfg.preset, **({"horizon": cfg.horizon} if cfg.horizon else {}))
    clearance = PRESETS[cfg.preset].robot_radius
    if cfg.avoid_inflation < 0:
        raise ValueError(f"--avoid-inflation must be >= 0 metres, got {cfg.avoid_inflation}")
    if not 0.0 <= cfg.hard_fraction < 1.0:
        raise ValueError(f"--hard-fraction must be in [0, 1), got {cfg.hard_fraction}")
    # the spec trained on: the task with obstacles grown (avoid reads sdf - (radius + inflation))
    train_task = dataclasses.replace(task, robot_radius=task.robot_radius + cfg.avoid_inflation)

    # --- maps: disjoint seeds for train / validation / test pools, regions kept free by the generator
    gen = LayoutGenerator.from_preset(cfg.preset, keep_free=task.keep_free)

    def pool(num_maps, seed):  # generated once per (preset, regions, size, seed), then read from disk
        key = hashlib.sha1(repr((cfg.preset, task.keep_free, num_maps, seed)).encode()).hexdigest()[:10]
        path = Path(cfg.pool_cache) / f"pool_{cfg.preset}_{key}.pt"
        if path.exists():
            return MapPool.load(path)
        maps = MapPool.generate(gen, num_maps, seed=seed)
        path.parent.mkdir(parents=True, exist_ok=True)
        maps.save(path)
        return maps

    train_pool = pool(cfg.train_maps, cfg.seed)
    val_pool = pool(cfg.val_maps, cfg.seed + 1_000_003)
    test_pool = pool(cfg.test_maps, cfg.seed + 2_000_003)

    # --- planner: frozen pre-trained encoder, so each map's embedding is computed once
    encoder = MapEncoder.pretrained(on_missing="pretrain")
    planner = PlanningPolicy(horizon=task.horizon, delta_g=cfg.delta_g, encoder=encoder,
                             d_model=cfg.d_model, dim_feedforward=cfg.dim_feedforward, num_layers=cfg.num_layers,
                             max_queries=cfg.max_queries, init_scale=cfg.init_scale,
                             refine_passes=cfg.refine_passes, refine_local=cfg.refine_local,
                             min_clearance=(clearance + cfg.avoid_inflation + cfg.plan_clearance
                                            if cfg.plan_clearance >= 0 else None),
                             clear_segments=cfg.plan_segments, hypotheses=cfg.hypotheses,
                             hypothesis_split=cfg.hypothesis_split,
                             hypothesis_score=exact_phi_score(train_task))
    if cfg.init_from:
        planner.load_state_dict(load_file(cfg.init_from, "--init-from"))
    embed = {name: torch.cat([planner.encode_maps(p.mask[i:i + 256]) for i in range(0, len(p.mask), 256)])
             for name, p in (("train", train_pool), ("val", val_pool), ("test", test_pool))}
    bank = 64
    start_bank = free_start_bank(train_pool, bank, clearance, torch.Generator().manual_seed(cfg.seed))
    optimizer = torch.optim.Adam(planner.decoder_parameters(), lr=cfg.lr)
    # the schedules and the weights' average (what is evaluated, kept and deployed), over the time budget
    pretraining = PhiPretraining(planner, optimizer, train_task, train_pool, cfg.lr, cfg.lr_end,
                                 cfg.temperature_start, cfg.temperature_end, cfg.margin, cfg.avoid_weight,
                                 cfg.avoid_margin if cfg.avoid_margin >= 0 else None, cfg.avoid_segments,
                                 cfg.others_weight, cfg.ema_decay)
    evaluated = pretraining.averaged
    logger = CSVLogger(exp_name="train", log_dir=str(out))
    ckpt_path = out / "checkpoint.pt"
    step, elapsed, best = 0, 0.0, -1.0
    last_rho = torch.full((cfg.train_maps, bank), float("inf"))  # each bank start's last sound phi (inf: unseen)
    if cfg.resume and ckpt_path.exists():
        ckpt = load_checkpoint(ckpt_path)
        planner.load_state_dict(ckpt["planner"]), optimizer.load_state_dict(ckpt["optimizer"])
        pretraining.load_state_dict(ckpt)  # the weights' average, when the checkpoint has one
        step, elapsed, best = ckpt["step"], ckpt["elapsed"], ckpt["best"]
        last_rho = ckpt.get("last_rho", last_rho)
        print(f"resumed from {ckpt_path} at step {step} ({elapsed:.0f} s trained)")

    hard_maps = round(cfg.hard_fraction * cfg.maps_per_batch)
    gen_t = torch.Generator().manual_seed(cfg.seed + step)
    bar = tqdm(total=cfg.max_steps, initial=step, desc=f"planner {cfg.task}")
    t_start = time.perf_counter() - elapsed
    while step < cfg.max_steps and time.perf_counter() - t_start < cfg.time_budget_s:
        frac = min(1.0, (time.perf_counter() - t_start) / cfg.time_budget_s)
        temperature = pretraining.schedule(frac)[1]  # logged below
        map_idx = torch.randint(cfg.train_maps, (cfg.maps_per_batch,), generator=gen_t)
        idx = map_idx.repeat_interleave(cfg.starts_per_map)
        start_idx = torch.randint(bank, idx.shape, generator=gen_t)
        replay = draw_hard_starts(last_rho, cfg.margin, hard_maps, cfg.starts_per_map, gen_t)
        if replay is not None:  # the step's first maps are replayed hard (map, start) pairs
            map_idx[:hard_maps] = replay[0]
            idx = map_idx.repeat_interleave(cfg.starts_per_map)
            start_idx[:len(replay[1])] = replay[1]
        x0 = start_bank[idx * bank + start_idx]
        # reparameterised tau, hinge on the sound robustness: -E[min(phi - margin, 0)]
        loss, rho = pretraining.step(frac, embed["train"], map_idx, x0)
        last_rho[idx, start_idx] = rho
        step += 1
        bar.update(1)
        if step % 10 == 0:
            logger.log_scalar("loss", loss.item(), step)
            logger.log_scalar("sound_satisfaction", (rho > 0).float().mean().item(), step)
            logger.log_scalar("temperature", temperature, step)
        if step % cfg.eval_every == 0:
            # kept weights: the spec trained on (with --avoid-inflation, the grown obstacles')
            val_rho, _ = satisfaction(evaluated, train_task, val_pool, embed["val"])
            val_sat = (val_rho > 0).float().mean().item()
            elapsed = time.perf_counter() - t_start
            logger.log_scalar("val_satisfaction", val_sat, step)
            logger.log_scalar("wall_s", elapsed, step)
            bar.set_postfix(loss=f"{loss.item():.4f}", val=f"{val_sat:.3f}", T=f"{temperature:.0f}")
            save_atomic({"planner": planner.state_dict(), "optimizer": optimizer.state_dict(), "step": step,
                        "elapsed": elapsed, "best": max(best, val_sat), "config": dataclasses.asdict(cfg),
                        "last_rho": last_rho,
                        **pretraining.state_dict()}, ckpt_path)
            if val_sat >= best:  # ties go to the later, longer-trained weights
                best = val_sat
                save_atomic(evaluated.state_dict(), out / "planner_best.pt")
            if cfg.stop_at > 0 and val_sat >= cfg.stop_at:
                break
    bar.close()
    train_wall = time.perf_counter() - t_start
    if (out / "planner_best.pt").exists():
        planner.load_state_dict(torch.load(out / "planner_best.pt", weights_only=True))

    # --- held-out test: 1,000 new maps and their starts, exact phi of the deterministic plan
    planner.hypothesis_score = exact_phi_score(task)  # hypotheses are chosen on the real map, not the grown one
    rho, plans = satisfaction(planner, task, test_pool, embed["test"])
    if cfg.test_candidates > 1:  # reported apart: a search over the planner's samples, not the planner alone
        best_of_n = BestOfNPlans(planner, plan_score(task), cfg.test_candidates,
                                 generator=torch.Generator().manual_seed(cfg.seed))
        t_best = time.perf_counter()
        rho_best, _ = satisfaction(best_of_n, task, test_pool, embed["test"])
        t_best = time.perf_counter() - t_best
    if cfg.test_refine_steps > 0:  # reported apart too: a test-time optimisation of the planner's plans
        t_refined = time.perf_counter()
        rho_refined, _ = satisfaction(RefinedPlans(planner, task, steps=cfg.test_refine_steps, margin=cfg.margin),
                                      task, test_pool, embed["test"])
        t_refined = time.perf_counter() - t_refined
    if cfg.hypotheses > 1:
        held, kept, every = hypothesis_satisfaction(planner, task, test_pool, embed["test"])
    worst_clearance = task.avoid_predicate(test_pool.sdf_at(torch.arange(len(test_pool.mask))))(plans).amin(-1)
    obstacle_misses = worst_clearance[worst_clearance <= 0]
    # the training maps with their own starts: a planner far better here than on the test maps overfits,
    # one as good underfits (it needs capacity or optimisation, not more maps)
    train_rho, _ = satisfaction(planner, task, train_pool, embed["train"])
    result = {"task": cfg.task, "preset": cfg.preset, "horizon": task.horizon, "hypotheses": cfg.hypotheses, "steps": step,
              "train_wall_s": round(train_wall, 1), "test_maps": cfg.test_maps,
              "test_satisfaction": (rho > 0).float().mean().item(), "test_median_robustness": rho.median().item(),
              **({"avoid_inflation": cfg.avoid_inflation, "test_satisfaction_inflated": (train_task.robustness(
                  plans, test_pool.sdf_at(torch.arange(len(test_pool.mask))), semantics="exact") > 0).float().mean().item()}
                 if cfg.avoid_inflation > 0 else {}),
              # why a plan fails: a subgoal inside an obstacle's robot-radius band, or the regions' windows
              "test_fail_obstacle": (worst_clearance <= 0).float().mean().item(),
              "test_fail_regions_only": ((rho <= 0) & (worst_clearance > 0)).float().mean().item(),
              # how deep those subgoals are (metres inside the band, quantiles 10/25/50/75/90%): near misses or crossings
              "test_fail_obstacle_depth_m": (torch.quantile(-obstacle_misses, torch.tensor([0.1, 0.25, 0.5, 0.75, 0.9]))
                                             .round(decimals=3).tolist() if len(obstacle_misses) else []),
              "train_satisfaction": (train_rho > 0).float().mean().item(),
              # each hypothesis on its own, and how often each is the one kept
              **({"test_satisfaction_per_hypothesis": held.float().mean(0).tolist(),
                  "test_satisfaction_any_hypothesis": held.any(1).float().mean().item(),
                  "test_kept_share_per_hypothesis": torch.bincount(kept, minlength=cfg.hypotheses).div(len(kept)).tolist()}
                 if cfg.hypotheses > 1 else {}),
              **({f"test_satisfaction_best_of_{cfg.test_candidates}": (rho_best > 0).float().mean().item(),
                  f"test_best_of_{cfg.test_candidates}_s": round(t_best, 1)} if cfg.test_candidates > 1 else {}),
              **({"test_satisfaction_refined": (rho_refined > 0).float().mean().item(),
                  "test_refined_s": round(t_refined, 1)} if cfg.test_refine_steps > 0 else {}),
              "val_best": best, "total_wall_s": round(time.perf_counter() - t_script, 1),
              "load_avg_1min": os.getloadavg()[0]}
    logger.log_scalar("test_satisfaction", result["test_satisfaction"], step)
    plot_plans(out / "plans.png", task, test_pool, plans, rho)
    if cfg.hypotheses > 1:
        plot_plans(out / "hypotheses.png", task, test_pool, plans, rho, maps=(~held.all(1)).nonzero().flatten().tolist() or None,
                   hypotheses=every, held=held)
    plot_learning_curve(out, f"planner-only training on phi: {cfg.task}, {cfg.preset}")
    (out / "result.json").write_text(json.dumps(result, indent=2))
    print(json.dumps(result))
    return result


if __name__ == "__main__":
    main(parse_config())
