"""Planner-only training on phi: the lambda * phi(tau) term of eq. 4 without control feedback.

One optimiser step of the "unaligned" planner of the paper's Table I, shared by
``examples/train_planner_stl.py`` and the two-stage co-learning recipe: reparameterised plans for
M maps x K starts (rows grouped map-major, so each map's embedding is attended once), their sound
smooth robustness phi(tau) (a lower bound of the exact one, so phi_sound > 0 proves satisfaction),
and the hinge ``relu(margin - phi)``: every plan is pushed past a small margin, and plans already
past it stop pulling on the weights.

Why a per-step avoid term (``avoid_weight``). phi ends in ``& G[0,T] avoid``, whose (soft) minimum
over time sends its gradient to the plan's *worst* subgoal only: a plan that crosses two obstacles
is fixed one subgoal per step, and the planner learns detours slowly (on the TurtleBot3 tasks the
region windows were met by 95-98% of plans while only 55-78% kept clear of obstacles). The same
hinge applied to every subgoal, ``mean_t relu(margin - avoid(g_t))``, is zero exactly when the
``G avoid`` conjunct holds with the margin, and pushes all offending subgoals at once.

Why segment points too (``avoid_segments``). phi reads the subgoals only, so a plan may put two
subgoals on either side of a gap narrower than the robot needs and still satisfy phi; the robot
then drives through a gap it cannot pass (the co-learning evaluation's collisions and stalls end
1-2 cm beyond the robot radius). The same hinge at K points inside every segment asks for room
along the way, not only at the subgoals. The recipe uses 3 points (``planner_avoid_segments``):
under the paper's deployment, where no projection moves the plan afterwards, the raw plan's
segments are what the robot drives. ``examples/train_planner_stl.py`` keeps 0 by default: for
the planner judged on phi alone, the points cost phi satisfaction (Sequence 99.5% -> 98.9%, Loop
98.5% -> 96.8%, measured once per task).

Why a winner-takes-all hinge for several hypotheses (``PlanningPolicy(hypotheses=K)``). What the
one-plan planner still fails (1-3% of held-out plans, ``docs/results/planner.md``) is mostly a
route through an obstacle that small moves cannot repair, and its samples share that route (the
best of 32 samples barely helps). With K plans per start, each start's loss is that of its best
hypothesis (plus ``others_weight`` times their mean, so no hypothesis is left untrained): a start
one hypothesis already satisfies pulls on none, so the others are free to learn the routes it
misses (multiple-choice learning; Guzman-Rivera et al. 2012, the relaxed form of Rupprecht et al.
2017). The deployed plan is the hypothesis with the highest exact phi.
"""

from __future__ import annotations

import torch

from dscrl.planner.policy import segment_points


def phi_hinge_step(planner, optimizer, task, pool, embedding: torch.Tensor, map_index: torch.Tensor,
                   x0: torch.Tensor, temperature: float, margin: float = 0.03, max_grad_norm: float = 1.0,
                   avoid_weight: float = 0.0, avoid_margin: float | None = None, avoid_segments: int = 0,
                   others_weight: float = 0.05):
    """One step on ``mean(relu(margin - phi_sound(tau))) + avoid_weight * mean_{b,t} relu(avoid_margin - avoid(g_t))``;
    returns ``(loss, rho)`` (``rho`` detached). With a multi-hypothesis planner each start's term
    is ``min_k L_k + others_weight * mean_k L_k`` over its K plans, and ``rho`` is the best of them.

    Args:
        planner: a :class:`~dscrl.planner.PlanningPolicy`.
        optimizer: over ``planner.decoder_parameters()``.
        task: a :class:`dscrl.tasks.Task` (its ``robustness`` binds ``avoid`` to the maps' SDF).
        pool: the :class:`dscrl.maps.MapPool` the maps come from.
        embedding: ``[len(pool), N, C]`` frozen-encoder embeddings of the pool's maps.
        map_index: ``[M]`` maps of this step.
        x0: ``[M * K, 2]`` starts, map-major (rows ``k*K .. (k+1)*K - 1`` on ``map_index[k]``).
        temperature: of the sound semantics.
        margin: metres of robustness every plan is pushed past.
        avoid_weight: weight of the per-subgoal obstacle hinge (0: phi alone).
        avoid_margin: metres of clearance (beyond the robot radius) the per-subgoal hinge asks of
            every subgoal; default ``margin``. A margin above phi's keeps a buffer on held-out maps,
            where the plan's clearance is off by a few centimetres.
        avoid_segments: the hinge also at this many evenly spaced points inside every segment
            (0: at the subgoals only).
        others_weight: with ``planner.hypotheses > 1``, the weight of the mean over all hypotheses
            beside the winner's term (the relaxed winner-takes-all).
    """
    avoid_margin = margin if avoid_margin is None else float(avoid_margin)
    starts_per_map = x0.shape[0] // map_index.shape[0]
    if starts_per_map * map_index.shape[0] != x0.shape[0]:
        raise ValueError(f"x0 holds {x0.shape[0]} starts, not a multiple of the {map_index.shape[0]} maps")
    rows = map_index.repeat_interleave(starts_per_map)
    k = getattr(planner, "hypotheses", 1)
    if k > 1:
        loc, scale = planner.hypothesis_params(pool.mask[rows], pool.extent[rows].float(), x0,
                                               embedding=embedding[map_index], sdf=pool.sdf[map_index])
        pre_tanh = loc + scale * torch.randn_like(loc)                               # [B, K, T, 2]
        plans = planner.plan_from_pretanh(x0.repeat_interleave(k, 0), pre_tanh.flatten(0, 1))
        rows = rows.repeat_interleave(k)                                             # row b K + h: start b
    else:
        plans = planner.sample(pool.mask[rows], pool.extent[rows].float(), x0, embedding=embedding[map_index],
                               sdf=pool.sdf[map_index])["plan"]
    sdf = pool.sdf_at(rows)
    rho = task.robustness(plans, sdf, semantics="sound", temperature=temperature)
    per_plan = torch.relu(margin - rho)
    if avoid_weight:
        avoid = task.avoid_predicate(sdf)
        clearance = avoid(plans)[:, 1:]  # [B, T]: SDF minus the robot radius; g_0 = x0 is fixed
        if avoid_segments:
            clearance = torch.cat([clearance, avoid(segment_points(plans, avoid_segments))], dim=1)
        per_plan = per_plan + avoid_weight * torch.relu(avoid_margin - clearance).mean(dim=1)
    if k > 1:  # each start's best hypothesis, and a little of all of them
        per_plan, rho = per_plan.view(-1, k), rho.view(-1, k).amax(dim=1)
        loss = (per_plan.min(dim=1).values + others_weight * per_plan.mean(dim=1)).mean()
    else:
        loss = per_plan.mean()
    optimizer.zero_grad(set_to_none=True)
    loss.backward()
    torch.nn.utils.clip_grad_norm_(planner.decoder_parameters(), max_grad_norm)
    optimizer.step()
    return loss.detach(), rho.detach()


