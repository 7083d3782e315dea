"""The STL predicate AvoidObstacles of the paper's eq. (8): ``SDF(g_t, M) - margin`` at every step.

``AvoidObstacles = G[0,T] SDF(., M)``; the ``G`` is the formula's job (``dscrl.stl``), this module
gives the predicate underneath it: a path ``[B, T+1, d]`` -> ``[B, T+1]`` reading dims (0, 1),
each path row against its own map when the field holds a batch of maps.
"""

from __future__ import annotations

from dscrl.stl import SDFPredicate

from .sdf import SignedDistanceField

__all__ = ["AvoidObstacles"]


class AvoidObstacles(SDFPredicate):
    """Eq. (8) predicate: ``SDF(path[..., :2]) - margin`` (positive = clear of every obstacle by ``margin``).

    Args:
        sdf: a :class:`SignedDistanceField` over one map (shared by all paths) or over B maps (one per path).
        margin: subtracted from the distance, usually the robot radius, so a positive value means
            the robot's body (not just its centre) is clear.

    Example:
        >>> import numpy as np, torch
        >>> mask = np.zeros((32, 32), dtype=bool); mask[12:20, 12:20] = True
        >>> avoid = AvoidObstacles(SignedDistanceField(mask, (-1, -1, 1, 1)), margin=0.1)
        >>> path = torch.tensor([[[-0.8, 0.0], [0.1, 0.0]]])   # [B=1, T+1=2, 2]
        >>> [round(v, 2) for v in avoid(path)[0].tolist()]   # 0.2 m from the wall; 0.15 m deep
        [0.1, -0.26]
    """

    def __init__(self, sdf: SignedDistanceField, margin: float = 0.0):
        if not isinstance(sdf, SignedDistanceField):
            raise ValueError(f"AvoidObstacles needs a dscrl.maps.SignedDistanceField, got {type(sdf).__name__}")
        super().__init__(sdf, margin=margin, dims=(0, 1))
        self.name = "avoid"

    @property
    def sdf(self) -> SignedDistanceField:
        return self.fn

    def __repr__(self) -> str:
        return f"AvoidObstacles(margin={self.margin}, maps={self.fn.batch_size}, method={self.fn.method!r})"
