"""Videos people can play and read: H.264 MP4 (PyAV), a clear fallback without it, depth on a fixed metre scale with
its colour bar, titles that wrap instead of being cut, labels readable on light and dark scenes."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from di2_trl import keys, media
from di2_trl.data.storage import open_dataset
from di2_trl.data.synthetic import make_synthetic_dataset, synthetic_rollout
from di2_trl.data.viewer import episode_frames
from di2_trl.evaluation.results import Episode
from di2_trl.evaluation.video import rollout_frames

av = pytest.importorskip("av")


def _frames(n=6, h=34, w=50):
    g = np.random.default_rng(0)
    return [g.integers(0, 256, (h, w, 3), dtype=np.uint8) for _ in range(n)]


def test_videos_are_h264_yuv420p_and_keep_their_frames(tmp_path):
    out = media.write_mp4(_frames(), tmp_path / "v.mp4", fps=10)
    with av.open(str(out)) as c:
        s = c.streams.video[0]
        assert s.codec_context.name == "h264" and s.codec_context.pix_fmt == "yuv420p"
        assert (s.width, s.height) == (50, 34)
        assert sum(1 for _ in c.decode(video=0)) == 6
    assert not [p for p in tmp_path.iterdir() if p.name != "v.mp4"]  # no temporary file left


def test_without_h264_the_fallback_says_so_and_still_writes(tmp_path, monkeypatch):
    monkeypatch.setattr(media, "_h264_codec", lambda: None)
    with pytest.warns(media.VideoCodecWarning, match=r"no H\.264 encoder.*pip install av.*mp4v"):
        out = media.write_mp4(_frames(), tmp_path / "v.mp4")
    with av.open(str(out)) as c:
        assert c.streams.video[0].codec_context.name == "mpeg4"


def test_mismatched_frame_sizes_and_no_frames_are_refused(tmp_path):
    with pytest.raises(ValueError, match="differ in size"):
        media.write_mp4(_frames(2) + _frames(1, h=40), tmp_path / "v.mp4")
    with pytest.raises(ValueError, match="no frames"):
        media.write_mp4([], tmp_path / "w.mp4")
    assert not list(tmp_path.iterdir())


def _episode(task="spatial/t", success=True):
    return Episode(task=task, init_index=3, init_seed=0, success=success, steps=4, ret=float(success))


def _pixel_colour_at(depth_value: float, shift: float) -> np.ndarray:
    """The eval video's colour of a pixel at ``depth_value`` in an episode whose other depths are shifted."""
    traj = synthetic_rollout(4, size=16, seed=0)
    for c in keys.CAMERAS:
        d = traj.get(keys.depth(c)) + shift
        d[:, 0, 5, 5] = depth_value
        traj.set(keys.depth(c), d)
    frame = rollout_frames(traj, _episode(), cams=list(keys.CAMERAS), depth_range=(0.01, 3.0))[0]
    return frame[22 + 5 * 10 + 5, 160 + 5 * 10 + 5]  # banner, then 10x upscaled cells: RGB | depth


def test_depth_colour_means_one_distance_in_every_episode():
    near, far = _pixel_colour_at(1.0, 0.0), _pixel_colour_at(1.0, 1.0)
    assert (near == far).all()
    assert (near == media.depth_bgr(np.array([[1.0]]), 0.01, 3.0)[0, 0]).all()
    assert not (_pixel_colour_at(2.0, 0.0) == near).all()


def test_colour_bar_runs_over_the_fixed_range_with_metre_ticks():
    bar = media.depth_colorbar(200, 0.01, 3.0)
    assert bar.shape == (200, 56, 3)
    assert (bar[18, 10] == media.depth_bgr(np.array([[0.01]]), 0.01, 3.0)[0, 0]).all()  # near at the top
    assert (bar[200 - 7, 10] == media.depth_bgr(np.array([[3.0]]), 0.01, 3.0)[0, 0]).all()
    assert media._ticks(0.01, 3.0) == [0.5, 1.0, 1.5, 2.0, 2.5, 3.0]
    strip = np.zeros((160, 160, 3), np.uint8)
    media.depth_scale_strip(strip, 0.01, 3.0)
    assert (strip[-5, 4] == media.depth_bgr(np.array([[0.01]]), 0.01, 3.0)[0, 0]).all()


def test_viewer_frames_carry_the_colour_bar(tmp_path):
    ds = open_dataset(make_synthetic_dataset(tmp_path / "ds", episodes_per_task=1, tasks=1, lengths=(4,)))
    frame = episode_frames(ds, 0)[0]
    near, far = ds.manifest["cameras"][ds.cameras[0]]["near"], ds.manifest["cameras"][ds.cameras[0]]["far"]
    width = 2 * 16 * (256 // 16)
    assert frame.shape[1] == width + 56
    assert (frame[18, width + 10] == media.depth_bgr(np.array([[near]]), near, far)[0, 0]).all()


def test_a_long_title_wraps_within_a_narrow_rgb_only_frame():
    traj = synthetic_rollout(4, size=16, seed=0).exclude(*[keys.depth(c) for c in keys.CAMERAS])
    ep = _episode("spatial/pick_up_the_black_bowl_between_the_plate_and_the_ramekin", success=False)
    frames = rollout_frames(traj, ep, cams=list(keys.CAMERAS))
    assert len({f.shape for f in frames}) == 1  # one size for the whole video
    h, w, _ = frames[0].shape
    assert w == 160 and h > 22 + 2 * 160  # the title took more than one line
    lines = media.wrap_text(f"{ep.task}  #3  step 4/4  FAIL", w - 14, 0.4)
    assert len(lines) > 1 and all(media.text_width(x, 0.4) <= w - 14 for x in lines)
    assert "".join(lines).replace(" ", "") == f"{ep.task}#3step4/4FAIL"  # nothing cut off


@pytest.mark.parametrize("background", [0, 255])
def test_labels_read_on_light_and_dark_scenes(background):
    img = np.full((30, 120, 3), background, np.uint8)
    media.put_label(img, "wrist", (4, 16))
    patch = img[4:20, 4:40].astype(int).sum(-1)
    assert patch.max() > 600 and patch.min() < 150  # light text on a dark box, whatever the scene


def test_eval_video_keeps_its_layout_for_rgbd_with_tokens():
    traj = synthetic_rollout(4, size=16, seed=0)
    for cam in keys.CAMERAS:
        traj.set(keys.depth_q_tokens(cam), torch.randn(4, 9, 8))
    frames = rollout_frames(traj, _episode(), cams=list(keys.CAMERAS),
                            token_keys=[keys.depth_q_tokens(c) for c in keys.CAMERAS])
    assert frames[0].shape == (22 + 2 * 160, 3 * 160, 3)
