"""Map images and the image -> obstacle mask step of section 4-A (the mask M that eqs. 7-9 read).

The paper runs MobileSAM on an arbitrary map image to get the obstacle mask M. This module gives

- :func:`render_map_image`: an RGB image of a mask with what real top-down map images have and a
  clean mask has not: uneven lighting (a linear ramp and a spot), tinted floor and obstacles, a
  low-frequency texture, soft edges, sensor noise and small specks of dirt;
- :func:`extract_obstacle_mask`: the default OpenCV pipeline (:class:`OpenCVMaskExtractor`):
  greyscale, flat-field correction against a background estimated by a large morphological
  closing (so the threshold adapts to uneven light), Otsu threshold, morphological open/close and
  removal of small blobs and holes;
- a pluggable extractor protocol (:class:`MaskExtractor`: any callable ``image -> bool [H, W]``),
  and :class:`SegmentAnythingExtractor`, an optional backend on the ``segment_anything`` package
  that runs only when the package is importable and a local checkpoint file is given (nothing is
  ever downloaded);
- :func:`mask_iou` and :func:`extraction_iou`, the measure of the pipeline on generated images.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from typing import Optional, Protocol, Sequence, Union, runtime_checkable

import cv2
import numpy as np

from .sdf import as_mask_batch

__all__ = [
    "render_map_image",
    "extract_obstacle_mask",
    "MaskExtractor",
    "OpenCVMaskExtractor",
    "SegmentAnythingExtractor",
    "mask_iou",
    "extraction_iou",
]


def render_map_image(
    mask,
    rng: Union[np.random.Generator, int, None] = None,
    floor_color: Optional[Sequence[int]] = None,
    obstacle_color: Optional[Sequence[int]] = None,
    lighting: float = 0.45,
    texture: float = 0.08,
    noise: float = 8.0,
    specks: int = 12,
    blur: float = 0.8,
) -> np.ndarray:
    """RGB map image ``np.uint8 [H, W, 3]`` of an obstacle mask (True = obstacle, drawn dark).

    Args:
        mask: obstacle mask ``[H, W]``.
        rng: seed or generator; the same seed gives the same image.
        floor_color, obstacle_color: base RGB colours; random light floor / dark obstacles by default.
        lighting: strength of the illumination field (a random linear ramp times a random spot);
            brightness varies by about ``1 +- lighting`` across the image.
        texture: amplitude of a multiplicative low-frequency texture.
        noise: standard deviation of the additive Gaussian pixel noise (grey levels).
        specks: number of small dark/bright specks (dirt) scattered on the image.
        blur: Gaussian sigma in pixels of the optics (soft edges).
    """
    if np.ndim(mask) != 2:
        raise ValueError(f"mask must be 2-D [H, W] to render one image, got shape {np.shape(mask)}")
    mask = as_mask_batch(mask)[0]
    rng = rng if isinstance(rng, np.random.Generator) else np.random.default_rng(rng)
    height, width = mask.shape
    floor = np.asarray(floor_color if floor_color is not None else rng.uniform(170, 235, size=3), dtype=np.float32)
    dark = np.asarray(obstacle_color if obstacle_color is not None else rng.uniform(20, 80, size=3), dtype=np.float32)
    image = np.where(mask[..., None], dark, floor).astype(np.float32)
    if blur > 0:
        image = cv2.GaussianBlur(image, (0, 0), blur)

    yy, xx = np.mgrid[0:height, 0:width].astype(np.float32)
    yy, xx = yy / max(height - 1, 1), xx / max(width - 1, 1)
    angle = rng.uniform(0, 2 * np.pi)
    ramp = (np.cos(angle) * (xx - 0.5) + np.sin(angle) * (yy - 0.5)) * 2.0  # in [-1.4, 1.4]
    cy, cx = rng.uniform(0, 1, size=2)
    spot = np.exp(-((xx - cx) ** 2 + (yy - cy) ** 2) / (2 * rng.uniform(0.15, 0.4) ** 2))
    light = 1.0 + lighting * (0.5 * ramp + spot - 0.5)
    grain = cv2.resize(rng.normal(0, 1, size=(max(2, height // 16), max(2, width // 16))).astype(np.float32),
                       (width, height), interpolation=cv2.INTER_CUBIC)
    image = image * (light * (1.0 + texture * grain))[..., None]

    for _ in range(int(specks)):
        r = int(rng.integers(1, 3))
        centre = (int(rng.integers(0, width)), int(rng.integers(0, height)))
        value = rng.uniform(0, 60) if rng.random() < 0.5 else rng.uniform(200, 255)
        cv2.circle(image, centre, r, (float(value),) * 3, thickness=-1)

    image = image + rng.normal(0, noise, size=image.shape).astype(np.float32)
    return np.clip(image, 0, 255).astype(np.uint8)


@runtime_checkable
class MaskExtractor(Protocol):
    """Anything that turns a map image ``[H, W, 3]`` or ``[H, W]`` into an obstacle mask ``bool [H, W]``."""

    def __call__(self, image: np.ndarray) -> np.ndarray: ...


def _as_grey(image) -> np.ndarray:
    arr = np.asarray(image)
    if arr.size == 0:
        raise ValueError(f"image is empty (shape {arr.shape}): expected [H, W] or [H, W, 3]")
    if arr.ndim == 3 and arr.shape[-1] == 1:
        arr = arr[..., 0]
    if arr.ndim == 3 and arr.shape[-1] == 4:
        arr = arr[..., :3]
    if not (arr.ndim == 2 or (arr.ndim == 3 and arr.shape[-1] == 3)):
        raise ValueError(f"image must be greyscale [H, W] or RGB [H, W, 3], got shape {arr.shape}")
    if arr.dtype == np.uint8:
        pass
    elif np.issubdtype(arr.dtype, np.floating):
        if not np.all(np.isfinite(arr)):
            raise ValueError("image contains NaN or inf")
        scale = 255.0 if arr.max() <= 1.0 else 1.0
        arr = np.clip(arr * scale, 0, 255).astype(np.uint8)
    elif np.issubdtype(arr.dtype, np.integer) or arr.dtype == bool:
        arr = np.clip(arr.astype(np.int64) * (255 if arr.dtype == bool else 1), 0, 255).astype(np.uint8)
    else:
        raise ValueError(f"image must hold numbers, got dtype {arr.dtype}")
    return cv2.cvtColor(arr, cv2.COLOR_RGB2GRAY) if arr.ndim == 3 else arr


def _otsu_dark(grey: np.ndarray, background: np.ndarray) -> np.ndarray:
    """Otsu threshold of the flat-field corrected image: 1 where darker than the floor."""
    flat = np.clip(grey.astype(np.float32) / np.maximum(background, 1.0) * 200.0, 0, 255).astype(np.uint8)
    _, binary = cv2.threshold(flat, 0, 1, cv2.THRESH_BINARY_INV + cv2.THRESH_OTSU)
    return binary


def _remove_small(binary: np.ndarray, min_area: int) -> np.ndarray:
    """Drop connected components of ``binary`` smaller than ``min_area`` pixels."""
    count, labels, stats, _ = cv2.connectedComponentsWithStats(binary.astype(np.uint8), connectivity=8)
    keep = stats[:, cv2.CC_STAT_AREA] >= min_area
    keep[0] = False
    return keep[labels]


@dataclass
class OpenCVMaskExtractor:
    """The default image -> obstacle mask pipeline (OpenCV only).

    Args:
        obstacles: ``"dark"`` (obstacles darker than the floor, as in map images and ROS maps) or ``"bright"``.
        background_kernel: side in pixels of the closing that estimates the floor's illumination;
            ``None`` = a quarter of the image's shorter side. It must exceed the widest obstacle.
        denoise: median filter aperture (odd; 0 = off) against sensor noise and specks.
        threshold: ``"otsu"`` on the flat-field corrected image, or ``"adaptive"``
            (``cv2.adaptiveThreshold`` with ``block_size`` and ``offset``, for images whose floor
            brightness varies faster than any obstacle).
        block_size, offset: parameters of the adaptive threshold.
        morphology: side of the open-then-close structuring element (0 = off).
        min_area: connected components (obstacles and holes) smaller than this many pixels are removed;
            ``None`` = 0.05 % of the image.
        refine: rounds of re-estimating the illumination from the floor found so far (handles
            obstacles wider than ``background_kernel``).
    """

    obstacles: str = "dark"
    background_kernel: Optional[int] = None
    denoise: int = 3
    threshold: str = "otsu"
    block_size: int = 75
    offset: float = 25.0
    morphology: int = 3
    min_area: Optional[int] = None
    refine: int = 1

    def __post_init__(self):
        if self.obstacles not in ("dark", "bright"):
            raise ValueError(f"obstacles must be 'dark' or 'bright', got {self.obstacles!r}")
        if self.threshold not in ("otsu", "adaptive"):
            raise ValueError(f"threshold must be 'otsu' or 'adaptive', got {self.threshold!r}")
        if self.denoise and self.denoise % 2 == 0:
            raise ValueError(f"denoise must be an odd aperture or 0, got {self.denoise}")
        if self.block_size < 3 or self.block_size % 2 == 0:
            raise ValueError(f"block_size must be odd and >= 3, got {self.block_size}")

    def __call__(self, image: np.ndarray) -> np.ndarray:
        grey = _as_grey(image)
        if self.obstacles == "bright":
            grey = 255 - grey
        height, width = grey.shape
        if self.denoise:
            grey = cv2.medianBlur(grey, self.denoise)
        if self.threshold == "otsu":
            side = self.background_kernel or max(3, min(height, width) // 4)
            side += 1 - side % 2
            kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (side, side))
            # The floor is bright: a closing wider than any obstacle erases the obstacles and leaves
            # the illumination, which the image is divided by (flat-field correction).
            background = cv2.morphologyEx(grey, cv2.MORPH_CLOSE, kernel, borderType=cv2.BORDER_REFLECT)
            background = cv2.GaussianBlur(background.astype(np.float32), (0, 0), side / 4)
            binary = _otsu_dark(grey, background)
            for _ in range(self.refine):
                # Obstacles wider than the closing survive it; re-estimate the light from the floor
                # found so far only (normalised convolution), which does not care about obstacle size.
                floor = 1.0 - cv2.dilate(binary, np.ones((3, 3), np.uint8)).astype(np.float32)
                sigma = side / 4
                weight = cv2.GaussianBlur(floor, (0, 0), sigma)
                light = cv2.GaussianBlur(grey.astype(np.float32) * floor, (0, 0), sigma)
                background = np.where(weight > 1e-3, light / np.maximum(weight, 1e-3), background)
                binary = _otsu_dark(grey, background)
        else:
            binary = cv2.adaptiveThreshold(
                grey, 1, cv2.ADAPTIVE_THRESH_GAUSSIAN_C, cv2.THRESH_BINARY_INV, self.block_size, self.offset
            )
        if self.morphology:
            kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (self.morphology, self.morphology))
            binary = cv2.morphologyEx(binary, cv2.MORPH_OPEN, kernel)
            binary = cv2.morphologyEx(binary, cv2.MORPH_CLOSE, kernel)
        min_area = self.min_area if self.min_area is not None else max(4, int(0.0005 * height * width))
        mask = _remove_small(binary > 0, min_area)
        holes = _remove_small(~mask, min_area)
        return mask | ~holes


class SegmentAnythingExtractor:
    """Optional backend: Segment Anything's automatic masks, kept where they are darker than the floor.

    Needs the ``segment_anything`` package and a **local** checkpoint file (e.g. ``sam_vit_b_01ec64.pth``
    or a MobileSAM state dict loadable by the same registry); nothing is downloaded. The automatic
    mask generator proposes segments; the floor is the brightest large segment set, and a segment is
    an obstacle when its mean grey level is below the Otsu split of the segment means.

    Args:
        checkpoint: path of the model weights.
        model_type: key of ``segment_anything.sam_model_registry`` (``"vit_b"``, ``"vit_l"``, ``"vit_h"``).
        device: torch device of the model.
        **generator_kwargs: passed to ``SamAutomaticMaskGenerator``.
    """

    def __init__(self, checkpoint: Union[str, os.PathLike], model_type: str = "vit_b", device: str = "cpu", **generator_kwargs):
        try:
            import segment_anything  # noqa: F401
        except ImportError as exc:
            raise ImportError(
                "SegmentAnythingExtractor needs the segment_anything package (pip install dscrl[sam]); "
                "the default OpenCVMaskExtractor needs nothing extra"
            ) from exc
        path = os.fspath(checkpoint) if checkpoint is not None else None
        if not path or not os.path.isfile(path):
            raise ValueError(f"checkpoint {checkpoint!r} is not a file: give a local SAM checkpoint (nothing is downloaded)")
        from segment_anything import SamAutomaticMaskGenerator, sam_model_registry

        if model_type not in sam_model_registry:
            raise ValueError(f"model_type must be one of {sorted(sam_model_registry)}, got {model_type!r}")
        model = sam_model_registry[model_type](checkpoint=path).to(device)
        self._generator = SamAutomaticMaskGenerator(model, **generator_kwargs)

    def __call__(self, image: np.ndarray) -> np.ndarray:
        grey = _as_grey(image)
        rgb = cv2.cvtColor(grey, cv2.COLOR_GRAY2RGB) if np.asarray(image).ndim == 2 else np.asarray(image)[..., :3].astype(np.uint8)
        segments = self._generator.generate(rgb)
        mask = np.zeros(grey.shape, dtype=bool)
        if not segments:
            return mask
        means = np.array([grey[s["segmentation"]].mean() for s in segments], dtype=np.float32)
        split, _ = cv2.threshold(means.reshape(-1, 1).clip(0, 255).astype(np.uint8), 0, 255, cv2.THRESH_BINARY + cv2.THRESH_OTSU)
        for segment, mean in zip(segments, means):
            if mean < split:
                mask |= segment["segmentation"]
        return mask


def extract_obstacle_mask(image, extractor: Optional[MaskExtractor] = None, **params) -> np.ndarray:
    """Obstacle mask ``np.bool_ [H, W]`` (True = obstacle) from a map image ``[H, W, 3]`` or ``[H, W]``.

    ``extractor`` is any :class:`MaskExtractor`; by default an :class:`OpenCVMaskExtractor` built
    from ``params`` (see its arguments).

    Example:
        >>> from dscrl.maps import Layout, Circle
        >>> layout = Layout((-1, -1, 1, 1), (Circle((0.3, 0.2), 0.3),))
        >>> truth = layout.rasterize(128)
        >>> mask = extract_obstacle_mask(layout.render_image(128, rng=0))
        >>> mask.shape, mask_iou(mask, truth) > 0.95
        ((128, 128), True)
    """
    if extractor is not None and params:
        raise ValueError(f"give either an extractor or OpenCV parameters, not both (got {sorted(params)})")
    extractor = extractor if extractor is not None else OpenCVMaskExtractor(**params)
    mask = np.asarray(extractor(image))
    grey_shape = np.asarray(image).shape[:2]
    if mask.shape != grey_shape:
        raise ValueError(f"extractor returned a mask of shape {mask.shape}, expected {grey_shape}")
    return mask.astype(bool)


def mask_iou(predicted, truth) -> float:
    """Intersection over union of the obstacle pixels of two masks (1.0 when both are empty)."""
    predicted, truth = np.asarray(predicted, dtype=bool), np.asarray(truth, dtype=bool)
    if predicted.shape != truth.shape:
        raise ValueError(f"masks differ in shape: {predicted.shape} vs {truth.shape}")
    union = np.logical_or(predicted, truth).sum()
    return 1.0 if union == 0 else float(np.logical_and(predicted, truth).sum() / union)


def extraction_iou(
    num_images: int = 200,
    seed: int = 0,
    preset: str = "turtlebot3",
    resolution: int = 224,
    extractor: Optional[MaskExtractor] = None,
    progress: bool = False,
) -> np.ndarray:
    """IoU of ``extractor`` (default pipeline) on ``num_images`` seeded generated map images -> ``[num_images]``."""
    from tqdm.auto import tqdm

    from .layout import LayoutGenerator

    gen = LayoutGenerator.from_preset(preset)
    scores = []
    for child in tqdm(np.random.SeedSequence(seed).spawn(int(num_images)), desc="images", disable=not progress):
        rng = np.random.default_rng(child)
        layout = gen.sample(rng)
        truth = layout.rasterize(resolution)
        image = render_map_image(truth, rng)
        scores.append(mask_iou(extract_obstacle_mask(image, extractor), truth))
    return np.array(scores)


if __name__ == "__main__":  # python -m dscrl.maps.image [out.png]: the IoU figure of docs/results/maps.md
    import sys

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from .layout import LayoutGenerator

    scores = extraction_iou(200, seed=0, progress=True)
    print(f"IoU over 200 seeded turtlebot3 images (224 x 224): mean {scores.mean():.4f}, "
          f"min {scores.min():.4f}, 5th percentile {np.quantile(scores, 0.05):.4f}")
    out = sys.argv[1] if len(sys.argv) > 1 else "maps_iou.png"
    rng = np.random.default_rng(np.random.SeedSequence(0).spawn(1)[0])
    layout = LayoutGenerator.from_preset("turtlebot3").sample(rng)
    truth = layout.rasterize(224)
    image = render_map_image(truth, rng)
    fig, axes = plt.subplots(1, 4, figsize=(16, 4))
    extent = (layout.extent[0], layout.extent[2], layout.extent[1], layout.extent[3])
    axes[0].imshow(image, extent=extent, origin="upper")
    axes[0].set_title("rendered map image")
    axes[1].imshow(extract_obstacle_mask(image), cmap="gray_r", extent=extent, origin="upper")
    axes[1].set_title("extracted mask")
    axes[2].imshow(truth, cmap="gray_r", extent=extent, origin="upper")
    axes[2].set_title("true mask")
    axes[3].hist(scores, bins=30)
    axes[3].axvline(0.95, color="r", linestyle="--", label="target 0.95")
    axes[3].set_title(f"IoU over 200 images (mean {scores.mean():.3f})")
    axes[3].set_xlabel("IoU")
    axes[3].legend()
    fig.tight_layout()
    fig.savefig(out, dpi=100)
    print(f"wrote {out}")