def draw_random_starts(pool, batch: int, starts_per_map: int, clearance: float,
                       generator: torch.Generator | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """``(map_index [M], x0 [M * starts_per_map, 2])`` for :func:`phi_hinge_step`: ``M = max(1,
    batch // starts_per_map)`` maps of ``pool`` drawn uniformly and ``starts_per_map`` free starts
    on each with ``clearance`` metres to the nearest obstacle (map-major). Several starts share a
    map so that its encoding is reused across them."""
    maps = torch.randint(len(pool), (max(1, batch // starts_per_map),), generator=generator)
    x0 = pool.sample_free_points(maps.repeat_interleave(starts_per_map), clearance, generator)
    return maps, torch.as_tensor(x0, dtype=torch.float32)


def draw_hard_starts(last_rho: torch.Tensor, margin: float, maps: int, starts_per_map: int,
                     generator: torch.Generator | None = None):
    """Hard examples to replay: ``maps`` maps drawn in proportion to their number of hard starts
    (bank starts whose last sampled plan had sound phi below ``margin``), and ``starts_per_map`` of
    each map's hard starts (with replacement). ``last_rho`` is ``[num_maps, bank]`` (``inf`` for a
    start never drawn). Returns ``(map_index [maps], start_index [maps * starts_per_map])``
    (map-major, as :func:`phi_hinge_step` takes them), or ``None`` when no start is hard.

    Why: at the margin most plans of a step already satisfy phi and pull nothing, so the few that
    fail carry the whole gradient; replaying them keeps the hard layouts in every step.
    """
    if last_rho.ndim != 2:
        raise ValueError(f"last_rho must be [num_maps, bank], got {list(last_rho.shape)}")
    if maps < 1:  # no replay asked: skip the scan of the whole record (every step of a default run)
        return None
    hard = last_rho < margin
    if not bool(hard.any()):
        return None
    picked = torch.multinomial(hard.sum(1).float(), maps, replacement=True, generator=generator)
    starts = torch.multinomial(hard[picked].float(), starts_per_map, replacement=True, generator=generator)
    return picked, starts.flatten()


class PhiPretraining:
    """The unaligned planner's pre-training on phi: :func:`phi_hinge_step` with its step size
    decayed geometrically from ``lr`` to ``lr_end`` and the sound semantics' temperature raised
    geometrically from ``temperature`` to ``temperature_end`` over the training's progress (0 to 1:
    the recipe's share of its steps, ``examples/train_planner_stl.py``'s share of its time budget),
    and an exponential moving average of the weights (``ema_decay``) that is what is evaluated and
    handed on.

    Why each: the sound min sits up to log(n) / T below the exact one, so a low temperature early
    gives every subgoal a gradient and a high one late makes phi_sound > margin mean what it says;
    at a fixed step size the hinge's held-out satisfaction swings by +-10 points from one step to
    the next, which the decay and the average both damp.

    Args:
        planner, optimizer, task, pool: as for :func:`phi_hinge_step`.
        lr, lr_end: step size at progress 0 and 1 (``lr_end`` 0: ``lr`` throughout).
        temperature, temperature_end: likewise for the temperature (``temperature_end`` 0: constant).
        margin, avoid_weight, avoid_margin, avoid_segments, others_weight: passed to :func:`phi_hinge_step`.
        ema_decay: weight of the old average per step (0: no average; the weights themselves).

    Example:
        >>> import torch
        >>> from dscrl.maps import LayoutGenerator, MapPool
        >>> from dscrl.planner import PlanningPolicy
        >>> from dscrl.tasks import make_task
        >>> task = make_task("sequence")
        >>> pool = MapPool.generate(LayoutGenerator.from_preset("turtlebot3", keep_free=task.keep_free),
        ...                         num_maps=2, resolution=32, seed=0, progress=False)
        >>> planner = PlanningPolicy(horizon=task.horizon, d_model=16, dim_feedforward=16, num_layers=1)
        >>> optimizer = torch.optim.Adam(planner.decoder_parameters(), lr=3e-3)
        >>> training = PhiPretraining(planner, optimizer, task, pool, lr=3e-3, lr_end=3e-4, avoid_weight=3.0,
        ...                           avoid_segments=3, ema_decay=0.9)
        >>> maps, x0 = draw_random_starts(pool, 4, 2, task.robot_radius + 0.02)
        >>> loss, rho = training.step(0.0, planner.encode_maps(pool.mask), maps, x0)
        >>> rho.shape, optimizer.param_groups[0]["lr"]
        (torch.Size([4]), 0.003)
        >>> sorted(training.weights()) == sorted(planner.state_dict())
        True
    """

    def __init__(self, planner, optimizer, task, pool, lr: float, lr_end: float = 0.0, temperature: float = 100.0,
                 temperature_end: float = 0.0, margin: float = 0.03, avoid_weight: float = 0.0,
                 avoid_margin: float | None = None, avoid_segments: int = 0, others_weight: float = 0.05,
                 ema_decay: float = 0.0):
        from torch.optim.swa_utils import AveragedModel, get_ema_multi_avg_fn

        if not 0.0 <= ema_decay < 1.0:
            raise ValueError(f"ema_decay must be in [0, 1), got {ema_decay}")
        self.planner, self.optimizer, self.task, self.pool, self.margin = planner, optimizer, task, pool, float(margin)
        self.lr, self.lr_end = float(lr), float(lr_end) or float(lr)
        self.temperature, self.temperature_end = float(temperature), float(temperature_end) or float(temperature)
        self.hinge = {"avoid_weight": avoid_weight, "avoid_margin": avoid_margin, "avoid_segments": avoid_segments,
                      "others_weight": others_weight}
        self.ema = (AveragedModel(planner, multi_avg_fn=get_ema_multi_avg_fn(ema_decay), use_buffers=True)
                    if ema_decay > 0 else None)

    def schedule(self, progress: float) -> tuple[float, float]:
        """``(step size, temperature)`` at ``progress`` (0: the first step, 1 and beyond: the last)."""
        frac = min(max(float(progress), 0.0), 1.0)
        return (self.lr * (self.lr_end / self.lr) ** frac,
                self.temperature * (self.temperature_end / self.temperature) ** frac)

    def step(self, progress: float, embedding: torch.Tensor, map_index: torch.Tensor,
             x0: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """One step at ``progress`` of the schedule on the pool's frozen-encoder ``embedding``;
        returns :func:`phi_hinge_step`'s ``(loss, rho)``."""
        lr, temperature = self.schedule(progress)
        for group in self.optimizer.param_groups:
            group["lr"] = lr
        loss, rho = self.hinge_step(embedding, map_index, x0, temperature)
        if self.ema is not None:
            self.ema.update_parameters(self.planner)
        return loss, rho

    def hinge_step(self, embedding: torch.Tensor, map_index: torch.Tensor, x0: torch.Tensor,
                   temperature: float) -> tuple[torch.Tensor, torch.Tensor]:
        """One :func:`phi_hinge_step` with this training's margin and hinges, at the optimiser's
        step size as it is and ``temperature``, without the schedule or the average (the recipe's
        sample-free phi steps during alignment, ``--planner-phi-steps``)."""
        return phi_hinge_step(self.planner, self.optimizer, self.task, self.pool, embedding, map_index, x0,
                              temperature, self.margin, **self.hinge)

    @property
    def averaged(self):
        """The planner whose weights are evaluated and handed on: the average, or the planner itself."""
        return self.planner if self.ema is None else self.ema.module

    def weights(self) -> dict:
        """The weights the pre-training hands on (:attr:`averaged`'s)."""
        return self.averaged.state_dict()

    def state_dict(self) -> dict:
        return {} if self.ema is None else {"ema": self.ema.state_dict()}

    def load_state_dict(self, state: dict) -> None:
        if self.ema is not None and "ema" in state:
            self.ema.load_state_dict(state["ema"])
