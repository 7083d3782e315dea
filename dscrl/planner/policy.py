"""The planning policy pi^h (paper section 4-A-2, figure 2, eq. 6).

Owns :class:`PlanningPolicy`: obstacle mask + start ``x0`` -> plan ``tau = (g_0, ..., g_T)``.

Pipeline (figure 2): mask ``M`` (``dscrl.maps.extract_obstacle_mask`` turns a map image into one,
see :func:`masks_from_images`) -> frozen :class:`~dscrl.planner.encoder.MapEncoder` -> map tokens
``E`` -> a transformer decoder whose learned per-step queries (one per step up to 12 steps, one
per run of ``ceil(T / 12)`` steps beyond, so the cost is flat in T), conditioned on ``x0``
(normalised by the map's extent), self-attend and cross-attend to ``E`` -> a Normal over the
pre-tanh deviations ``u_t`` -> eq. 6 ``dtau/dt = tanh(u_t) * Delta_g`` -> ``g_t = x0 + sum_{s<=t}``.

Step bound: as eq. 6 is written, tanh acts per coordinate, so ``|g_{t+1} - g_t|`` is at most
``delta_g`` in x and in y, and at most ``sqrt(2) * delta_g`` in Euclidean norm.

Distribution (eq. 4's ``P(tau, pi^h)``): ``u_t ~ Normal(loc_t, scale_t)`` independently per step
and coordinate; ``u = loc + scale * noise`` (reparameterised, so phi(tau) can be backpropagated);
``log P(tau) = sum_{t, dim} [log N(u | loc, scale) - log(delta_g (1 - tanh(u)^2))]`` - the density
of the deviations, the change of variables being the tanh squashing and the ``delta_g`` scale.
"""

from __future__ import annotations

import math
import os
import types

import torch
import torch.nn.functional as F
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import InteractionType, TensorDictModuleBase, interaction_type
from torch import nn

from dscrl.planner.encoder import MapEncoder

__all__ = ["PlanningPolicy", "masks_from_images", "tanh_deviation_log_prob"]

_DETERMINISTIC = (InteractionType.DETERMINISTIC, InteractionType.MODE, InteractionType.MEDIAN,
                  InteractionType.MEAN)


def tanh_deviation_log_prob(pre_tanh: torch.Tensor, loc: torch.Tensor, scale: torch.Tensor,
                            delta_g: float) -> torch.Tensor:
    """``log P(tau)`` of eq. 6's deviations ``delta_g * tanh(u)``, ``u ~ N(loc, scale)``: ``[B, T, 2] -> [B]``.

    ``log(1 - tanh(u)^2) = 2 (log 2 - u - softplus(-2u))`` is the overflow-free form, exact where
    ``tanh(u)`` rounds to 1 in float32.
    """
    normal = -0.5 * ((pre_tanh - loc) / scale) ** 2 - scale.log() - 0.5 * math.log(2 * math.pi)
    log_jacobian = math.log(delta_g) + 2.0 * (math.log(2.0) - pre_tanh - F.softplus(-2.0 * pre_tanh))
    return (normal - log_jacobian).sum(dim=(-2, -1))


def segment_points(plan: torch.Tensor, points: int) -> torch.Tensor:
    """``points`` evenly spaced points strictly inside every segment ``g_{t-1} g_t`` of plans
    ``[B, T+1, 2]`` -> ``[B, T * points, 2]`` (segment-major): where a robot driving straight
    between subgoals passes."""
    fractions = torch.arange(1, points + 1, dtype=plan.dtype, device=plan.device) / (points + 1)
    step = (plan[:, 1:] - plan[:, :-1]).unsqueeze(2)                                     # [B, T, 1, 2]
    return (plan[:, :-1].unsqueeze(2) + fractions.view(1, 1, -1, 1) * step).flatten(1, 2)


def masks_from_images(images, **kwargs) -> torch.Tensor:
    """Map images ``[B, H, W, 3]`` (or a list of them) -> obstacle masks ``[B, H, W]`` bool, via
    ``dscrl.maps.extract_obstacle_mask`` (figure 2's mask extraction); kwargs go to it."""
    from dscrl.maps import extract_obstacle_mask

    masks = [torch.as_tensor(extract_obstacle_mask(img, **kwargs), dtype=torch.bool) for img in images]
    return torch.stack(masks)


