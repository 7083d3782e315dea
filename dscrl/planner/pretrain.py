"""Self-supervised pre-training of the map encoder (figure 2's frozen encoder, trained here).

Owns the pre-training task and its command::

    python -m dscrl.planner.pretrain [--maps 256] [--steps 400] [--out PATH]

The task: from an obstacle mask of a generated layout (``dscrl.maps.LayoutGenerator``), regress
the map's signed distance field (eq. 7, computed by ``dscrl.maps``, divided by the map width and
clipped to the near field where clearance matters) on a 56 x 56 grid, through a linear head on the
frozen-to-be tokens (:meth:`MapEncoder.predict_sdf`). Random flips and quarter turns of mask and
field together multiply the layouts. No labels, no downloads: a fresh machine builds its encoder in
about a minute on two CPU cores, and the weights are cached (:func:`~dscrl.planner.encoder.cache_dir`)
for :meth:`MapEncoder.pretrained`.
"""

from __future__ import annotations

import argparse
import time

import torch
import torch.nn.functional as F
from tqdm.auto import tqdm

from dscrl.planner.encoder import MapEncoder

__all__ = ["pretrain_encoder", "sdf_regression_loss", "generate_pretraining_maps", "NEAR_FIELD"]

NEAR_FIELD = 0.2  # SDF / map width is clipped to +-0.2: only clearance near obstacles steers a plan


def _target(sdf: torch.Tensor, extent: torch.Tensor, size: int) -> torch.Tensor:
    width = (extent[:, 2] - extent[:, 0]).to(sdf.dtype).view(-1, 1, 1)
    target = (sdf / width).clamp(-NEAR_FIELD, NEAR_FIELD).unsqueeze(1)
    return F.adaptive_avg_pool2d(target, size).squeeze(1)


def sdf_regression_loss(encoder: MapEncoder, masks: torch.Tensor, sdf: torch.Tensor,
                        extents: torch.Tensor) -> torch.Tensor:
    """Mean squared error of the encoder's SDF prediction (the pre-training loss), a scalar."""
    if masks.shape != sdf.shape:
        raise ValueError(f"masks {tuple(masks.shape)} and sdf {tuple(sdf.shape)} must have the same [B, H, W] shape")
    pred = encoder.predict_sdf(masks)
    return F.mse_loss(pred, _target(sdf, extents, pred.shape[-1])) / NEAR_FIELD ** 2


def generate_pretraining_maps(num_maps: int = 512, presets=("turtlebot3", "doggo"), resolution: int = 224,
                              seed: int = 0):
    """Masks ``[N, H, W]``, SDFs ``[N, H, W]`` and extents ``[N, 4]`` of random layouts of the presets."""
    from dscrl.maps import LayoutGenerator, MapPool

    masks, sdfs, extents = [], [], []
    per = -(-num_maps // len(presets))
    for k, name in enumerate(presets):
        pool = MapPool.generate(LayoutGenerator.from_preset(name), num_maps=per, resolution=resolution,
                                seed=seed + 1000 * k)
        masks.append(torch.as_tensor(pool.mask))
        sdfs.append(torch.as_tensor(pool.sdf, dtype=torch.float32))
        extents.append(torch.as_tensor(pool.extent, dtype=torch.float32))
    return torch.cat(masks)[:num_maps], torch.cat(sdfs)[:num_maps], torch.cat(extents)[:num_maps]


def _augment(masks: torch.Tensor, sdf: torch.Tensor, generator: torch.Generator):
    k = int(torch.randint(4, (1,), generator=generator))
    masks, sdf = torch.rot90(masks, k, (1, 2)), torch.rot90(sdf, k, (1, 2))
    if bool(torch.randint(2, (1,), generator=generator)):
        masks, sdf = masks.flip(2), sdf.flip(2)
    return masks, sdf


def pretrain_encoder(encoder: MapEncoder | None = None, masks: torch.Tensor | None = None,
                     sdf: torch.Tensor | None = None, extents: torch.Tensor | None = None,
                     num_maps: int = 256, steps: int = 400, batch_size: int = 16, lr: float = 3e-3,
                     seed: int = 0, progress: bool = True, history: list | None = None) -> MapEncoder:
    """Pre-train ``encoder`` (default a new :class:`MapEncoder`) on SDF regression; returns it frozen.

    Args:
        masks, sdf, extents: training maps ``[N, H, W]``, ``[N, H, W]`` (metres), ``[N, 4]``; by
            default ``num_maps`` random layouts from :func:`generate_pretraining_maps`.
        steps, batch_size, lr: AdamW with cosine decay.
        history: if a list, the loss of each step is appended to it.
    """
    if steps < 1 or batch_size < 1:
        raise ValueError(f"steps and batch_size must be >= 1, got steps={steps}, batch_size={batch_size}")
    encoder = encoder if encoder is not None else MapEncoder()
    if masks is None:
        masks, sdf, extents = generate_pretraining_maps(num_maps, resolution=encoder.resolution, seed=seed)
    if sdf is None or extents is None:
        raise ValueError("pass masks, sdf and extents together (or none of them)")
    masks, sdf, extents = torch.as_tensor(masks, dtype=torch.bool), torch.as_tensor(sdf, dtype=torch.float32), \
        torch.as_tensor(extents, dtype=torch.float32)
    if masks.dim() != 3 or masks.shape != sdf.shape or extents.shape != (masks.shape[0], 4):
        raise ValueError(f"expected masks [N, H, W], sdf [N, H, W], extents [N, 4], got "
                         f"{tuple(masks.shape)}, {tuple(sdf.shape)}, {tuple(extents.shape)}")
    generator = torch.Generator().manual_seed(seed)
    encoder.unfreeze()
    opt = torch.optim.AdamW(encoder.parameters(), lr=lr, weight_decay=1e-4)
    sched = torch.optim.lr_scheduler.OneCycleLR(opt, max_lr=lr, total_steps=steps, pct_start=0.1)
    bar = tqdm(range(steps), desc="pretrain MapEncoder (SDF)", disable=not progress)
    for _ in bar:
        idx = torch.randint(masks.shape[0], (min(batch_size, masks.shape[0]),), generator=generator)
        m, s = _augment(masks[idx], sdf[idx], generator)
        loss = sdf_regression_loss(encoder, m, s, extents[idx])
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        sched.step()
        if history is not None:
            history.append(loss.item())
        bar.set_postfix(loss=f"{loss.item():.4f}")
    return encoder.freeze()


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--maps", type=int, default=256, help="number of generated layouts")
    parser.add_argument("--steps", type=int, default=400)
    parser.add_argument("--batch-size", type=int, default=16)
    parser.add_argument("--lr", type=float, default=3e-3)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", default=None, help="weights file (default: the cache file MapEncoder.pretrained reads)")
    args = parser.parse_args(argv)
    t0 = time.perf_counter()
    masks, sdf, extents = generate_pretraining_maps(args.maps, seed=args.seed)
    held_out = generate_pretraining_maps(64, seed=args.seed + 7)
    encoder = MapEncoder()
    before = float(sdf_regression_loss(encoder, *held_out))
    pretrain_encoder(encoder, masks, sdf, extents, steps=args.steps, batch_size=args.batch_size, lr=args.lr,
                     seed=args.seed)
    with torch.no_grad():
        after = float(sdf_regression_loss(encoder, *held_out))
    path = encoder.save(args.out)
    print(f"held-out SDF loss {before:.4f} -> {after:.4f}; saved {path} ({time.perf_counter() - t0:.0f} s)")


if __name__ == "__main__":
    main()
