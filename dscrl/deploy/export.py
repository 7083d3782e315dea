"""Export a trained planning + control pair for a robot: ONNX (or ``torch.export``) files and their JSON.

What is exported is what the paper deploys on the TurtleBot3 (section 5-C, Table II):

* **the planner** (section 4-A-2, eq. 6): obstacle mask ``M``, its signed distance field, the map's
  extent and the start ``x0`` -> the deterministic plan ``tau = (g_0, ..., g_T)``, exactly as
  :class:`~dscrl.planner.PlanningPolicy` gives it under ``ExplorationType.DETERMINISTIC``: the frozen
  encoder, the decoder with its refinement pass, ``u = loc``, and the clearance projection of the
  deployed plan (:meth:`~dscrl.planner.PlanningPolicy.project_clear` at every clearance level, with
  the same early exits, as ``torch.while_loop`` so the exported graph stops where the eager planner
  does). It is two graphs: ``planner_map`` (:class:`PlannerMap`: what a plan reads of its map, once
  per map) and ``planner`` (:class:`PlannerFromMap`: those tensors and the start -> the plan, per
  replan). The SDF is an input because a distance transform is not an ONNX operator;
  :mod:`dscrl.deploy.runtime` computes it with :class:`dscrl.maps.SignedDistanceField`.
* **the controller** (section 4-B): observation, current subgoal in the robot frame, and the extra
  inputs the run's controller was trained with (the next subgoal, the share of the subgoal's step
  budget spent) -> the mean action, ``tanh(loc)`` scaled to the action bounds (what the torchrl
  ``TanhNormal`` actor gives under ``ExplorationType.DETERMINISTIC``).

Deployment wrappers of the recipe (``BestOfNPlans``, ``RefinedPlans``, ``WidePassagePlans``) and the
collision monitor are not part of the exported graphs; ``deploy.json`` records which of them the
run used. Planners with ``hypotheses > 1`` (chosen by exact phi) are refused for now.

``deploy.json`` names every input and output with its shape, dtype and unit, and the robot's
constants the runtime needs (speed limits, control period, goal radius, LiDAR beams).
"""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path

import torch
import torch.nn.functional as F
from torch import nn

from dscrl.checkpoint import CheckpointError, load_checkpoint, previous_path
from dscrl.provenance import git_commit

__all__ = ["shipped_names", "checkpoint_state", "resolve_source", "load_pair", "PlannerMap", "PlannerFromMap", "DeterministicPlanner",
           "MeanActionController", "export_pair", "DEPLOY_JSON"]

DEPLOY_JSON = "deploy.json"
FORMATS = ("onnx", "torch")
OPSET = 18

def shipped_names() -> list[str]:
    """The shipped pairs a source may name (``robot/task``, :func:`dscrl.pretrained.available`)."""
    from dscrl.pretrained import available

    return available()


def resolve_source(source: str | Path) -> Path:
    """The checkpoint file of ``source``: a run folder (its ``checkpoint.pt``) or a checkpoint file
    (a shipped pair's name is read by :func:`load_pair` from the package instead)."""
    path = Path(source)
    if path.is_dir():
        path = path / "checkpoint.pt"
        if not path.exists() and not previous_path(path).exists():  # load_checkpoint falls back to the previous copy
            raise FileNotFoundError(f"{source} is a folder without a checkpoint.pt: pass a run folder of "
                                    "`dscrl train` or a checkpoint file")
        return path
    if path.is_file():
        return path
    known = ", ".join(shipped_names()) or "none shipped yet"
    raise FileNotFoundError(f"{source} is neither a run folder, a checkpoint file nor the name of shipped "
                            f"weights (known names: {known})")


def checkpoint_state(source: str | Path) -> dict:
    """What :func:`load_pair` reads: a shipped pair's aligned weights and config when ``source``
    names one (``turtlebot3/loop``), else the checkpoint of :func:`resolve_source`, read by
    :func:`dscrl.checkpoint.load_checkpoint` (``weights_only=True``; a corrupt or missing latest
    file falls back to its previous copy, as ``dscrl eval`` and ``--resume`` do)."""
    if str(source) in shipped_names():
        from dscrl.pretrained import load_pair as load_shipped

        shipped = load_shipped(str(source))
        planner, actor = shipped.state_dicts("aligned")
        return {"config": shipped.config, "planner": planner, "actor": actor}
    try:
        return load_checkpoint(resolve_source(source))
    except CheckpointError as problem:  # the CLI's callers report ValueError in one line
        raise ValueError(str(problem)) from None


