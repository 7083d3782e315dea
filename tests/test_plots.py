"""dscrl.plots: episode panels and the top-down episode clip."""

import numpy as np
import pytest

from dscrl.plots import save_episode_clip, save_episodes
from dscrl.tasks import make_task

MASK = np.zeros((32, 32), dtype=bool)
MASK[10:14, 10:20] = True
EXTENT = (-1.21, -1.21, 1.21, 1.21)
PATH = np.stack([np.linspace(-1.0, 1.0, 25), np.linspace(-1.0, 0.5, 25)], -1)


def test_a_gif_clip_has_one_frame_per_step_up_to_max_frames(tmp_path):
    from PIL import Image

    regions = make_task("sequence").regions
    clip = save_episode_clip(tmp_path / "episode.gif", MASK, EXTENT, regions, PATH[::3], PATH, title="test")
    with Image.open(clip) as image:
        assert image.n_frames == 25
        first = np.asarray(image.convert("RGB"))
        image.seek(24)
        last = np.asarray(image.convert("RGB"))
    assert first.shape == last.shape and not np.array_equal(first, last)  # the robot moved
    with Image.open(save_episode_clip(tmp_path / "short.gif", MASK, EXTENT, trajectory=PATH, max_frames=10)) as image:
        assert image.n_frames <= 11  # every third step, and the last one


def test_an_mp4_clip_is_written_with_opencv(tmp_path):
    import cv2

    clip = save_episode_clip(tmp_path / "episode.mp4", MASK, EXTENT, trajectory=PATH)
    video = cv2.VideoCapture(str(clip))
    if not video.isOpened():
        pytest.skip("this OpenCV build cannot read mp4v back")
    assert int(video.get(cv2.CAP_PROP_FRAME_COUNT)) == 25
    video.release()


@pytest.mark.parametrize("name, trajectory, match", [
    ("clip.avi", PATH, "as .mp4 or .gif"),
    ("clip.gif", PATH[:, :1], r"\[S >= 1, 2\]"),
    ("clip.gif", np.zeros((0, 2)), r"\[S >= 1, 2\]"),
])
def test_bad_clip_requests_are_refused_before_any_file_is_written(tmp_path, name, trajectory, match):
    with pytest.raises(ValueError, match=match):
        save_episode_clip(tmp_path / name, MASK, EXTENT, trajectory=trajectory)
    assert not any(tmp_path.iterdir())


def test_episode_panels_image(tmp_path):
    path = save_episodes(tmp_path / "panels.png", [dict(mask=MASK, extent=EXTENT, plan=PATH[::3], trajectory=PATH,
                                                        title="success")] * 2, suptitle="two")
    assert path.stat().st_size > 1000


@pytest.mark.parametrize("extra, match", [(["--clip-out", "clip.avi"], "as .mp4 or .gif"),
                                          (["--clip-out", "clip.gif", "--clip-episode", "5"], r"in 0\.\.3")])
def test_dscrl_eval_refuses_a_bad_clip_request_before_loading_anything(tmp_path, extra, match):
    from dscrl.cli import _eval

    with pytest.raises(SystemExit, match=match):
        _eval([str(tmp_path / "no_such_run"), "--episodes", "4", *extra])


def test_a_clip_with_frames_beside_the_map_is_wider_and_write_clip_checks_its_frames(tmp_path):
    from PIL import Image

    from dscrl.plots import write_clip

    beside = [np.full((60, 80, 3), 40 * (k % 6), np.uint8) for k in range(len(PATH) - 1)]
    with Image.open(save_episode_clip(tmp_path / "plain.gif", MASK, EXTENT, trajectory=PATH)) as image:
        plain = image.size
    with Image.open(save_episode_clip(tmp_path / "both.gif", MASK, EXTENT, trajectory=PATH, beside=beside)) as image:
        both = image.size
        assert image.n_frames == len(PATH)
    assert both[1] == plain[1] and both[0] == plain[0] + round(80 * plain[1] / 60)
    with pytest.raises(ValueError, match="one caption per frame"):
        write_clip(tmp_path / "c.gif", beside, captions=["only one"])
    with pytest.raises(ValueError, match="of one size"):
        write_clip(tmp_path / "c.gif", [beside[0], np.zeros((10, 10, 3), np.uint8)])
    assert write_clip(tmp_path / "c.mp4", beside, captions=[f"t = {k}" for k in range(len(beside))]).exists()


def test_run_labels_are_the_fewest_path_parts_that_tell_runs_apart(tmp_path):
    from dscrl.plots import run_labels

    assert run_labels([tmp_path / "x" / "seed0", tmp_path / "x" / "seed1"]) == ["seed0", "seed1"]
    assert run_labels([tmp_path / "a" / "rs" / "seed0", tmp_path / "b" / "rs" / "seed0"]) == ["a/rs/seed0",
                                                                                              "b/rs/seed0"]
    with pytest.raises(ValueError, match="not distinct"):
        run_labels([tmp_path / "x", tmp_path / "x"])
