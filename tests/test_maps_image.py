"""Map images and the image -> obstacle mask pipeline (section 4-A): rendering, extraction, IoU."""

import numpy as np
import pytest

from dscrl.maps import Circle, Layout, LayoutGenerator, extract_obstacle_mask
from dscrl.maps.image import (
    MaskExtractor,
    OpenCVMaskExtractor,
    SegmentAnythingExtractor,
    extraction_iou,
    mask_iou,
    render_map_image,
)


def test_rendered_image_is_noisy_unevenly_lit_and_seeded():
    layout = LayoutGenerator.from_preset("turtlebot3").sample(np.random.default_rng(0))
    mask = layout.rasterize(224)
    image = layout.render_image(224, rng=3)
    assert image.shape == (224, 224, 3) and image.dtype == np.uint8
    np.testing.assert_array_equal(image, render_map_image(mask, rng=3))
    assert not np.array_equal(image, render_map_image(mask, rng=4))
    grey = image.mean(-1)
    floor = grey[~mask]
    # Obstacles are darker than the floor, but the floor itself is far from uniform.
    assert grey[mask].mean() < floor.mean() - 60
    assert floor.std() > 10

    # The lighting makes the task harder than a clean mask: even the best global threshold per image
    # (chosen with the true mask) falls short of what the adaptive pipeline gets without it.
    gen = LayoutGenerator.from_preset("turtlebot3")
    global_best, pipeline = [], []
    for seed in range(12):
        rng = np.random.default_rng(seed)
        truth = gen.sample(rng).rasterize(224)
        grey = render_map_image(truth, rng).mean(-1)
        global_best.append(max(mask_iou(grey < t, truth) for t in range(30, 230, 5)))
        pipeline.append(mask_iou(extract_obstacle_mask(grey.astype(np.uint8)), truth))
    assert np.mean(global_best) < 0.95 <= np.mean(pipeline)


def test_default_pipeline_reaches_iou_095_on_seeded_images():
    scores = extraction_iou(num_images=200, seed=0)
    assert scores.shape == (200,)
    assert scores.mean() >= 0.95, f"mean IoU {scores.mean():.4f}"
    assert np.quantile(scores, 0.05) >= 0.93


def test_adaptive_threshold_option_also_handles_uneven_light():
    scores = extraction_iou(num_images=8, seed=5, extractor=OpenCVMaskExtractor(threshold="adaptive"))
    assert scores.mean() >= 0.95


def test_extraction_handles_greyscale_float_and_bright_obstacles():
    layout = Layout((-1, -1, 1, 1), (Circle((0.3, 0.2), 0.3), Circle((-0.5, -0.4), 0.2)))
    truth = layout.rasterize(128)
    image = layout.render_image(128, rng=1)
    grey = image.mean(-1)
    assert mask_iou(extract_obstacle_mask(grey.astype(np.uint8)), truth) > 0.95
    assert mask_iou(extract_obstacle_mask(grey / 255.0), truth) > 0.95
    inverted = 255 - image
    assert mask_iou(extract_obstacle_mask(inverted, obstacles="bright"), truth) > 0.95
    assert mask_iou(extract_obstacle_mask(inverted), truth) < 0.5


def test_small_specks_are_removed():
    image = np.full((100, 100), 220, np.uint8)
    image[10:12, 10:12] = 0  # a 4-pixel speck
    image[40:70, 40:70] = 30  # a real obstacle
    mask = extract_obstacle_mask(image, min_area=10, denoise=0, morphology=0)
    assert not mask[10:12, 10:12].any() and mask[45:65, 45:65].all()


def test_extractor_protocol_is_pluggable():
    class Threshold:
        def __call__(self, image):
            return np.asarray(image).mean(-1) < 100

    assert isinstance(Threshold(), MaskExtractor) and isinstance(OpenCVMaskExtractor(), MaskExtractor)
    image = np.full((8, 8, 3), 200, np.uint8)
    image[:2] = 0
    assert extract_obstacle_mask(image, extractor=Threshold()).sum() == 16
    with pytest.raises(ValueError, match="shape"):
        extract_obstacle_mask(image, extractor=lambda im: np.zeros((3, 3), bool))
    with pytest.raises(ValueError, match="either"):
        extract_obstacle_mask(image, extractor=Threshold(), denoise=3)


@pytest.mark.parametrize(
    "image, message",
    [(np.zeros((0, 0), np.uint8), "empty"), (np.zeros((4, 4, 2), np.uint8), "shape"), (np.full((4, 4), np.nan), "NaN")],
)
def test_bad_images_raise_value_error(image, message):
    with pytest.raises(ValueError, match=message):
        extract_obstacle_mask(image)


def test_bad_pipeline_parameters_are_named():
    with pytest.raises(ValueError, match="obstacles"):
        OpenCVMaskExtractor(obstacles="grey")
    with pytest.raises(ValueError, match="denoise"):
        OpenCVMaskExtractor(denoise=4)


def test_segment_anything_backend_never_downloads(tmp_path):
    try:
        import segment_anything  # noqa: F401
    except ImportError:
        with pytest.raises(ImportError, match="segment_anything"):
            SegmentAnythingExtractor(tmp_path / "sam.pth")
    else:
        with pytest.raises(ValueError, match="not a file"):
            SegmentAnythingExtractor(tmp_path / "missing.pth")