def load_pair(source: str | Path):
    """``(cfg, task, env, planner, actor)`` of a run, a checkpoint or a shipped pair (:func:`checkpoint_state`),
    the planner and the actor in eval mode; ``env`` is a one-robot env of the run's options (it
    gives the observation layout, the action bounds and the robot's constants)."""
    from dscrl.maps import LayoutGenerator, MapPool
    from dscrl.recipes.colearn import config_from_checkpoint, load_planner, make_controller, make_env
    from dscrl.tasks import make_task

    state = checkpoint_state(source)
    missing = {"config", "planner", "actor"} - set(state) if isinstance(state, dict) else {"config", "planner", "actor"}
    if missing:
        found = sorted(state)[:8] if isinstance(state, dict) else type(state).__name__
        raise ValueError(f"{source} is not a `dscrl train` checkpoint: it lacks {sorted(missing)} (found {found})")
    cfg = config_from_checkpoint(state)
    task = make_task(cfg.task, preset=cfg.robot, horizon=cfg.horizon or None)
    pool = MapPool.generate(LayoutGenerator.from_preset(cfg.robot, keep_free=task.keep_free), num_maps=1,
                            resolution=cfg.resolution, seed=0, progress=False)
    env = make_env(cfg, pool, 1, seed=0)
    planner = load_planner(cfg, task, state["planner"]).eval()
    actor, _ = make_controller(cfg, env)
    actor.load_state_dict(state["actor"])
    return cfg, task, env, planner.eval(), actor.eval()


# ----------------------------------------------------------------------------- the planner
def _while(keep_going, body, state: tuple) -> tuple:
    """``while keep_going(*state): state = body(*state)``: a Python loop when run eagerly,
    ``torch.while_loop`` (an ONNX ``Loop``, its body written once) while being exported."""
    if torch.compiler.is_exporting():
        from torch._higher_order_ops.while_loop import while_loop

        return tuple(while_loop(keep_going, body, state))
    while bool(keep_going(*state)):
        state = body(*state)
    return state


