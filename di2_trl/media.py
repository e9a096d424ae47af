"""Files for people: depth colormaps, PNG frames, MP4 videos and matplotlib figures, written atomically."""

from __future__ import annotations

import os
import tempfile
from collections.abc import Iterable
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from di2_trl.io import atomic_write_bytes


def depth_bgr(depth: np.ndarray, lo: float | None = None, hi: float | None = None) -> np.ndarray:
    """[H, W] metres -> [H, W, 3] uint8 BGR (turbo, near = warm); pixels <= 0 (missing) are black.

    Without ``lo``/``hi`` the range is the frame's own valid range, for contrast.
    """
    valid = depth > 0
    if lo is None:
        lo = float(depth[valid].min()) if valid.any() else 0.0
    if hi is None:
        hi = float(depth[valid].max()) if valid.any() else 1.0
    norm = np.clip((depth - lo) / max(hi - lo, 1e-6), 0, 1)
    img = cv2.applyColorMap((255 * (1 - norm)).astype(np.uint8), cv2.COLORMAP_TURBO)
    img[~valid] = 0
    return img


def write_png(img_bgr: np.ndarray, out: str | Path) -> Path:
    ok, buf = cv2.imencode(".png", np.ascontiguousarray(img_bgr))
    if not ok:
        raise RuntimeError(f"cannot encode PNG for {out}")
    atomic_write_bytes(out, buf.tobytes())
    return Path(out)


def write_mp4(frames_bgr: Iterable[np.ndarray], out: str | Path, fps: int = 20) -> Path:
    """Stream BGR frames (all of one size) into an MP4 (mp4v) that appears only when complete."""
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{out.stem}.", suffix=".tmp.mp4", dir=out.parent)
    os.close(fd)
    writer = None
    try:
        for frame in frames_bgr:
            frame = np.ascontiguousarray(frame[: frame.shape[0] // 2 * 2, : frame.shape[1] // 2 * 2])  # even sizes
            if writer is None:
                h, w = frame.shape[:2]
                writer = cv2.VideoWriter(tmp, cv2.VideoWriter_fourcc(*"mp4v"), fps, (w, h))
                if not writer.isOpened():
                    raise RuntimeError(f"OpenCV cannot write MP4 to {out} (no mp4v encoder)")
            writer.write(frame)
        if writer is None:
            raise ValueError(f"no frames to write to {out}")
        writer.release()
        writer = None
        os.replace(tmp, out)
    finally:
        if writer is not None:
            writer.release()
        if os.path.exists(tmp):
            os.unlink(tmp)
    return out


def save_figure(fig: Any, path: str | Path, dpi: int = 120) -> Path:
    """Save a matplotlib figure atomically (rendered in memory, then written and renamed) and close it."""
    import io

    import matplotlib.pyplot as plt

    path = Path(path)
    buf = io.BytesIO()
    try:
        fig.savefig(buf, dpi=dpi, format=path.suffix.lstrip(".") or "png")
    finally:
        plt.close(fig)
    atomic_write_bytes(path, buf.getvalue())
    return path
