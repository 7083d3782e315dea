"""A control-free toy for the planner losses: the planner alone on one fixed map.

Owns :func:`toy_setup` and :func:`sample_plan_batch`, used by the losses' docstring examples, by
their tests and by ``benchmarks/bench_losses.py``. There is no control policy: the control
feedback r^h is replaced by ``-(path length)`` of the plan (shorter plans are "easier to follow"),
so the planner objectives of section 4-A-1 can be compared in isolation, with phi a task of
:mod:`dscrl.tasks` (Loop by default) on one map of the preset.
"""

from __future__ import annotations

import numpy as np
import torch
from tensordict import TensorDict

from dscrl.losses.common import plan_length
from dscrl.maps import LayoutGenerator, SignedDistanceField
from dscrl.planner import MapEncoder, PlanningPolicy
from dscrl.tasks import make_task

__all__ = ["toy_setup", "sample_plan_batch", "path_length_reward"]


def path_length_reward(plan: torch.Tensor, weight: float = 0.1) -> torch.Tensor:
    """r^h of the toy: ``-weight * (length of the plan in metres)``, ``[B]``."""
    return -weight * plan_length(plan)


def toy_setup(
    batch: int = 16,
    task: str = "loop",
    preset: str = "turtlebot3",
    horizon: int = 20,
    delta_g: float = 0.2,
    resolution: int = 64,
    seed: int = 0,
    map_seed: int = 0,
    d_model: int = 64,
    num_layers: int = 2,
    M: int = 2,
    step_query_scale: float | None = None,
):
    """``(planner, task, plan_batch)``: a small random-weight planner, a task, one sampled batch.

    The map is the ``map_seed``-th layout of the preset (its regions kept free of obstacles), the
    start is the layout's start, and the encoder is a small random frozen
    :class:`~dscrl.planner.MapEncoder` (no pre-trained weights needed). ``step_query_scale`` is
    the std of the planner's per-step queries (see the comment in the code).
    """
    torch.manual_seed(seed)
    the_task = make_task(task, preset=preset, horizon=horizon, M=M)
    layout = LayoutGenerator.from_preset(preset, keep_free=the_task.keep_free).sample(
        np.random.default_rng(map_seed)
    )
    mask = torch.as_tensor(layout.rasterize(resolution), dtype=torch.bool)
    extent = torch.tensor(layout.extent, dtype=torch.float32)
    sdf = SignedDistanceField(mask, extent)
    encoder = MapEncoder(channels=(8, 16, 16, 32, 32), resolution=resolution, token_grid=4)
    planner = PlanningPolicy(
        horizon=horizon, delta_g=delta_g, encoder=encoder, d_model=d_model, nhead=4,
        num_layers=num_layers, dim_feedforward=2 * d_model,
    )
    if step_query_scale is not None:
        # Spread of the planner's per-step queries: with tiny ones (0.02, the planner's first
        # release) every step's deviation starts alike and the phi gradient bends them together
        # into a straight line that no Loop window satisfies. None keeps the planner's own init.
        with torch.no_grad():
            planner.step_queries.normal_(0.0, step_query_scale)
    world = {
        "mask": mask,
        "sdf": sdf.field[0],
        "extent": extent,
        "x0": torch.tensor(layout.start, dtype=torch.float32),
    }
    planner.toy_world = world  # plain attribute: not a parameter or buffer
    return planner, the_task, sample_plan_batch(planner, world, batch)


def sample_plan_batch(planner: PlanningPolicy, world: dict, batch: int,
                      path_length_weight: float = 0.1) -> TensorDict:
    """Sample ``batch`` plans on the toy world and attach ``reward_h = -w * (path length)``."""
    td = TensorDict(
        {
            ("map", "mask"): world["mask"].expand(batch, *world["mask"].shape),
            ("map", "sdf"): world["sdf"].expand(batch, *world["sdf"].shape),
            ("map", "extent"): world["extent"].expand(batch, 4),
            "x0": world["x0"].expand(batch, 2),
        },
        batch_size=[batch],
    )
    with torch.no_grad():
        td = planner(td)
    td.set("reward_h", path_length_reward(td["plan"], path_length_weight))
    return td