def _decoder_layer(layer, x: torch.Tensor, kv: torch.Tensor) -> torch.Tensor:
    """:class:`dscrl.planner.policy._DecoderLayer`'s forward with the map's cross-attention keys and
    values ``kv = layer.kv_cross(memory)`` ``[M, N, 2 d]`` given: the same operations in the same
    order, so the same values (tested with ``torch.equal``)."""
    b, t, d = x.shape
    q, k, v = layer.qkv_self(layer.norm_self(x)).chunk(3, dim=-1)
    a = F.scaled_dot_product_attention(layer._heads(q), layer._heads(k), layer._heads(v))
    x = x + layer.out_self(a.transpose(1, 2).reshape(b, t, d))
    m = kv.shape[0]
    k, v = kv.chunk(2, dim=-1)
    q = layer.q_cross(layer.norm_cross(x)).reshape(m, (b // m) * t, d)
    a = F.scaled_dot_product_attention(layer._heads(q), layer._heads(k), layer._heads(v))
    x = x + layer.out_cross(a.transpose(1, 2).reshape(b, t, d))
    return x + layer.ff(layer.norm_ff(x))


def _check_one_hypothesis(planner) -> None:
    if planner.hypotheses != 1:
        raise ValueError(f"the planner proposes hypotheses={planner.hypotheses} plans per start and keeps one by "
                         "exact phi; exporting that choice is not supported yet (export a planner with one "
                         "hypothesis)")


class PlannerMap(nn.Module):
    """What a :class:`~dscrl.planner.PlanningPolicy`'s plans read of their map, computed once per map:
    ``(mask [1, S, S], sdf [1, S, S], extent [1, 4])`` -> the map's tensors named in
    :attr:`output_names`:

    * ``memory_kv`` ``[2 L, 1, N, 2 d]``: each decoder layer's (then each refinement layer's)
      cross-attention keys and values of the frozen encoder's tokens (figure 2; the encoder, the
      token projection and ``kv_cross`` depend on the map only);
    * ``probe_features`` ``[1, P, g, g]`` and ``probe_clearance`` ``[1, 3, S, S]``: the images the
      refinement probe reads (``PlanningPolicy._probe``; with ``refine`` only);
    * ``field`` ``[1, 3, S, S]``: the SDF (eq. 7, metres) and its x- and y-slopes, which the
      clearance projection reads.

    A robot's map seldom changes between replans, so the runtime keeps these and runs only
    :class:`PlannerFromMap` per replan."""

    def __init__(self, planner):
        super().__init__()
        _check_one_hypothesis(planner)
        self.planner = planner
        self.output_names = ["memory_kv", *(["probe_features", "probe_clearance"] if planner.refine else []), "field"]

    def _encode(self, mask: torch.Tensor) -> torch.Tensor:
        """The frozen encoder's embedding of ``mask``. A mask smaller than the encoder's resolution
        is first resampled here by the encoder's own rule (``F.interpolate(mode="area")``, each
        output cell the mean of the one or two input cells it overlaps along each axis), as two
        mean-of-two gathers: torch.onnx writes the area mode as a ``GatherND`` over every output
        cell, which costs onnxruntime several milliseconds at 64 -> 224. On a 0/1 mask every sum
        and halving is exact, so the embedding is the encoder's own (tested with ``torch.equal``)."""
        encoder = self.planner.encoder
        side, resolution = mask.shape[-1], encoder.resolution
        if mask.shape[-2] != side or side >= resolution:
            return encoder(mask)
        cells = torch.arange(resolution)
        first = cells * side // resolution                       # adaptive pooling's window [first, last]
        last = ((cells + 1) * side + resolution - 1) // resolution - 1
        x = mask.to(torch.float32)
        x = (x.index_select(-2, first) + x.index_select(-2, last)) * 0.5
        x = (x.index_select(-1, first) + x.index_select(-1, last)) * 0.5
        return encoder(x)

    def forward(self, mask: torch.Tensor, sdf: torch.Tensor, extent: torch.Tensor) -> tuple[torch.Tensor, ...]:
        from dscrl.planner.policy import _field_and_slope

        planner = self.planner
        lo, hi = extent[:, :2], extent[:, 2:]
        embedding = self._encode(mask)
        memory = planner.token_proj(embedding) + planner.token_pos
        layers = [*planner.layers, *(planner.refine_layers if planner.refine else [])]
        memory_kv = torch.stack([layer.kv_cross(memory) for layer in layers])
        field = _field_and_slope(sdf, mask.shape[0], lo, hi)
        if not planner.refine:
            return memory_kv, field
        m, _, c = embedding.shape
        g = planner.encoder.token_grid
        features = planner.probe_proj(embedding.transpose(1, 2).reshape(m, c, g, g))
        clearance = torch.cat([(field[:, :1] / 0.2).clamp(-2.0, 2.0), field[:, 1:]], dim=1)
        return memory_kv, features, clearance, field


class PlannerFromMap(nn.Module):
    """The deterministic plan from a start on a map :class:`PlannerMap` read (eq. 6):
    ``(*map tensors, extent [1, 4], x0 [1, 2]) -> plan [1, T+1, 2]``: the decoder with its
    refinement pass, ``u = loc``, and the deployed plan's clearance projection
    (:meth:`~dscrl.planner.PlanningPolicy.project_clear` at every clearance level, then the
    subgoals-only fallback), with the planner's early exits.

    The widest level runs first, alone (a trained planner's plan is mostly clear after it). Where
    it is not, the narrower levels and the fallback run as one batch, a row each, in one loop:
    each row moves as the planner's own projection at that level moves it (the rows do not
    interact), a finished row stops moving, and the loop stops once the plan is decided (the first
    level, widest first, that ends clear has ended and every wider one has ended not clear, or no
    level held and the fallback has ended), so those cost the passes of the slowest deciding row
    instead of the sum over the levels. As rows stop mattering to the plan (a row matters while it
    is an open level wider than the first that ended clear, or the fallback while none has), the
    ones that still do go on in smaller batches, ``tiers`` rows (default 3, then 2) and at last
    one: a pass costs about 0.06 ms plus 0.04 ms a row through onnxruntime at T = 60 (224 x 224, 3
    segment points), and the slowest replans are those where a few rows run on for tens of
    passes."""

    def __init__(self, planner, patience: int = 8, tracking_passes: int = 4, tiers: tuple[int, ...] = (3, 2)):
        super().__init__()
        _check_one_hypothesis(planner)
        if list(tiers) != sorted(set(tiers), reverse=True) or any(rows < 2 for rows in tiers):
            raise ValueError(f"tiers must be decreasing row counts above 1, got {tiers}")
        self.planner = planner
        self.patience, self.tracking_passes, self.tiers = int(patience), int(tracking_passes), tuple(tiers)
        levels = planner.clearance_levels if planner.min_clearance is not None else []
        self.register_buffer("levels", torch.tensor(levels, dtype=torch.float32), persistent=False)

    def forward(self, *tensors: torch.Tensor) -> torch.Tensor:
        planner = self.planner
        if planner.refine:
            memory_kv, features, clearance, field, extent, x0 = tensors
        else:
            (memory_kv, field, extent, x0), features, clearance = tensors, None, None
        # copies, not views of one tensor: a loop body's inputs may not alias each other
        lo, hi = extent[:, :2].clone(), extent[:, 2:].clone()
        out = self._decode(memory_kv, features, clearance, x0, lo, hi)          # [B, T, 1, 4]
        loc = out[:, :, 0, :2].contiguous()
        if planner.min_clearance is not None:
            loc = self._project(x0, loc, field, lo, hi)
        return planner.plan_from_pretanh(x0, loc)

    def _decode(self, memory_kv, features, clearance, x0, lo, hi):
        """``PlanningPolicy._decode`` (one hypothesis) on the map's keys, values and probe images."""
        from dscrl.planner.policy import _sample_at

        planner = self.planner
        x0_normalised = 2.0 * (x0 - lo) / (hi - lo) - 1.0
        x = planner.step_queries + planner.start_embed(planner.fourier(x0_normalised)).unsqueeze(1)
        for i, layer in enumerate(planner.layers):
            x = _decoder_layer(layer, x, memory_kv[i])
        b, steps = x.shape[0], planner.num_queries * planner.steps_per_query
        out = planner.head(planner.norm_out(x)).view(b, steps, -1, 4)[:, : planner.horizon]
        if planner.refine:
            first_plan = planner.plan_from_pretanh(x0, out[:, :, 0, :2].contiguous())
            points = first_plan[:, 1:]
            probe = torch.cat([_sample_at(image, points, lo, hi) for image in (features, clearance)], dim=-1)
            probe = F.pad(probe, (0, 0, 0, steps - planner.horizon)).reshape(b, planner.num_queries, -1)
            x = x + planner.probe_embed(probe)
            for i, layer in enumerate(planner.refine_layers):
                x = _decoder_layer(layer, x, memory_kv[len(planner.layers) + i])
            out = out + planner.refine_head(planner.refine_norm(x)).view(b, steps, -1, 4)[:, : planner.horizon]
        return out

    # PlanningPolicy._project and project_clear, with masks where those set finished rows aside
    def _project(self, x0, loc, field, lo, hi):
        planner = self.planner
        b = x0.shape[0]
        done = torch.zeros(b, dtype=torch.bool, device=x0.device)
        if len(planner.clearance_levels) == 1 and not planner.clear_segments:
            return self._project_clear(x0, loc, field, lo, hi, planner.clearance_levels[0], 0, done)
        # the widest level alone first: a trained planner's plans are mostly clear after it, and one
        # row per pass costs less than a batch of them once the plan is long (T = 60: a third)
        widest = self._project_clear(x0, loc, field, lo, hi, planner.clearance_levels[0], planner.clear_segments, done)
        done = self._holds(widest, x0, field, lo, hi)
        out = torch.where(done.view(-1, 1, 1), widest, loc)
        levels = self.levels.shape[0] - 1
        if levels == 0:
            fallback = self._project_clear(x0, loc, field, lo, hi, planner.min_clearance, 0, done)
            return torch.where(done.view(-1, 1, 1), out, fallback)
        groups = levels + 1  # the narrower levels, widest first, then the fallback (subgoals only, to min_clearance)

        def per_group(t):  # rows group-major: row k B + b is start b in group k
            return t.repeat(groups, *([1] * (t.dim() - 1)))

        clearance = torch.cat([self.levels[1:], self.levels.new_full((1,), planner.min_clearance)])
        clearance = clearance.repeat_interleave(b).view(-1, 1, 1)
        fallback = torch.arange(groups * b, device=x0.device) >= levels * b
        group_field = field if field.shape[0] == 1 else per_group(field)
        group_lo, group_hi = per_group(lo), per_group(hi)
        candidates = self._project_clear(per_group(x0), per_group(loc), group_field, group_lo, group_hi, clearance,
                                         planner.clear_segments, per_group(done), levels=levels, fallback=fallback)
        clear = self._holds(candidates, per_group(x0), group_field, group_lo, group_hi).view(groups, b)
        candidates = candidates.view(groups, b, *loc.shape[1:])
        for level in range(levels):  # widest first; a plan keeps the first level after which it holds min_clearance
            out = torch.where((clear[level] & ~done).view(-1, 1, 1), candidates[level], out)
            done = done | clear[level]
        return torch.where(done.view(-1, 1, 1), out, candidates[levels])

    def _holds(self, loc, x0, field, lo, hi):
        """Whether each plan keeps ``min_clearance`` at its subgoals and segment points ``[B]``."""
        planner = self.planner
        points = planner._clearance_points(planner.plan_from_pretanh(x0, loc))
        return self._read(field, points, lo, hi)[..., 0].amin(dim=1) >= planner.min_clearance

    @staticmethod
    def _read(field, points, lo, hi):
        from dscrl.planner.policy import _sample_at

        return _sample_at(field, points, lo, hi)

    def _project_clear(self, x0, loc, field, lo, hi, clearance, segments: int, done, levels: int | None = None,
                       fallback: torch.Tensor | None = None):
        """:meth:`PlanningPolicy.project_clear` of the plans not ``done`` (those keep ``loc``) to
        ``clearance`` (a number, or one per row ``[R, 1, 1]``). With ``levels``, the rows are
        groups of the same starts: ``levels`` clearance levels widest first, then the rows
        ``fallback`` marks, which keep their subgoals clear and not the segment points (the
        segment points' shortfall is zero there: the subgoals-only projection's moves, and its
        total, summed over the subgoals alone); the loop stops once every start's plan is decided
        (:class:`PlannerFromMap`). Once at most ``tiers[0]`` rows of each start can still change
        which plan it gets, those go on alone, then ``tiers[1]``, ..., then one
        (:meth:`_fewer_rows`): the rows do not interact, so the plans are the same, at fewer
        rows' cost per pass."""
        planner = self.planner
        t = loc.shape[1]
        kept = None
        if fallback is not None:  # 1 at the points a row keeps clear, 0 at a fallback row's segment points
            kept = torch.cat([torch.ones_like(fallback, dtype=loc.dtype).view(-1, 1).expand(-1, t),
                              (~fallback).to(loc.dtype).view(-1, 1).expand(-1, t * segments)], dim=1).unsqueeze(-1)
        iterations = planner.clearance_iterations
        best = torch.full((x0.shape[0],), math.inf, dtype=loc.dtype, device=loc.device)
        state = (torch.zeros((), dtype=torch.int64, device=loc.device), loc, best, torch.zeros_like(best), done.clone(),
                 torch.zeros_like(done))
        if levels is None:
            return self._until_ended(self._pass(x0, field, lo, hi, clearance, segments, fallback, kept), state)
        groups = levels + 1
        b = x0.shape[0] // groups
        # rows are group-major (row k B + j: start j in group k); group `levels` is the fallback
        group = torch.arange(groups, device=loc.device, dtype=loc.dtype).repeat_interleave(b)
        constants, first_outside = (x0, field, lo, hi, clearance, fallback, kept), loc.new_full((b,), groups)
        picked, out = torch.arange(groups * b, device=loc.device), loc
        tiers = [rows for rows in self.tiers if rows < groups] + [1]
        for rows, until in zip([groups, *tiers], [*tiers, 0]):
            if rows < groups:  # the rows that matter, widest first, then rows held still
                state, group, constants, first_outside, chosen = self._fewer_rows(state, group, constants, first_outside,
                                                                                  levels, rows)
                picked = picked.index_select(0, chosen)
            x0_, field_, lo_, hi_, clearance_, fallback_, kept_ = constants
            step = self._pass(x0_, field_, lo_, hi_, clearance_, segments, fallback_, kept_)
            state = _while(self._more_than(until, group, first_outside, levels, iterations), step, state)
            out = out.index_copy(0, picked, state[1])
        return out

    @staticmethod
    def _mattering(done, clear, group, first_outside, levels: int):
        """Which rows can still change their start's plan ``[R / B, B]``: open levels wider than
        the first level that ended clear, and the fallback while no level has. ``group`` is each
        row's level (``levels``: the fallback), ``first_outside`` the first level that ended
        clear among the rows set aside (``levels + 1``: none). A start's plan is decided once none
        of its rows matters, and a row that does not matter never comes to (ended rows stay
        ended)."""
        b = first_outside.shape[0]
        group, ended, clear = group.view(-1, b), done.view(-1, b), clear.view(-1, b)
        first = torch.where(ended & clear & (group < levels), group, torch.full_like(group, levels + 1)).amin(dim=0)
        first = torch.minimum(first, first_outside)
        return ~ended & (group < first), first

    def _more_than(self, until: int, group, first_outside, levels: int, iterations: int):
        """The loop's condition: some start has more than ``until`` rows that matter."""
        def keep_going(i, loc, best, stalls, done, clear):
            matters, _ = self._mattering(done, clear, group, first_outside, levels)
            return (i < iterations) & (matters.to(torch.int32).sum(dim=0) > until).any()
        return keep_going

    def _fewer_rows(self, state, group, constants, first_outside, levels: int, rows: int):
        """``rows`` of each start's rows in ``state``: those that matter, widest first, then rows
        held still (ended) where fewer matter; returns the new state, each row's group, the
        per-row constants, the first level set aside that ended clear, and the rows chosen. The
        rows do not interact and a row that does not matter never comes to, so the plans are the
        whole batch's, at ``rows`` rows' cost per pass."""
        i, loc, best, stalls, done, clear = state
        matters, first = self._mattering(done, clear, group, first_outside, levels)     # [R / B, B]
        b = first_outside.shape[0]
        rank = matters.to(loc.dtype) * (levels + 1) - group.view(-1, b)
        order = rank.topk(rows, dim=0).indices                                          # [rows, B]
        held = (~matters.gather(0, order)).reshape(-1)
        chosen = (order * b + torch.arange(b, device=loc.device)).reshape(-1)

        def row(t):
            return t if t is None or t.shape[0] == 1 else t.index_select(0, chosen)

        state = (i, row(loc), row(best), row(stalls), row(done) | held, row(clear))
        return state, row(group), tuple(row(t) for t in constants), first, chosen

    def _until_ended(self, step, state):
        """``loc`` after the passes of ``step`` from ``state``, run until every row has ended or
        the projection's pass limit is reached."""
        iterations = self.planner.clearance_iterations
        return _while(lambda i, loc, best, stalls, done, clear: (i < iterations) & ~done.all(), step, state)[1]

    def _pass(self, x0, field, lo, hi, clearance, segments: int, fallback, kept):
        """One pass of :meth:`PlanningPolicy.project_clear` over the rows, with masks for the rows
        that have ended: ``(i, loc, best, stalls, done, clear) -> the same, one pass on``."""
        planner = self.planner
        limit = planner.delta_g * (1.0 - 1e-3)
        start, min_clearance = x0.unsqueeze(1).clone(), planner.min_clearance
        # onnxruntime runs every node of a Loop body on every pass, so the map's grid_sample frame
        # (_sample_at's slices and differences, 6 nodes a pass) is read here once; the samples are
        # _sample_at's floats. Copies: a loop body's inputs may not alias each other.
        from dscrl.planner.policy import _grid_frame, _sample_in_frame

        frame = tuple(number.clone() for number in _grid_frame(lo, hi))

        def step(i, loc, best, stalls, done, clear):
            t = loc.shape[1]
            full = planner.plan_from_pretanh(x0, loc)
            plan = full[:, 1:]
            read = _sample_in_frame(field, planner._clearance_points(full, segments), frame)
            shortfall = torch.relu(clearance - read[..., :1])
            if fallback is None:
                total = shortfall.flatten(1).sum(dim=1)
            else:
                shortfall = shortfall * kept
                total = torch.where(fallback, shortfall[:, :t].flatten(1).sum(dim=1), shortfall.flatten(1).sum(dim=1))
            improved = total < 0.99 * best  # best starts at inf: the first pass sets it, as the planner's does
            best = torch.where(improved, total, best)
            stalls = torch.where(improved, torch.zeros_like(stalls), stalls + 1)
            active = (total > 0) & (stalls < self.patience) & ~done
            # a row that ends here keeps this pass's plan: whether it is clear decides the level
            clear = read[..., 0].amin(dim=1) >= min_clearance
            push = shortfall * F.normalize(read[..., 1:], dim=-1, eps=1e-6)
            target = plan + push[:, :t]
            if segments:  # a segment's shortest inside point moves both its ends
                inside_push = push[:, t:].unflatten(1, (t, segments))
                worst = shortfall[:, t:, 0].unflatten(1, (t, segments)).argmax(-1)
                mid = inside_push.gather(2, worst[..., None, None].expand(-1, -1, 1, 2)).squeeze(2)
                target = target + mid + F.pad(mid[:, 1:], (0, 0, 0, 1))
            deviation = target - torch.cat([start, target[:, :-1]], dim=1)
            # the tracking sweeps of a plan with a move beyond eq. 6's bound
            exceeds = deviation.abs().amax(dim=(1, 2), keepdim=True) > limit
            tracked_target, tracked = target, deviation
            for _ in range(self.tracking_passes):
                excess = tracked - tracked.clamp(-limit, limit)
                tracked_target = tracked_target + F.pad(excess[:, 1:], (0, 0, 0, 1))
                tracked = tracked_target - torch.cat([start, tracked_target[:, :-1]], dim=1)
            previous = torch.cat([start, tracked_target[:, :-1]], dim=1)
            for _ in range(self.tracking_passes):
                tracked = (tracked_target - previous).clamp(-limit, limit)
                previous = torch.cat([start, start + tracked[:, :-1].cumsum(dim=1)], dim=1)
            deviation = torch.where(exceeds, tracked, deviation)
            moved = torch.atanh(deviation / planner.delta_g)
            return i + 1, torch.where(active.view(-1, 1, 1), moved, loc), best, stalls, ~active, clear

        return step


class DeterministicPlanner(nn.Module):
    """A :class:`~dscrl.planner.PlanningPolicy`'s deterministic plan on tensors only (one map):
    ``(mask [B, H, W], sdf [B, H, W], extent [B, 4], x0 [B, 2]) -> plan [B, T+1, 2]`` (eq. 6), with
    the deployed plan's clearance projection: :class:`PlannerMap` then :class:`PlannerFromMap`,
    the two graphs ``dscrl export`` writes. The same plans as the planner to float rounding (tested
    to 1e-5 m; bit for bit on some CPUs), as graphs whose loops stop where the planner's do."""

    def __init__(self, planner, patience: int = 8, tracking_passes: int = 4, tiers: tuple[int, ...] = (3, 2)):
        super().__init__()
        self.map = PlannerMap(planner)
        self.from_map = PlannerFromMap(planner, patience, tracking_passes, tiers)

    def forward(self, mask: torch.Tensor, sdf: torch.Tensor, extent: torch.Tensor, x0: torch.Tensor) -> torch.Tensor:
        return self.from_map(*self.map(mask, sdf, extent), extent, x0)


# ----------------------------------------------------------------------------- the controller
class MeanActionController(nn.Module):
    """The control policy's mean action: the goal-conditioned MLP's ``loc``, ``tanh`` and scaled to
    ``[low, high]`` (the deterministic sample of the actor's ``TanhNormal``, section 4-B)."""

    def __init__(self, actor):
        super().__init__()
        module = actor.module[0]  # the TensorDictModule writing loc and scale
        self.network = module.module
        self.input_keys = [key if isinstance(key, str) else "_".join(key) for key in module.in_keys]
        dist = actor.module[1].distribution_kwargs  # the TanhNormal's bounds
        low, high = torch.as_tensor(dist["low"], dtype=torch.float32), torch.as_tensor(dist["high"], dtype=torch.float32)
        self.register_buffer("centre", (high + low) / 2)
        self.register_buffer("half_width", (high - low) / 2)

    def forward(self, *inputs: torch.Tensor) -> torch.Tensor:
        loc, _ = self.network(*inputs)
        return self.centre + self.half_width * torch.tanh(loc)


# ----------------------------------------------------------------------------- metadata
def _tensor(name: str, shape, units: str, dtype: str = "float32") -> dict:
    return {"name": name, "shape": list(shape), "dtype": dtype, "units": units}


_CONTROL_INPUT_UNITS = {
    "observation": "x, y (metres, map frame), sin theta, cos theta, then the LiDAR ranges divided by max_range "
                   "(beam k at theta + 2 pi k / num_beams)",
    "goal_obs": "current subgoal in the robot frame, metres (ahead, left)",
    "next_goal_obs": "the subgoal after the current one in the robot frame, metres (the last one repeats)",
    "subgoal_time": "steps spent on the current subgoal / subgoal_budget, in [0, 1]",
}


def describe(cfg, task, env, planner, controller: MeanActionController, source: Path, fmt: str) -> dict:
    """The ``deploy.json`` dictionary of an exported pair."""
    base = env.base_env if hasattr(env, "base_env") else env
    side = int(cfg.resolution)
    horizon = planner.horizon
    suffix = ".onnx" if fmt == "onnx" else ".pt2"
    observation_dim = env.observation_spec["observation"].shape[-1]
    shapes = {"observation": [1, observation_dim], "goal_obs": [1, 2], "next_goal_obs": [1, 2], "subgoal_time": [1, 1]}
    low, high = (controller.centre - controller.half_width).tolist(), (controller.centre + controller.half_width).tolist()
    layers = len(planner.layers) * (2 if planner.refine else 1)
    grid, d_model = planner.encoder.token_grid, planner.token_proj.out_features
    map_outputs = [_tensor("memory_kv", [layers, 1, grid * grid, 2 * d_model],
                           "each decoder layer's, then each refinement layer's, cross-attention keys and values of "
                           "the map tokens (no unit)")]
    if planner.refine:
        map_outputs += [_tensor("probe_features", [1, planner.probe_proj.out_channels, grid, grid],
                                "the refinement probe's learned map features (no unit)"),
                        _tensor("probe_clearance", [1, 3, side, side], "sdf / 0.2 m clamped to +-2, then the sdf's "
                                "x- and y-slopes (metres per metre)")]
    map_outputs.append(_tensor("field", [1, 3, side, side], "the sdf (metres), then its x- and y-slopes (metres per "
                               "metre); rows as the mask's"))
    goal_radius = cfg.goal_radius if cfg.goal_radius > 0 else float(getattr(base, "goal_radius", 0.1))
    robot = {"preset": cfg.robot, "radius": task.robot_radius, "control_period": float(base.control_period),
             "goal_radius": goal_radius, "subgoal_budget": int(cfg.subgoal_budget)}
    if hasattr(base, "model"):  # TurtleBot3
        robot.update(model=base.model.name, max_linear_velocity=base.model.max_linear_velocity,
                     max_angular_velocity=base.model.max_angular_velocity, num_beams=int(base.num_beams),
                     max_range=float(base.max_range), forward_only=bool(cfg.forward_only))
    return {
        "format": fmt,
        "source": str(source),
        "commit": git_commit(),
        "task": {"name": cfg.task, "horizon": horizon, "formula": str(task.formula),
                 "regions": [{"name": r.name, "center": list(r.center), "radius": r.radius} for r in task.regions]},
        "robot": robot,
        "planner_map": {
            "file": "planner_map" + suffix,
            "inputs": [
                _tensor("mask", [1, side, side], "1 = obstacle (occupied or unknown), 0 = free; row 0 at ymax"),
                _tensor("sdf", [1, side, side], "metres to the nearest obstacle at each cell centre (negative inside; "
                        "dscrl.maps.SignedDistanceField(mask, extent).field)"),
                _tensor("extent", [1, 4], "metres: xmin, ymin, xmax, ymax of the map (square cells)"),
            ],
            "outputs": map_outputs,
        },
        "planner": {
            "file": "planner" + suffix,
            "inputs": [*(_tensor(spec["name"], spec["shape"], f"planner_map's {spec['name']}") for spec in map_outputs),
                       _tensor("extent", [1, 4], "metres: xmin, ymin, xmax, ymax of the map (square cells)"),
                       _tensor("x0", [1, 2], "metres, map frame: the start g_0")],
            "outputs": [_tensor("plan", [1, horizon + 1, 2], "metres, map frame: subgoals g_0..g_T (g_0 = x0)")],
            "delta_g": planner.delta_g,
            "min_clearance": planner.min_clearance,
            "preferred_clearance": planner.preferred_clearance,
            "clear_segments": planner.clear_segments,
        },
        "controller": {
            "file": "controller" + suffix,
            "inputs": [_tensor(key, shapes[key], _CONTROL_INPUT_UNITS[key]) for key in controller.input_keys],
            "outputs": [_tensor("action", [1, 2], "fractions of the top linear and angular speed (linear, angular)")],
            "action_low": low, "action_high": high,
        },
        "not_exported": {"plan_candidates": cfg.plan_candidates, "plan_refine_steps": cfg.plan_refine_steps,
                         "plan_min_room": cfg.plan_min_room, "collision_monitor": bool(cfg.collision_monitor)},
        "config": dataclasses.asdict(cfg),
    }


# ----------------------------------------------------------------------------- export
def example_inputs(cfg, task, env, planner, controller: MeanActionController, seed: int = 0):
    """One planner input (a map of the run's preset, its SDF, extent and a free start:
    :class:`DeterministicPlanner`'s arguments) and one controller input, as
    ``(planner_args, controller_args)`` tuples of tensors."""
    base = env.base_env if hasattr(env, "base_env") else env
    pool = base.map_pool
    generator = torch.Generator().manual_seed(seed)
    x0 = torch.as_tensor(pool.sample_free_points(torch.zeros(1, dtype=torch.int64), task.robot_radius + 0.02, generator),
                         dtype=torch.float32)
    planner_args = (pool.mask[:1].float(), pool.sdf[:1].float(), pool.extent[:1].float(), x0)
    observation_dim = env.observation_spec["observation"].shape[-1]
    sizes = {"observation": observation_dim, "goal_obs": 2, "next_goal_obs": 2, "subgoal_time": 1}
    controller_args = tuple(torch.rand(1, sizes[key], generator=generator) for key in controller.input_keys)
    return planner_args, controller_args


def export_pair(source: str | Path, out_dir: str | Path, fmt: str = "onnx", verbose: bool = False) -> dict:
    """Write ``planner_map.onnx``, ``planner.onnx``, ``controller.onnx`` (``fmt="torch"``: ``.pt2``
    files of ``torch.export``) and ``deploy.json`` for ``source`` into ``out_dir``; returns the JSON
    dict. The ONNX graphs go through onnxscript's optimiser (constant folding, fusions: a loop body
    keeps about a third of its nodes, and a replan costs less per pass)."""
    if fmt not in FORMATS:
        raise ValueError(f"format must be one of {FORMATS}, got {fmt!r}")
    path = source if str(source) in shipped_names() else resolve_source(source)
    cfg, task, env, planner, actor = load_pair(path)
    planner_module, controller = DeterministicPlanner(planner).eval(), MeanActionController(actor).eval()
    meta = describe(cfg, task, env, planner, controller, path, fmt)
    (mask, sdf, extent, x0), controller_args = example_inputs(cfg, task, env, planner, controller)
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    with torch.no_grad():
        map_args = (mask, sdf, extent)
        from_map_args = (*planner_module.map(*map_args), extent, x0)
        for module, args, part in ((planner_module.map, map_args, "planner_map"),
                                   (planner_module.from_map, from_map_args, "planner"),
                                   (controller, controller_args, "controller")):
            names = [spec["name"] for spec in meta[part]["inputs"]]
            target = out_dir / meta[part]["file"]
            if fmt == "onnx":
                _export_onnx(module, args, target, names, [spec["name"] for spec in meta[part]["outputs"]], verbose)
            else:
                torch.export.save(torch.export.export(module, args, strict=False), target)
    (out_dir / DEPLOY_JSON).write_text(json.dumps(meta, indent=2))
    return meta


def _export_onnx(module, args, target: Path, input_names, output_names, verbose: bool) -> None:
    try:
        import onnxscript  # noqa: F401  (torch.onnx's exporter needs it)
    except ImportError:
        raise ImportError("ONNX export needs the onnx and onnxscript packages: pip install 'dscrl[deploy]' "
                          "(or pip install onnx onnxscript onnxruntime)") from None
    import contextlib
    import io
    import warnings

    quiet = contextlib.nullcontext() if verbose else contextlib.redirect_stdout(io.StringIO())
    with quiet, warnings.catch_warnings():
        if not verbose:
            warnings.simplefilter("ignore")
        program = torch.onnx.export(module, args, dynamo=True, input_names=list(input_names),
                                    output_names=list(output_names), opset_version=OPSET, external_data=False,
                                    verbose=verbose, optimize=True)
    program.save(str(target))