def _field_and_slope(sdf: torch.Tensor, batch: int, lo: torch.Tensor, hi: torch.Tensor) -> torch.Tensor:
    """``[M, 3, H, W]``: the maps' signed distances (metres) and their x- and y-slopes (central
    differences), for M maps of a batch of ``batch`` rows grouped map-major."""
    m, (h, w) = sdf.shape[0], sdf.shape[-2:]
    size = (hi - lo)[torch.arange(m) * (batch // m)]                                  # [M, 2] of each map
    cell_x, cell_y = (size[:, 0] / w).view(-1, 1, 1, 1), (size[:, 1] / h).view(-1, 1, 1, 1)
    padded = F.pad(sdf.unsqueeze(1), (1, 1, 1, 1), mode="replicate")
    slope_x = (padded[..., 1:-1, 2:] - padded[..., 1:-1, :-2]) / (2 * cell_x)
    slope_y = (padded[..., :-2, 1:-1] - padded[..., 2:, 1:-1]) / (2 * cell_y)        # row 0 is ymax: up is +y
    return torch.cat([sdf.unsqueeze(1), slope_x, slope_y], dim=1)


def _grid_frame(lo: torch.Tensor, hi: torch.Tensor) -> tuple[torch.Tensor, ...]:
    """The per-row numbers ``[B, 1]`` that turn world points into ``grid_sample`` coordinates: the
    map's left and top edges, its width and its height (metres). :func:`_sample_at` reads them for
    each call; a loop that samples one map many times reads them once (``dscrl.deploy.export``)."""
    size = hi - lo
    return lo[:, None, 0], hi[:, None, 1], size[:, None, 0], size[:, None, 1]


def _sample_in_frame(image: torch.Tensor, points: torch.Tensor, frame: tuple[torch.Tensor, ...]) -> torch.Tensor:
    """:func:`_sample_at` with the map's :func:`_grid_frame` given."""
    left, top, width, height = frame
    m, b, t = image.shape[0], points.shape[0], points.shape[1]
    # grid_sample coordinates: x left -> right, y top (ymax) -> bottom, cell edges at +-1.
    u = 2.0 * (points[..., 0] - left) / width - 1.0
    v = 2.0 * (top - points[..., 1]) / height - 1.0
    grid = torch.stack([u, v], dim=-1).reshape(m, (b // m) * t, 1, 2)
    return (F.grid_sample(image, grid, align_corners=False, padding_mode="border")  # [M, K, BT/M, 1]
            .squeeze(-1).transpose(1, 2).reshape(b, t, -1))


def _sample_at(image: torch.Tensor, points: torch.Tensor, lo: torch.Tensor, hi: torch.Tensor) -> torch.Tensor:
    """Bilinear reads of ``image [M, K, H, W]`` (row 0 at ``ymax``) at world ``points [B, T, 2]``,
    rows grouped map-major (B a multiple of M) -> ``[B, T, K]``."""
    return _sample_in_frame(image, points, _grid_frame(lo, hi))


_SDF_WORKER = None


def _sdf_worker():
    """One worker thread for the maps' distance transforms (see ``hypothesis_params``)."""
    global _SDF_WORKER
    if _SDF_WORKER is None:
        from concurrent.futures import ThreadPoolExecutor

        _SDF_WORKER = ThreadPoolExecutor(max_workers=1, thread_name_prefix="dscrl-sdf")
    return _SDF_WORKER


def _forget_sdf_worker():
    global _SDF_WORKER
    _SDF_WORKER = None


# a forked child (a collector's worker process) has the executor but not its thread: work
# submitted there would never run, so the child starts its own
os.register_at_fork(after_in_child=_forget_sdf_worker)


class _FourierFeatures(nn.Module):
    """Sin/cos features of a normalised position in [-1, 1]^2, so an MLP can resolve fine offsets."""

    def __init__(self, num_frequencies: int = 6):
        super().__init__()
        self.register_buffer("freq", (2.0 ** torch.arange(num_frequencies)) * math.pi, persistent=False)
        self.out_dim = 2 + 4 * num_frequencies

    def forward(self, p: torch.Tensor) -> torch.Tensor:
        a = p.unsqueeze(-1) * self.freq
        return torch.cat([p, a.sin().flatten(-2), a.cos().flatten(-2)], dim=-1)


class _DecoderLayer(nn.Module):
    """Pre-norm transformer decoder layer (self-attention over steps, cross-attention to the map).

    Written out (rather than ``nn.TransformerDecoderLayer``) so the map's keys and values are
    projected once per *map* and shared by every start on it: 1024 starts on one map cost one
    projection, not 1024.
    """

    def __init__(self, d_model: int, nhead: int, dim_feedforward: int):
        super().__init__()
        if d_model % nhead:
            raise ValueError(f"d_model={d_model} must be divisible by nhead={nhead}")
        self.nhead = nhead
        self.norm_self, self.norm_cross, self.norm_ff = (nn.LayerNorm(d_model) for _ in range(3))
        self.qkv_self = nn.Linear(d_model, 3 * d_model)
        self.out_self = nn.Linear(d_model, d_model)
        self.q_cross = nn.Linear(d_model, d_model)
        self.kv_cross = nn.Linear(d_model, 2 * d_model)
        self.out_cross = nn.Linear(d_model, d_model)
        self.ff = nn.Sequential(nn.Linear(d_model, dim_feedforward), nn.GELU(),
                                nn.Linear(dim_feedforward, d_model))

    def _heads(self, x: torch.Tensor) -> torch.Tensor:
        b, n, d = x.shape
        return x.view(b, n, self.nhead, d // self.nhead).transpose(1, 2)

    def forward(self, x: torch.Tensor, memory: torch.Tensor) -> torch.Tensor:
        b, t, d = x.shape
        q, k, v = self.qkv_self(self.norm_self(x)).chunk(3, dim=-1)
        a = F.scaled_dot_product_attention(self._heads(q), self._heads(k), self._heads(v))
        x = x + self.out_self(a.transpose(1, 2).reshape(b, t, d))
        # Rows are grouped map-major: memory has M maps, row b uses map b // (B / M). Cross-attention
        # treats queries independently, so the B / M rows of a map become one long query sequence.
        m = memory.shape[0]
        k, v = self.kv_cross(memory).chunk(2, dim=-1)        # [M, N, d]
        q = self.q_cross(self.norm_cross(x)).reshape(m, (b // m) * t, d)
        a = F.scaled_dot_product_attention(self._heads(q), self._heads(k), self._heads(v))
        x = x + self.out_cross(a.transpose(1, 2).reshape(b, t, d))
        return x + self.ff(self.norm_ff(x))


class PlanningPolicy(TensorDictModuleBase):
    """The planning policy pi^h: ``(("map", "mask"), ("map", "extent"), "x0") -> plan`` (eq. 6).

    Args:
        horizon: T, the number of deviations; the plan has ``T + 1`` subgoals.
        delta_g: the maximum deviation between consecutive subgoals, per coordinate (eq. 6).
        encoder: the map encoder; default ``MapEncoder.pretrained(on_missing="random")`` (the cached
            pre-trained weights, else a random frozen encoder with a warning).
        d_model, nhead, num_layers, dim_feedforward: decoder sizes.
        refine: add a refinement pass (default on): the decoder's first plan is probed on the map
            (projected frozen features, the map's clearance and its slope at each subgoal),
            and a second stack of decoder layers corrects the deviations - how the decoder sees
            the obstacles its first guess runs into.
        refine_local: the refinement's corrections move subgoals, not the path after them (default
            off): its head's location outputs ``r_t`` enter as ``r_t - r_{t-1}``, so a correction
            aimed at subgoal ``g_t`` alone shifts ``g_t`` and leaves the later subgoals where they
            were (exactly while tanh is linear). Why: eq. 6 integrates the deviations, so a
            correction of ``u_t`` by itself drags every later subgoal along, and fixing one
            subgoal in an obstacle's clearance moves the rest of the plan. Kept in the weights (a
            ``refine_local`` buffer), so :meth:`architecture` reads it back.
        refine_passes: how many times the refinement runs (default 1; needs ``refine``). Each pass
            probes the plan the previous one left and corrects it with the same weights, so a
            subgoal a correction moved into an obstacle's clearance is seen and moved again. The
            count is kept in the weights (a ``refine_passes`` buffer when above 1), so
            :meth:`architecture` reads it back.
        steps_per_query: consecutive steps decoded from one learned query (its head emits their
            ``loc``/``scale``); default ``ceil(T / max_queries)``, so a query per step up to
            ``T = max_queries`` and a fixed number of queries beyond - the cost stays flat in T.
        min_scale, init_scale: lower bound and initial value of the Normal's scale.
        min_clearance: metres of signed distance every subgoal ``g_1..g_T`` of the deterministic plan
            keeps (``None``: off). The deterministic plan's ``loc`` then goes through a
            parameter-free projection that moves the subgoals coming closer along the SDF's gradient
            and rewrites the deviations to match (:meth:`project_clear`, ``clearance_iterations``
            passes): it fixes the near misses a learnt decoder leaves on new maps (the robot radius
            plus 1-2 cm is a good value). Sampled plans, their log-probabilities and
            :meth:`evaluate` use the unprojected distribution, so training (phi ascent, policy
            gradients) is unchanged; running the projection inside training made the phi ascent
            unstable (the atanh at the bound).
        clear_segments: with ``min_clearance``, ``K`` evenly spaced points inside every segment
            ``g_{t-1} g_t`` keep it too (``True``: the midpoint, ``K = 1``): a robot driving
            straight between two clear subgoals can still clip a corner.
        preferred_clearance: with ``min_clearance``, the clearance a deterministic plan keeps where
            the map allows it (``None``: just ``min_clearance``). The plan is projected to it first,
            then to :attr:`clearance_levels` 2 cm apart down to ``min_clearance``, and keeps the
            widest level after which every subgoal and segment point still holds ``min_clearance``
            (a passage too narrow for the wider margin makes pushes from both sides fight). A
            controller tracks a plan to within a few centimetres, so the wider margin is what keeps
            it off the obstacles.
        project_samples: with ``min_clearance``, a sampled plan's ``"plan"`` is the deployed
            projection of its deviations ``u`` (what deployment would make of that sample), while
            ``"plan_pretanh"``, ``"plan_log_prob"`` and :meth:`evaluate` stay those of ``u`` under
            the unprojected distribution: the projection is treated as part of executing a plan,
            so a policy gradient on the outcome of the followed plan stays unbiased. Off by default
            (phi ascent reparameterises the unprojected sample). Why for alignment: the unprojected
            samples of a trained planner fail phi far more often than its deployed plans (Branch:
            54% vs 93% satisfy phi on 200 maps), so r_h on them mostly teaches avoiding failures the
            deployed plan never has. An attribute, so a recipe may switch it for a phase.
        exploration_scale: a fixed scale of the Normal in place of the learnt one (``None``: learnt);
            an attribute too, so a policy-gradient phase can set the spread of its samples (the
            head's scale output then gets no gradient).
        hypotheses: K, plans the decoder proposes per start in one pass (default 1). With K > 1 the
            K plans are decoded side by side (see ``hypothesis_split``) and the one with the highest
            ``hypothesis_score`` is the policy's plan: its ``loc`` and ``scale`` are what every mode
            (deterministic, sampled, :meth:`evaluate`) reads; the deterministic mode keeps the first
            projected plan, best-ranked first, that scores above 0 (:meth:`choose_hypothesis`).
            Trained by :func:`dscrl.planner.phi_training.phi_hinge_step` with a winner-takes-all
            hinge on :meth:`hypothesis_params`, so the K plans learn to cover each other's failures
            (a route round the other side of an obstacle) instead of all failing together, as the
            samples of one Normal do.
        hypothesis_split: where the K hypotheses part. ``"queries"`` (default): each has its own
            query offsets and the whole decoder runs on K rows per start (K times the decoder's
            cost). ``"heads"``: one decoder pass per start (one first plan, one probe), and the last
            head (the refinement's, or the first pass's without refinement) emits K sets of
            deviations - the decoder's cost of one plan, less room for the K plans to differ.
        hypothesis_score: with ``hypotheses > 1``, ``(plan [R, T+1, 2], field) -> [R]`` where
            ``field`` is the rows' :class:`~dscrl.maps.SignedDistanceField`; the task's exact
            robustness, :func:`dscrl.planner.exact_phi_score`, makes a chosen plan with a positive
            score a verified one. An attribute, so it can be set after loading weights.
        freeze_encoder: keep the encoder frozen (the paper's setting); ``False`` fine-tunes it.
        same_map: ``None`` detects when all rows share one map (then the map is encoded once and
            its tokens broadcast); ``True`` asserts it without checking; ``False`` never shares.

    Optional in keys: ``("map", "embedding")`` ``[B, N, C]``, the frozen encoder's output
    (:meth:`encode_maps`) precomputed per map; when present the encoder is skipped.
    ``("map", "sdf")`` ``[B, H, W]``, the maps' signed distances (metres) read by the refinement
    probe; when absent they are computed from the mask.

    Out keys: ``"plan"`` ``[B, T+1, 2]`` (``plan[:, 0] == x0``), ``"plan_loc"``, ``"plan_scale"``,
    ``"plan_noise"``, ``"plan_pretanh"`` (``u = loc + scale * noise``) ``[B, T, 2]`` and
    ``"plan_log_prob"`` ``[B]``. The plan is a reparameterised sample, or, under
    ``set_exploration_type(ExplorationType.DETERMINISTIC)`` (also MODE / MEAN / MEDIAN), the
    deterministic plan ``u = loc`` (noise zero; projected to ``min_clearance`` when set).

    Example:
        >>> import warnings; warnings.simplefilter("ignore")
        >>> planner = PlanningPolicy(horizon=10, delta_g=0.2)
        >>> td = TensorDict({("map", "mask"): torch.zeros(4, 224, 224, dtype=torch.bool),
        ...                  ("map", "extent"): torch.tensor([[-1.21, -1.21, 1.21, 1.21]]).expand(4, 4),
        ...                  "x0": torch.zeros(4, 2)}, [4])
        >>> planner(td)["plan"].shape
        torch.Size([4, 11, 2])
        >>> out = planner.evaluate(td)     # same noise, current weights, with grad
        >>> out["plan_log_prob"].shape
        torch.Size([4])
    """

    def __init__(self, horizon: int, delta_g: float = 0.2, encoder: MapEncoder | None = None,
                 d_model: int = 64, nhead: int = 2, num_layers: int = 2, dim_feedforward: int = 128,
                 min_scale: float = 1e-3, init_scale: float = 0.5, freeze_encoder: bool = True,
                 same_map: bool | None = None, steps_per_query: int | None = None, max_queries: int = 12,
                 refine: bool = True, refine_passes: int = 1, refine_local: bool = False, probe_channels: int = 8, min_clearance: float | None = None,
                 clearance_iterations: int = 32, clear_segments: bool | int = False,
                 preferred_clearance: float | None = None, project_samples: bool = False,
                 exploration_scale: float | None = None, hypotheses: int = 1, hypothesis_score=None,
                 hypothesis_split: str = "queries"):
        super().__init__()
        if int(horizon) != horizon or horizon < 1:
            raise ValueError(f"horizon must be a positive integer, got {horizon!r}")
        if not delta_g > 0:
            raise ValueError(f"delta_g must be > 0 (the maximum deviation between subgoals), got {delta_g!r}")
        if not 0 < min_scale < init_scale:
            raise ValueError(f"need 0 < min_scale < init_scale, got min_scale={min_scale}, init_scale={init_scale}")
        if steps_per_query is None:
            steps_per_query = -(-int(horizon) // int(max_queries))
        if int(steps_per_query) < 1:
            raise ValueError(f"steps_per_query must be >= 1, got {steps_per_query!r}")
        if num_layers < 1:
            raise ValueError(f"num_layers must be >= 1, got {num_layers}")
        self.in_keys = [("map", "mask"), ("map", "extent"), "x0"]
        self.out_keys = ["plan", "plan_loc", "plan_scale", "plan_noise", "plan_log_prob", "plan_pretanh"]
        self.horizon = int(horizon)
        self.delta_g = float(delta_g)
        self.min_scale = float(min_scale)
        if project_samples and min_clearance is None:
            raise ValueError("project_samples needs min_clearance: without it there is no deployed projection to follow")
        self.project_samples = bool(project_samples)
        if exploration_scale is not None and not (math.isfinite(exploration_scale) and exploration_scale > 0):
            raise ValueError(f"exploration_scale must be None (the learnt scale) or a number > 0, got {exploration_scale!r}")
        self.exploration_scale = None if exploration_scale is None else float(exploration_scale)
        self.same_map = same_map
        self.hparams = {"horizon": self.horizon, "delta_g": self.delta_g, "d_model": d_model, "nhead": nhead,
                        "num_layers": num_layers, "dim_feedforward": dim_feedforward,
                        "min_scale": min_scale, "init_scale": init_scale,
                        "steps_per_query": int(steps_per_query)}
        self.steps_per_query = int(steps_per_query)
        self.num_queries = -(-self.horizon // self.steps_per_query)
        if encoder is None:
            encoder = MapEncoder.pretrained(on_missing="random")
        self.encoder = encoder
        self.encoder.freeze() if freeze_encoder else self.encoder.unfreeze()

        n_tokens = encoder.token_grid ** 2
        self.token_proj = nn.Linear(encoder.feature_dim, d_model)
        # Positions and per-step queries start at unit scale: at 0.02 (the usual transformer init)
        # every step's query is nearly the same, so the first phi gradients bend all deviations
        # together (a straight-line plan), and Adam needs hundreds of steps to tell them apart.
        self.token_pos = nn.Parameter(torch.randn(1, n_tokens, d_model) * 0.5)
        self.fourier = _FourierFeatures()
        self.start_embed = nn.Sequential(nn.Linear(self.fourier.out_dim, d_model), nn.GELU(),
                                         nn.Linear(d_model, d_model))
        self.step_queries = nn.Parameter(torch.randn(1, self.num_queries, d_model))
        self.layers = nn.ModuleList(_DecoderLayer(d_model, nhead, dim_feedforward) for _ in range(num_layers))
        self.norm_out = nn.LayerNorm(d_model)
        self.head = nn.Linear(d_model, 4 * self.steps_per_query)
        self.refine = bool(refine)
        self.hparams["refine"] = self.refine
        if int(refine_passes) != refine_passes or refine_passes < 1:
            raise ValueError(f"refine_passes must be an integer >= 1, got {refine_passes!r}")
        if refine_passes > 1 and not self.refine:
            raise ValueError(f"refine_passes={refine_passes} needs refine=True (there is no pass to repeat)")
        self.refine_passes = int(refine_passes)
        self.hparams["refine_passes"] = self.refine_passes
        if self.refine_passes > 1:  # in the weights, so a saved planner says how it was run
            self.register_buffer("refine_passes_count", torch.tensor(self.refine_passes))
        if refine_local and not self.refine:
            raise ValueError("refine_local=True needs refine=True (there is no refinement to make local)")
        self.refine_local = bool(refine_local)
        self.hparams["refine_local"] = self.refine_local
        if self.refine_local:
            self.register_buffer("refine_local_flag", torch.tensor(True))
        self.hparams["probe_channels"] = int(probe_channels)
        if min_clearance is not None and not float(min_clearance) > 0:
            raise ValueError(f"min_clearance must be None (off) or > 0 metres, got {min_clearance!r}")
        if int(clearance_iterations) < 1:
            raise ValueError(f"clearance_iterations must be >= 1, got {clearance_iterations!r}")
        self.min_clearance = None if min_clearance is None else float(min_clearance)
        self.clearance_iterations = int(clearance_iterations)
        if int(clear_segments) != clear_segments or clear_segments < 0:
            raise ValueError(f"clear_segments must be a bool or a number of points >= 0, got {clear_segments!r}")
        self.clear_segments = int(clear_segments)
        self.hparams["clear_segments"] = self.clear_segments
        if preferred_clearance is not None and not (min_clearance is not None
                                                    and float(preferred_clearance) >= float(min_clearance)):
            raise ValueError(f"preferred_clearance needs min_clearance and must be >= it, got "
                             f"preferred_clearance={preferred_clearance!r}, min_clearance={min_clearance!r}")
        self.preferred_clearance = None if preferred_clearance is None else float(preferred_clearance)
        self.hparams["preferred_clearance"] = self.preferred_clearance
        self.hparams["min_clearance"] = self.min_clearance
        self.hparams["clearance_iterations"] = self.clearance_iterations
        if int(hypotheses) != hypotheses or hypotheses < 1:
            raise ValueError(f"hypotheses must be an integer >= 1, got {hypotheses!r}")
        if hypothesis_score is not None and not callable(hypothesis_score):
            raise TypeError(f"hypothesis_score must be callable (plan, field) -> [R], got {type(hypothesis_score)}")
        if hypothesis_split not in ("queries", "heads"):
            raise ValueError(f'hypothesis_split must be "queries" or "heads", got {hypothesis_split!r}')
        self.hypotheses = int(hypotheses)
        self.hypothesis_score = hypothesis_score
        self.hypothesis_split = hypothesis_split
        self.hparams["hypotheses"] = self.hypotheses
        self.hparams["hypothesis_split"] = hypothesis_split
        # "heads": the last head emits K sets of (loc, scale); "queries": K rows through the decoder
        head_sets = self.hypotheses if hypothesis_split == "heads" else 1
        if head_sets > 1 and not self.refine:
            self.head = nn.Linear(d_model, 4 * self.steps_per_query * head_sets)
        if self.hypotheses > 1 and hypothesis_split == "queries":
            # unit scale, like the step queries: the hypotheses must differ from the first step on
            self.hypothesis_queries = nn.Parameter(torch.randn(1, self.hypotheses, self.num_queries, d_model))
        if self.refine:
            # Refinement pass: each query probes the map at the subgoals of the first pass (a learned
            # projection of the frozen features + the map's clearance and its slope, see _probe)
            # and corrects its steps. The projection is per map, so the per-subgoal sampling reads
            # probe_channels + 3 values, not the encoder's full width.
            if int(probe_channels) < 1:
                raise ValueError(f"probe_channels must be >= 1, got {probe_channels!r}")
            self.probe_proj = nn.Conv2d(encoder.feature_dim, int(probe_channels), 1)
            probe_dim = self.steps_per_query * (int(probe_channels) + 3)
            self.probe_embed = nn.Sequential(nn.Linear(probe_dim, d_model), nn.GELU(), nn.Linear(d_model, d_model))
            self.refine_layers = nn.ModuleList(_DecoderLayer(d_model, nhead, dim_feedforward)
                                               for _ in range(num_layers))
            self.refine_norm = nn.LayerNorm(d_model)
            self.refine_head = nn.Linear(d_model, 4 * self.steps_per_query * head_sets)
            nn.init.zeros_(self.refine_head.weight)  # starts as the identity on the first pass
            nn.init.zeros_(self.refine_head.bias)
        # Start near "stay put, explore a lot": loc ~ 0, scale ~ init_scale.
        nn.init.zeros_(self.head.weight)
        nn.init.zeros_(self.head.bias)
        with torch.no_grad():
            self.head.bias.view(-1, 4)[:, 2:] = math.log(math.expm1(init_scale - min_scale))

    # ------------------------------------------------------------------ helpers
    @staticmethod
    def architecture(state_dict: dict) -> dict:
        """The decoder's shape a saved ``state_dict`` was built with, read from its weights: the
        constructor arguments ``d_model``, ``dim_feedforward``, ``num_layers``, ``refine``, ``hypotheses``,
        ``hypothesis_split`` and, for a planner with its refinement pass, ``steps_per_query``,
        ``refine_passes`` and ``refine_local``; pass
        them (with the horizon and the deployment options) before ``load_state_dict``. K comes from
        the query offsets of a "queries" split, or from a refinement head K times as wide as the
        first pass's for "heads". ``nhead`` does not show in the weights (the default is assumed);
        nor do K "heads" and the steps per query of a planner without its refinement pass (read as
        K = 1 and the default: loading then fails on the head's size).

        Example:
            >>> import warnings; warnings.simplefilter("ignore")
            >>> saved = PlanningPolicy(horizon=8, num_layers=1, hypotheses=4, hypothesis_split="heads").state_dict()
            >>> PlanningPolicy.architecture(saved)
            {'d_model': 64, 'dim_feedforward': 128, 'num_layers': 1, 'refine': True, 'hypotheses': 4, 'hypothesis_split': 'heads', 'steps_per_query': 1, 'refine_passes': 1, 'refine_local': False}
        """
        layers = {int(key.split(".")[1]) for key in state_dict if key.startswith("layers.")}
        needed = ("head.weight", "step_queries", "layers.0.ff.0.weight")
        if not layers or any(key not in state_dict for key in needed):
            raise ValueError(f"not a PlanningPolicy state_dict: it lacks decoder layers or one of {needed} "
                             f"(keys: {sorted(state_dict)[:6]} ...)")
        shape = {"d_model": int(state_dict["step_queries"].shape[-1]),
                 "dim_feedforward": int(state_dict["layers.0.ff.0.weight"].shape[0]), "num_layers": 1 + max(layers),
                 "refine": "refine_head.weight" in state_dict}
        head_rows = state_dict["head.weight"].shape[0]
        if "hypothesis_queries" in state_dict:
            hypotheses, split = state_dict["hypothesis_queries"].shape[1], "queries"
        elif "refine_head.weight" in state_dict:
            hypotheses = state_dict["refine_head.weight"].shape[0] // head_rows
            split = "heads" if hypotheses > 1 else "queries"
        else:
            hypotheses, split = 1, "queries"
        shape.update(hypotheses=int(hypotheses), hypothesis_split=split)
        if "refine_head.weight" in state_dict:
            shape["steps_per_query"] = int(head_rows // 4)
            shape["refine_passes"] = int(state_dict.get("refine_passes_count", torch.tensor(1)))
            shape["refine_local"] = bool(state_dict.get("refine_local_flag", torch.tensor(False)))
        return shape

    @staticmethod
    def _is_one_map(mask: torch.Tensor, extent: torch.Tensor) -> bool:
        if mask.shape[0] == 0:
            return False
        if mask.shape[0] == 1 or mask.stride(0) == 0:
            return extent.shape[0] == 1 or bool((extent == extent[:1]).all())
        if not bool((extent == extent[:1]).all()):
            return False
        flat = mask.reshape(mask.shape[0], mask.shape[1] * mask.shape[2])
        if flat.shape[1] % 8 == 0 and flat.is_contiguous():
            # 8 mask cells per int64 word; torch.equal stops at the first difference, so a batch
            # of different maps costs microseconds and one of copies of a map one pass over it
            # (1,024 maps: x1.5 faster than comparing every word into a mask)
            flat = flat.view(torch.uint8).view(torch.int64)
        return torch.equal(flat[1:], flat[:1].expand(flat.shape[0] - 1, -1))

    def encode_maps(self, mask: torch.Tensor, extent: torch.Tensor | None = None) -> torch.Tensor:
        """Map embedding ``E`` ``[1 or B, N, C]`` from the encoder; one encoding when all rows share a map.

        With a frozen encoder ``E`` is a constant of the map: a training loop may compute it once
        per map and pass it as ``("map", "embedding")`` to skip the encoder.
        """
        if extent is None:
            extent = torch.zeros(mask.shape[0], 4)
        return self._encode(mask[:1] if self._shares_one_map(mask, extent) else mask)

    def _shares_one_map(self, mask: torch.Tensor, extent: torch.Tensor) -> bool:
        return self.same_map if self.same_map is not None else self._is_one_map(mask, extent)

    def _encode(self, masks: torch.Tensor) -> torch.Tensor:
        if self.encoder.frozen:
            with torch.no_grad():
                return self.encoder(masks)
        return self.encoder(masks)

    def distribution_params(self, mask: torch.Tensor, extent: torch.Tensor, x0: torch.Tensor,
                            embedding: torch.Tensor | None = None, sdf: torch.Tensor | None = None,
                            project: bool = False):
        """``(loc, scale)`` of the pre-tanh deviations, each ``[B, T, 2]`` (with ``hypotheses > 1``,
        those of the hypothesis ``hypothesis_score`` ranks first, its projected plan when ``project``).

        ``embedding`` (optional, frozen encoder only): ``[M, N, C]`` for M maps with B a multiple
        of M, rows grouped map-major (row b on map ``b // (B / M)``); each map's keys and values
        are then computed once for its B / M starts.

        ``sdf`` (optional): ``[B, H, W]`` (or ``[M, H, W]``) signed distances of the maps in metres,
        ``("map", "sdf")``, read by the refinement probe; when absent it is computed from the mask
        (an exact distance transform, :func:`dscrl.maps.sdf.signed_distance_grid`).
        """
        k = self.hypotheses
        loc, scale, maps = self.hypothesis_params(mask, extent, x0, embedding, sdf, project and k == 1, with_maps=True)
        if k == 1 or x0.shape[0] == 0:
            return loc[:, 0], scale[:, 0]
        best, chosen = self.choose_hypothesis(x0, loc, *maps, project=project)
        return chosen, scale[torch.arange(x0.shape[0], device=x0.device), best]

    def hypothesis_params(self, mask: torch.Tensor, extent: torch.Tensor, x0: torch.Tensor,
                          embedding: torch.Tensor | None = None, sdf: torch.Tensor | None = None,
                          project: bool = False, with_maps: bool = False):
        """``(loc, scale)`` of every hypothesis, each ``[B, K, T, 2]`` (K = :attr:`hypotheses`; the
        arguments are :meth:`distribution_params`'): what a winner-takes-all loss reads. With
        ``with_maps`` also ``(field, map_sdf, extent)``, the arguments :meth:`choose_hypothesis`
        takes after ``loc``, so one decoder pass can be chosen from more than once."""
        self._check_inputs(mask, extent, x0)
        k = self.hypotheses
        if x0.shape[0] == 0:  # a collector's reset may plan for no robot at all
            empty = x0.new_zeros(0, k, self.horizon, 2)
            return (empty, empty + self.min_scale, (None, None, None)) if with_maps else (empty, empty + self.min_scale)
        project = project and self.min_clearance is not None
        needs_field = self.refine or project or k > 1
        encode = embedding is None or not self.encoder.frozen
        num_maps = (1 if self._shares_one_map(mask, extent) else mask.shape[0]) if encode else embedding.shape[0]
        # The distance transform (OpenCV, which releases the GIL) runs on a worker thread while the
        # encoder runs here: the two are independent per-map work, about equal at batch 1.
        pending_sdf = None
        if needs_field and sdf is None:
            pending_sdf = _sdf_worker().submit(self._map_sdf, mask, extent, None, num_maps)
        if encode:
            embedding = self._encode(mask[:1] if num_maps == 1 else mask)
        if x0.shape[0] % embedding.shape[0]:
            raise ValueError(f"embedding holds {embedding.shape[0]} maps, which does not divide the batch "
                             f"of {x0.shape[0]} starts (rows must be grouped map-major)")
        lo, hi = extent[:, :2], extent[:, 2:]
        map_sdf = field = None
        if needs_field:
            map_sdf = pending_sdf.result() if pending_sdf is not None else self._map_sdf(mask, extent, sdf,
                                                                                         embedding.shape[0])
            field = _field_and_slope(map_sdf, x0.shape[0], lo, hi)
        rows = x0.shape[0] * (k if self.hypothesis_split == "queries" else 1)
        decode = self._compiled_decode(rows) or self._decode
        out = decode(embedding, field, x0, lo, hi)
        out = out.transpose(1, 2).reshape(x0.shape[0], k, self.horizon, 4)
        loc, raw_scale = (part.contiguous() for part in out.split(2, dim=-1))
        if project and (k == 1 or field.shape[0] == 1):  # one map (or K = 1): the K B plans project as one batch
            starts, lo_k, hi_k = (t if k == 1 else t.repeat_interleave(k, 0) for t in (x0, lo, hi))
            loc = self._project(starts, loc.flatten(0, 1), field, lo_k, hi_k).view_as(loc)
        elif project:  # one hypothesis at a time: B rows on M maps stay separable for the projection
            loc = torch.stack([self._project(x0, loc[:, h], field, lo, hi) for h in range(k)], dim=1)
        if self.exploration_scale is not None:
            scale = torch.full_like(loc, self.exploration_scale)
        else:
            scale = F.softplus(raw_scale) + self.min_scale
        return (loc, scale, (field, map_sdf, extent)) if with_maps else (loc, scale)

    def _decode(self, embedding: torch.Tensor, field: torch.Tensor | None, x0: torch.Tensor, lo: torch.Tensor,
                hi: torch.Tensor) -> torch.Tensor:
        """The decoder of figure 2 on tensors only, ``[rows, T, sets, 4]``: one ``(loc, raw scale)``
        set per step and hypothesis (rows = B K for the "queries" split, sets = K for "heads").
        ``field`` is :func:`_field_and_slope` of the M maps (read by the refinement probe)."""
        k = self.hypotheses
        memory = self.token_proj(embedding) + self.token_pos
        x0_normalised = 2.0 * (x0 - lo) / (hi - lo) - 1.0
        x = self.step_queries + self.start_embed(self.fourier(x0_normalised)).unsqueeze(1)
        # K hypotheses of a start are K consecutive rows, so rows stay grouped map-major
        x0_rows, lo_rows, hi_rows = x0, lo, hi
        if k > 1 and self.hypothesis_split == "queries":
            x = (x.unsqueeze(1) + self.hypothesis_queries).flatten(0, 1)              # [B K, Q, d]
            x0_rows, lo_rows, hi_rows = (t.repeat_interleave(k, 0) for t in (x0, lo, hi))
        for layer in self.layers:
            x = layer(x, memory)
        b, steps = x.shape[0], self.num_queries * self.steps_per_query
        # [rows, T, sets, 4]: one set of (loc, raw scale) per step, K sets from a "heads" split's last head
        out = self.head(self.norm_out(x)).view(b, steps, -1, 4)[:, : self.horizon]
        for _ in range(self.refine_passes if self.refine else 0):
            # .contiguous(): elementwise kernels on the strided [..., :2] view run ~10x slower on CPU.
            plan_so_far = self.plan_from_pretanh(x0_rows, out[:, :, 0, :2].contiguous()).detach()
            probe = self._probe(embedding, field, plan_so_far[:, 1:], lo_rows, hi_rows)  # [rows, T, P + 3]
            probe = F.pad(probe, (0, 0, 0, steps - self.horizon)).reshape(b, self.num_queries, -1)
            x = x + self.probe_embed(probe)
            for layer in self.refine_layers:
                x = layer(x, memory)
            correction = self.refine_head(self.refine_norm(x)).view(b, steps, -1, 4)[:, : self.horizon]
            if self.refine_local:  # r_t - r_{t-1} on the locations: a move of subgoal t, not of the path after it
                loc = correction[..., :2]
                loc = loc - F.pad(loc, (0, 0, 0, 0, 1, 0))[:, :-1]
                correction = torch.cat([loc, correction[..., 2:]], dim=-1)
            out = out + correction
        return out

    def compile_decoder(self, max_batch: int = 64, **options) -> "PlanningPolicy":
        """Compile the decoder for deployment with ``torch.compile`` (inductor); returns ``self``.

        The compiled decoder runs only where no gradient is recorded (``torch.no_grad`` /
        ``inference_mode``: deterministic and sampled plans, :meth:`plan`); training and
        :meth:`evaluate` keep the eager one. Inductor fuses the elementwise kernels between the
        matrix products and its host code is C++ (``cpp_wrapper``; ``freezing`` on too): on a CPU
        at batch 1 the decoder's small kernels are bound by launch overhead (its four
        layers 2.2x faster compiled, a whole deployed plan of the four-hypothesis planner 1.25x;
        ``docs/benchmarks.md``). The parameters stay inputs of the compiled
        graph, so an optimiser step or ``load_state_dict`` after this call is seen by the next plan
        (tested). The first call at each new input shape compiles (about half a minute on two CPU
        cores; a second batch size compiles once more with a symbolic batch). ``options`` go to
        ``torch.compile``'s inductor options and replace the defaults above.

        ``max_batch``: the compiled decoder runs for batches of at most this many rows (decoder
        rows: starts, times K with the "queries" split); larger ones keep the eager decoder. At
        1,024 starts the matrix products and attention dominate, and the compiled graph (symbolic
        in the batch) planned slower than eager (2,474 against 3,522 plans/s at T = 100).
        """
        if int(max_batch) != max_batch or max_batch < 1:
            raise ValueError(f"max_batch must be an integer >= 1, got {max_batch!r}")
        self._compile_options = {"freezing": True, "cpp_wrapper": True, **options}
        self._compile_max_batch = int(max_batch)
        self._compiled = None
        return self

    def _compiled_decode(self, rows: int):
        """The compiled :meth:`_decode` when :meth:`compile_decoder` was called, no gradient is
        recorded and the decoder runs on at most ``max_batch`` rows."""
        options = getattr(self, "_compile_options", None)
        if options is None or torch.is_grad_enabled() or rows > self._compile_max_batch:
            return None
        if self._compiled is None:
            # a code object of this planner's own: dynamo keeps at most recompile_limit (8) graphs per
            # code object, so planners sharing the class's would evict each other's shapes into eager
            decode = PlanningPolicy._decode
            own = types.FunctionType(decode.__code__.replace(), decode.__globals__, decode.__name__)
            self._compiled = torch.compile(types.MethodType(own, self), options=options)
        return self._compiled

    def choose_hypothesis(self, x0: torch.Tensor, loc: torch.Tensor, field: torch.Tensor, map_sdf: torch.Tensor,
                          extent: torch.Tensor, project: bool = False):
        """``(index [B], loc [B, T, 2])``: the hypothesis of ``loc [B, K, T, 2]`` (unprojected) the
        policy keeps, and its deviations, on the M maps ``map_sdf [M, H, W]`` (``field``: their
        :func:`_field_and_slope`) the rows are grouped on.

        Unprojected: the highest ``hypothesis_score`` (the first of equal scores). Projected (the
        deterministic plan with ``min_clearance``): the hypotheses are projected in the order of
        their unprojected scores, and a row stops at the first whose projected plan scores above 0
        (with exact phi, a verified plan); a row where none does keeps its best projected plan. So a
        plan satisfies phi whenever one of the K projected plans does, and a row pays one projection
        unless its best-ranked plan fails.
        """
        if self.hypothesis_score is None:
            raise ValueError(f"a planner with hypotheses={self.hypotheses} needs hypothesis_score to choose "
                             "its plan, e.g. PlanningPolicy(..., hypothesis_score=dscrl.planner.exact_phi_score(task))")
        from dscrl.maps import SignedDistanceField

        b, k = loc.shape[:2]
        m = map_sdf.shape[0]
        map_of_row = torch.arange(b, device=x0.device) // (b // m)
        maps_extent = extent[torch.arange(m, device=x0.device) * (b // m)]

        # one map: its own field, read by one grid_sample of a copy with the wall ring built in, made
        # once and kept by the field for every score below (the same values; for 1,024 starts x 4
        # plans x 201 steps 21-26 ms against 61-91 ms gathering per row from the stack)
        one_map_field = SignedDistanceField.from_field(map_sdf[0], maps_extent[0]) if m == 1 else None

        def field_of_rows(rows):
            if one_map_field is not None:
                return one_map_field
            return SignedDistanceField.from_pool(map_sdf, maps_extent, map_of_row[rows])

        def score(rows, starts, deviations):  # rows: each plan's row of the batch
            with torch.no_grad():
                plans = self.plan_from_pretanh(starts, deviations)
                value = torch.as_tensor(self.hypothesis_score(plans, field_of_rows(rows)))
            if value.shape != (rows.numel(),):
                raise ValueError(f"hypothesis_score must return one score per plan, shape ({rows.numel()},), "
                                 f"got {tuple(value.shape)}")
            return torch.nan_to_num(value.to(loc), nan=-torch.inf)

        every = torch.arange(b, device=x0.device)
        ranked = score(every.repeat_interleave(k), x0.repeat_interleave(k, 0), loc.flatten(0, 1)).view(b, k)
        if not (project and self.min_clearance is not None):
            best = ranked.argmax(dim=1)
            return best, loc[every, best]
        order = ranked.argsort(dim=1, descending=True, stable=True)
        index, chosen = order[:, 0].clone(), loc[every, order[:, 0]].clone()
        kept_score = torch.full((b,), -torch.inf, dtype=loc.dtype, device=x0.device)
        done = torch.zeros(b, dtype=torch.bool, device=x0.device)
        lo, hi = extent[:, :2], extent[:, 2:]
        for rank in range(k):
            rows = (~done).nonzero().squeeze(-1)
            if rows.numel() == 0:
                break
            # one field for all rows, or one per row: what keeps the projection's rows separable
            rows_field = field if m == 1 or (m == b and rows.numel() == b) else field[map_of_row[rows]]
            h = order[rows, rank]
            candidate = self._project(x0[rows], loc[rows, h], rows_field, lo[rows], hi[rows])
            # a plan the projection left as it was keeps its ranking score: only moved plans are re-scored
            value = ranked[rows, h]
            moved = (candidate != loc[rows, h]).flatten(1).any(dim=1).nonzero().squeeze(-1)
            if moved.numel():
                value = value.index_put((moved,), score(rows[moved], x0[rows[moved]], candidate[moved]))
            better = (value > kept_score[rows]) | (rank == 0)  # a row keeps a projected plan, even one scored NaN
            chosen[rows[better]], kept_score[rows[better]], index[rows[better]] = candidate[better], value[better], h[better]
            done[rows[value > 0]] = True
        return index, chosen

    def project_deployed(self, x0: torch.Tensor, pre_tanh: torch.Tensor, sdf: torch.Tensor,
                         extent: torch.Tensor) -> torch.Tensor:
        """The deployed plan's projection applied to any pre-tanh deviations ``[B, T, 2]``
        (what the deterministic mode does to ``loc``; the identity without ``min_clearance``).

        ``sdf`` is ``[M, H, W]`` (metres) for M maps the B rows are grouped on, map-major; ``extent``
        is ``[B, 4]``. How :class:`~dscrl.planner.BestOfNPlans` projects its sampled candidates.
        """
        if self.min_clearance is None or x0.shape[0] == 0:
            return pre_tanh
        extent = extent.to(torch.float32)
        lo, hi = extent[:, :2], extent[:, 2:]
        field = _field_and_slope(sdf.to(torch.float32), x0.shape[0], lo, hi)
        return self._project(x0, pre_tanh, field, lo, hi)

    def _project(self, x0, loc, field, lo, hi) -> torch.Tensor:
        """The deployed plan's projection (:meth:`project_clear`): to the widest of
        :attr:`clearance_levels` after which every subgoal and segment point still holds
        ``min_clearance``; a plan that holds it at no level gets the subgoals-only projection to
        ``min_clearance`` (a segment's push can drive a subgoal into another obstacle)."""
        levels = self.clearance_levels
        if len(levels) == 1 and not self.clear_segments:
            return self.project_clear(x0, loc, field, lo, hi, levels[0], self.clearance_iterations)
        out, done = loc, torch.zeros(x0.shape[0], dtype=torch.bool, device=x0.device)
        # a level runs on the plans still open only, when rows can be taken apart (one map for all,
        # or one per row); rows grouped on several shared maps all run every level
        separable = field.shape[0] in (1, x0.shape[0])

        def project_open(clearance, segments=None):
            rows = (~done).nonzero().squeeze(-1) if separable else torch.arange(x0.shape[0], device=x0.device)
            rows_field = field[rows] if separable and field.shape[0] > 1 else field
            candidate = self.project_clear(x0[rows], loc[rows], rows_field, lo[rows], hi[rows], clearance,
                                           self.clearance_iterations, segments=segments)
            return rows, rows_field, candidate

        for level in levels:
            rows, rows_field, candidate = project_open(level)
            points = self._clearance_points(self.plan_from_pretanh(x0[rows], candidate))
            clear = _sample_at(rows_field, points, lo[rows], hi[rows])[..., 0].amin(dim=1) >= self.min_clearance
            take = clear & ~done[rows]
            out = out.index_put((rows[take],), candidate[take])
            done[rows[clear]] = True
            if bool(done.all()):
                return out
        rows, _, fallback = project_open(self.min_clearance, segments=0)
        keep = ~done[rows]
        return out.index_put((rows[keep],), fallback[keep])

    @property
    def clearance_levels(self) -> list[float]:
        """Clearances the projection tries, widest first: ``preferred_clearance`` down to
        ``min_clearance`` in steps of at most 2 cm."""
        if self.preferred_clearance is None or self.preferred_clearance <= self.min_clearance:
            return [self.min_clearance]
        steps = max(1, math.ceil((self.preferred_clearance - self.min_clearance) / 0.02 - 1e-9))
        return [self.preferred_clearance - i * (self.preferred_clearance - self.min_clearance) / steps
                for i in range(steps + 1)]

    def _clearance_points(self, full: torch.Tensor, segments: int | None = None) -> torch.Tensor:
        """The points of a plan ``[B, T+1, 2]`` that the projection keeps clear: the subgoals
        ``g_1..g_T``, then ``segments`` (default ``clear_segments``) points inside each segment
        (``[B, T (1 + K), 2]``)."""
        segments = self.clear_segments if segments is None else segments
        if not segments:
            return full[:, 1:]
        return torch.cat([full[:, 1:], segment_points(full, segments)], dim=1)

    @staticmethod
    def _map_sdf(mask: torch.Tensor, extent: torch.Tensor, sdf: torch.Tensor | None, num_maps: int) -> torch.Tensor:
        """Signed distances ``[M, H, W]`` (metres) of the M maps the rows are grouped on (row ``k * B / M`` is on map k)."""
        rows = torch.arange(num_maps) * (mask.shape[0] // num_maps)
        if sdf is not None:
            sdf = sdf if sdf.shape[0] == num_maps else sdf[rows]
            return sdf.to(torch.float32)
        from dscrl.maps.sdf import signed_distance_grid

        masks = mask[rows].cpu().numpy()
        cells = (extent[rows, 2] - extent[rows, 0]) / mask.shape[-1]
        field = torch.stack([torch.from_numpy(signed_distance_grid(m)) for m in masks]).to(mask.device, torch.float32)
        return field * cells.view(-1, 1, 1)

    def _probe(self, embedding: torch.Tensor, field: torch.Tensor, points: torch.Tensor, lo: torch.Tensor,
               hi: torch.Tensor) -> torch.Tensor:
        """What the refinement pass reads at ``points`` ``[B, T, 2]`` -> ``[B, T, P + 3]``: a learned
        projection of the frozen map features (P channels), the clearance ``sdf / 0.2 m`` (clamped
        to +-2) and its x- and y-slope, all bilinear at the points.

        Why the exact SDF and not the encoder's predicted one: the prediction is off by ~5 cm
        within 0.2 m of an obstacle, more than the margin plans keep, and most failed plans were
        near misses. The SDF is the obstacle representation of eq. 7 and costs one distance
        transform per map.
        """
        m, n, c = embedding.shape
        g = self.encoder.token_grid
        features = self.probe_proj(embedding.transpose(1, 2).reshape(m, c, g, g))      # [M, P, g, g]
        clearance = torch.cat([(field[:, :1] / 0.2).clamp(-2.0, 2.0), field[:, 1:]], dim=1)  # [M, 3, H, W]
        return torch.cat([_sample_at(image, points, lo, hi) for image in (features, clearance)], dim=-1)

    def project_clear(self, x0: torch.Tensor, loc: torch.Tensor, field: torch.Tensor, lo: torch.Tensor,
                      hi: torch.Tensor, clearance: float, iterations: int = 32, tracking_passes: int = 4,
                      patience: int = 8, segments: int | None = None) -> torch.Tensor:
        """``loc`` whose deterministic plan keeps ``clearance`` metres of SDF at every subgoal ``g_1..g_T``.

        Each iteration moves every subgoal with ``sdf(g_t) < clearance`` along the SDF's gradient by
        the shortfall (one bilinear read of the field and its slope); the other subgoals are targets
        where they are. The deviations then track the targets within eq. 6's bound,
        ``delta_g tanh(loc'_t) = clip(target_t - g'_{t-1})``: where a move needs more than the bound
        allows, the subgoal falls short and the next deviation catches up, so the clip does not shift
        the rest of the plan (``tracking_passes`` Jacobi sweeps of that recursion, each exact one step
        further past a clip). With ``clear_segments`` the shortest point inside a segment moves
        both ends of it. A plan leaves the loop once it is clear, or once its total shortfall has not
        shrunk by 1% in ``patience`` passes: a subgoal deep inside an obstacle is beyond repair by
        small moves, and would otherwise cost every pass.
        ``field`` is ``[M, 3, H, W]``: the M maps' signed distances and slopes (rows of ``x0`` grouped
        map-major). The moves are smooth in the plan away from the band's edge, so phi's gradient
        flows through them.
        """
        limit = self.delta_g * (1.0 - 1e-3)   # atanh's slope stays <= 500 at the bound
        start, t = x0.unsqueeze(1), loc.shape[1]
        segments = self.clear_segments if segments is None else segments
        out, rows, best, stalls = loc, None, None, None
        # rows can be set aside when they stay grouped: one map for all, or one map per row
        separable = field.shape[0] in (1, x0.shape[0])
        for _ in range(iterations):
            full = self.plan_from_pretanh(x0, loc)
            plan = full[:, 1:]
            read = _sample_at(field, self._clearance_points(full, segments), lo, hi)  # [B, T (1 + K), 3]
            shortfall = torch.relu(clearance - read[..., :1])
            total = shortfall.flatten(1).sum(dim=1)
            # a plan goes on while it is short of clearance and its shortfall still shrinks: one
            # whose best shortfall has not improved in `patience` passes (a subgoal deep inside an
            # obstacle) is set aside, so it costs a few passes, not all of them
            if best is None:
                best, stalls = total, torch.zeros_like(total)
            else:
                improved = total < 0.99 * best
                best = torch.where(improved, total, best)
                stalls = torch.where(improved, torch.zeros_like(stalls), stalls + 1)
            active = (total > 0) & (stalls < patience)
            if not bool(active.any()):  # every plan is clear or stalled: done
                break
            if separable and not bool(active.all()):
                # set the finished rows aside and go on with the others
                if rows is None:
                    out, rows = loc.clone(), torch.arange(x0.shape[0], device=loc.device)
                keep = active.nonzero().squeeze(-1)
                out[rows] = loc
                rows = rows[keep]
                field = field if field.shape[0] == 1 else field[keep]
                x0, loc, lo, hi, start = x0[keep], loc[keep], lo[keep], hi[keep], start[keep]
                plan, read, shortfall = plan[keep], read[keep], shortfall[keep]
                best, stalls = best[keep], stalls[keep]
            elif not separable:  # rows on shared maps stay in the batch: the finished ones stop moving
                shortfall = shortfall * active.view(-1, 1, 1)
            push = shortfall * F.normalize(read[..., 1:], dim=-1, eps=1e-6)
            target = plan + push[:, :t]
            if segments:  # a segment's shortest inside point moves both its ends (g_0 = x0 stays)
                inside_push = push[:, t:].unflatten(1, (t, segments))                  # [B, T, K, 2]
                worst = shortfall[:, t:, 0].unflatten(1, (t, segments)).argmax(-1)   # [B, T]
                mid = inside_push.gather(2, worst[..., None, None].expand(-1, -1, 1, 2)).squeeze(2)
                target = target + mid + F.pad(mid[:, 1:], (0, 0, 0, 1))
            deviation = target - torch.cat([start, target[:, :-1]], dim=1)
            if bool((deviation.abs() > limit).any()):  # some move needs more than eq. 6's bound
                for _ in range(tracking_passes):  # a jump over the bound pulls the subgoal before it along
                    excess = deviation - deviation.clamp(-limit, limit)
                    target = target + F.pad(excess[:, 1:], (0, 0, 0, 1))
                    deviation = target - torch.cat([start, target[:, :-1]], dim=1)
                previous = torch.cat([start, target[:, :-1]], dim=1)
                for _ in range(tracking_passes):
                    deviation = (target - previous).clamp(-limit, limit)
                    previous = torch.cat([start, start + deviation[:, :-1].cumsum(dim=1)], dim=1)
            loc = torch.atanh(deviation / self.delta_g)
        if rows is None:
            return loc
        out[rows] = loc
        return out

    def _check_inputs(self, mask, extent, x0):
        b = x0.shape[0]
        if x0.dim() != 2 or x0.shape[-1] != 2:
            raise ValueError(f'"x0" must be [B, 2], got shape {tuple(x0.shape)}')
        if mask.dim() != 3 or mask.shape[0] != b:
            raise ValueError(f'("map", "mask") must be [B={b}, H, W], got shape {tuple(mask.shape)}')
        if extent.shape != (b, 4):
            raise ValueError(f'("map", "extent") must be [B={b}, 4], got shape {tuple(extent.shape)}')
        if not bool(((extent[:, 2:] - extent[:, :2]) > 0).all()):
            raise ValueError(f'("map", "extent") must be (xmin, ymin, xmax, ymax) with max > min, got {extent[:4].tolist()}')

    def plan_from_pretanh(self, x0: torch.Tensor, pre_tanh: torch.Tensor) -> torch.Tensor:
        """Eq. 6 and the integration: ``g_t = x0 + sum_{s<t} tanh(u_s) delta_g``, ``[B, T+1, 2]``."""
        deviations = torch.tanh(pre_tanh) * self.delta_g
        return torch.cat([x0.unsqueeze(1), x0.unsqueeze(1) + deviations.cumsum(dim=1)], dim=1)

    def _read(self, td: TensorDictBase):
        mask = td.get(self.in_keys[0])
        extent = td.get(self.in_keys[1]).to(torch.float32)
        x0 = td.get(self.in_keys[2]).to(torch.float32)
        return mask, extent, x0, td.get(("map", "embedding"), None), td.get(("map", "sdf"), None)

    # ------------------------------------------------------------------ TensorDict API
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        mask, extent, x0, embedding, sdf = self._read(tensordict)
        drawn = self._draw(mask, extent, x0, embedding, sdf, interaction_type() in _DETERMINISTIC)
        for key, value in drawn.items():
            tensordict.set(key, value)
        return tensordict

    def _draw(self, mask, extent, x0, embedding, sdf, deterministic: bool) -> TensorDict:
        """One plan per row: ``u = loc`` (projected) when ``deterministic``, else ``u = loc + scale * noise``;
        with :attr:`project_samples` a sample's ``"plan"`` is the deployed projection of ``u``
        while ``"plan_pretanh"`` and ``"plan_log_prob"`` stay those of ``u``."""
        loc, scale = self.distribution_params(mask, extent, x0, embedding, sdf, project=deterministic)
        noise = torch.zeros_like(loc) if deterministic else torch.randn_like(loc)
        pre_tanh = loc + scale * noise
        followed = pre_tanh
        if self.project_samples and not deterministic and self.min_clearance is not None and x0.shape[0]:
            num_maps = next((t.shape[0] for t in (embedding, sdf) if t is not None), x0.shape[0])
            followed = self.project_deployed(x0, pre_tanh, self._map_sdf(mask, extent, sdf, num_maps), extent)
        return TensorDict({"plan": self.plan_from_pretanh(x0, followed), "plan_loc": loc, "plan_scale": scale,
                           "plan_noise": noise, "plan_pretanh": pre_tanh,
                           "plan_log_prob": tanh_deviation_log_prob(pre_tanh, loc, scale, self.delta_g)},
                          batch_size=[x0.shape[0]])

    def evaluate(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Recompute under the current weights, with grad, for a loss.

        Returns a new TensorDict (batch of ``tensordict``) with ``"plan"`` (the reparameterised
        plan from the stored ``"plan_noise"``), ``"plan_loc"``, ``"plan_scale"`` and
        ``"plan_log_prob"`` - the log-probability of the *stored* plan, read from
        ``"plan_pretanh"`` (or, if absent, recovered from ``"plan"`` by atanh, clamped).
        """
        mask, extent, x0, embedding, sdf = self._read(tensordict)
        loc, scale = self.distribution_params(mask, extent, x0, embedding, sdf)
        noise = tensordict.get("plan_noise")
        stored = tensordict.get("plan_pretanh", None)
        if stored is None:
            stored_plan = tensordict.get("plan")
            ratio = (stored_plan[:, 1:] - stored_plan[:, :-1]) / self.delta_g
            stored = torch.atanh(ratio.clamp(-1 + 1e-6, 1 - 1e-6))
        return TensorDict({
            "plan": self.plan_from_pretanh(x0, loc + scale * noise),
            "plan_loc": loc, "plan_scale": scale,
            "plan_log_prob": tanh_deviation_log_prob(stored.detach(), loc, scale, self.delta_g),
        }, batch_size=tensordict.batch_size)

    def sample(self, mask: torch.Tensor, extent: torch.Tensor, x0: torch.Tensor,
               embedding: torch.Tensor | None = None, deterministic: bool = False,
               sdf: torch.Tensor | None = None) -> TensorDict:
        """The forward pass on tensors, with grad; ``embedding`` may hold fewer maps than rows
        (see :meth:`distribution_params`) - how a training loop draws several starts per map cheaply."""
        return self._draw(mask, extent, x0, embedding, sdf, deterministic)

    # ------------------------------------------------------------------ convenience
    @torch.no_grad()
    def plan(self, mask: torch.Tensor, extent: torch.Tensor, x0: torch.Tensor,
             deterministic: bool = True) -> torch.Tensor:
        """Plans ``[B, T+1, 2]`` from tensors (no TensorDict), deterministic by default."""
        x0 = torch.as_tensor(x0, dtype=torch.float32)
        extent = torch.as_tensor(extent, dtype=torch.float32)
        mask = torch.as_tensor(mask, dtype=torch.bool)
        b = x0.shape[0]
        if mask.dim() == 2:
            mask = mask.unsqueeze(0)
        if mask.shape[0] == 1 and b > 1:
            mask = mask.expand(b, -1, -1)
        if extent.dim() == 1:
            extent = extent.unsqueeze(0)
        if extent.shape[0] == 1 and b > 1:
            extent = extent.expand(b, 4)
        loc, scale = self.distribution_params(mask, extent, x0, project=deterministic)
        pre_tanh = loc if deterministic else loc + scale * torch.randn_like(loc)
        return self.plan_from_pretanh(x0, pre_tanh)

    def decoder_parameters(self):
        """The trainable parameters (everything but a frozen encoder) - what an optimiser gets."""
        return [p for p in self.parameters() if p.requires_grad]
