"""Looking at data: each camera's RGB beside a colormapped depth image (the camera's fixed near..far range, with a
metre colour bar), the actions plotted below with a cursor at the current step; as an MP4 of an episode or a PNG of
one frame."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from di2_trl import keys
from di2_trl.data.storage import Dataset
from di2_trl.media import DEPTH_RANGE_M, depth_bgr, depth_colorbar, put_label, write_mp4, write_png

_ACTION_NAMES = ("dx", "dy", "dz", "droll", "dpitch", "dyaw", "grip")


def _tile(
    td_step: dict[str, np.ndarray], cams: list[str], near_far: dict[str, tuple[float, float]], scale: int
) -> np.ndarray:
    rows = []
    for cam in cams:
        rgb = td_step[f"rgb/{cam}"]  # [H, W, 3] uint8 RGB
        d = td_step[f"depth/{cam}"]  # [H, W] metres, 0 = missing
        near, far = near_far[cam]
        pair = np.concatenate([cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR), depth_bgr(d, near, far)], axis=1)
        pair = cv2.resize(pair, None, fx=scale, fy=scale, interpolation=cv2.INTER_NEAREST)
        pair = np.concatenate([pair, depth_colorbar(pair.shape[0], near, far)], axis=1)
        put_label(pair, cam, (4, 14))
        rows.append(pair)
    return np.concatenate(rows, axis=0)


def _action_plot(actions: np.ndarray, width: int, height: int) -> tuple[np.ndarray, float, float]:
    """The action curves as a BGR image, plus the pixel x of step 0 and the pixels per step."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    dpi = 100
    fig, ax = plt.subplots(figsize=(width / dpi, height / dpi), dpi=dpi)
    steps = np.arange(len(actions))
    for i in range(actions.shape[1]):
        ax.plot(steps, actions[:, i], lw=1, label=_ACTION_NAMES[i] if i < len(_ACTION_NAMES) else f"a{i}")
    ax.set_xlim(0, max(len(actions) - 1, 1))
    ax.set_ylim(-1.05, 1.05)
    ax.set_xlabel("step")
    ax.legend(loc="upper right", ncol=7, fontsize=6, frameon=False)
    fig.tight_layout(pad=0.3)
    fig.canvas.draw()
    img = np.asarray(fig.canvas.buffer_rgba())[..., :3]
    x0 = ax.transData.transform((0, 0))[0]
    x1 = ax.transData.transform((max(len(actions) - 1, 1), 0))[0]
    plt.close(fig)
    return cv2.cvtColor(np.ascontiguousarray(img), cv2.COLOR_RGB2BGR), x0, (x1 - x0) / max(len(actions) - 1, 1)


def episode_frames(ds: Dataset, episode: int, *, scale: int | None = None) -> list[np.ndarray]:
    """BGR uint8 frames of one episode (cameras stacked, RGB | depth), actions below."""
    td = ds.episode(episode)
    cams = ds.cameras
    h = int(td.get(keys.rgb(cams[0])).shape[-2])
    scale = scale if scale is not None else max(1, 256 // h)
    # each camera's depth clip range from the manifest: one colour = one distance over the whole dataset
    near_far = {c: (float(v.get("near", DEPTH_RANGE_M[0])), float(v.get("far", DEPTH_RANGE_M[1])))
                for c, v in ds.manifest["cameras"].items()}
    arrays = {}
    for cam in cams:
        arrays[f"rgb/{cam}"] = td.get(keys.rgb(cam)).permute(0, 2, 3, 1).numpy()
        arrays[f"depth/{cam}"] = td.get(keys.depth(cam))[:, 0].numpy()
    actions = td.get(keys.ACTION).float().numpy()
    first = _tile({k: v[0] for k, v in arrays.items()}, cams, near_far, scale)
    width = first.shape[1] - first.shape[1] % 2
    plot, x0, dx = _action_plot(actions, width, 160)
    frames = []
    for t in range(len(actions)):
        top = _tile({k: v[t] for k, v in arrays.items()}, cams, near_far, scale)[:, :width]
        bottom = plot.copy()
        x = int(round(x0 + dx * t))
        cv2.line(bottom, (x, 0), (x, bottom.shape[0] - 1), (0, 0, 0), 1)
        frame = np.concatenate([top, bottom[:, :width]], axis=0)
        frames.append(frame[: frame.shape[0] - frame.shape[0] % 2])  # even sizes for codecs
    return frames


def write_episode_video(ds: Dataset, episode: int, out: str | Path, *, fps: int = 20) -> Path:
    return write_mp4(episode_frames(ds, episode), out, fps=fps)


def write_frame_png(ds: Dataset, episode: int, frame: int, out: str | Path) -> Path:
    out = Path(out)
    frames = episode_frames(ds, episode)
    if not 0 <= frame < len(frames):
        raise ValueError(f"{ds.root}: frame {frame} out of range for episode {episode} ({len(frames)} steps)")
    return write_png(frames[frame], out)


