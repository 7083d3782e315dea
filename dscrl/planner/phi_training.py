"""Planner-only training on phi: the lambda * phi(tau) term of eq. 4 without control feedback.

One optimiser step of the "unaligned" planner of the paper's Table I, shared by
``examples/train_planner_stl.py`` and the two-stage co-learning recipe: reparameterised plans for
M maps x K starts (rows grouped map-major, so each map's embedding is attended once), their sound
smooth robustness phi(tau) (a lower bound of the exact one, so phi_sound > 0 proves satisfaction),
and the hinge ``relu(margin - phi)``: every plan is pushed past a small margin, and plans already
past it stop pulling on the weights.
"""

from __future__ import annotations

import torch


def phi_hinge_step(planner, optimizer, task, pool, embedding: torch.Tensor, map_index: torch.Tensor,
                   x0: torch.Tensor, temperature: float, margin: float = 0.03, max_grad_norm: float = 1.0):
    """One step on ``mean(relu(margin - phi_sound(tau)))``; returns ``(loss, rho)`` (``rho`` detached).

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
    """
    starts_per_map = x0.shape[0] // map_index.shape[0]
    if starts_per_map * map_index.shape[0] != x0.shape[0]:
        raise ValueError(f"x0 holds {x0.shape[0]} starts, not a multiple of the {map_index.shape[0]} maps")
    rows = map_index.repeat_interleave(starts_per_map)
    plans = planner.sample(pool.mask[rows], pool.extent[rows].float(), x0, embedding=embedding[map_index])
    rho = task.robustness(plans["plan"], pool.sdf_at(rows), semantics="sound", temperature=temperature)
    loss = torch.relu(margin - rho).mean()
    optimizer.zero_grad(set_to_none=True)
    loss.backward()
    torch.nn.utils.clip_grad_norm_(planner.decoder_parameters(), max_grad_norm)
    optimizer.step()
    return loss.detach(), rho.detach()
