"""Files for people: depth colormaps with a metre colour bar, outlined labels, PNG frames, H.264 MP4 videos (PyAV)
and matplotlib figures, written atomically."""

from __future__ import annotations

import itertools
import os
import warnings
from collections.abc import Iterable, Iterator
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from di2_trl.io import atomic_write_bytes, make_temp_file

# Where the colour scale is fixed (every video and viewer frame): the envs' default depth clip range
# (envs.EnvConfig.depth_near/depth_far), so one colour means one distance in every frame, episode and file
DEPTH_RANGE_M = (0.01, 3.0)


def depth_bgr(depth: np.ndarray, lo: float | None = None, hi: float | None = None) -> np.ndarray:
    """[H, W] metres -> [H, W, 3] uint8 BGR (turbo, near = warm); pixels <= 0 (missing) are black.

    Without ``lo``/``hi`` the range is the frame's own valid range (contrast, but no fixed scale: the files for people
    pass a fixed range and draw :func:`depth_colorbar` beside it).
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


def put_label(img: np.ndarray, text: str, org: tuple[int, int], scale: float = 0.45,
              colour: tuple[int, int, int] = (255, 255, 255)) -> None:
    """Text that reads on any scene (in place; ``org`` = baseline left, as in ``cv2.putText``): ``colour`` with a dark
    outline over a darkened box, so it neither vanishes on a light scene nor on a dark one."""
    thick = 1 if scale < 0.6 else 2
    (w, h), base = cv2.getTextSize(text, cv2.FONT_HERSHEY_SIMPLEX, scale, thick)
    x0, y0 = max(org[0] - 2, 0), max(org[1] - h - 2, 0)
    x1, y1 = min(org[0] + w + 2, img.shape[1]), min(org[1] + base, img.shape[0])
    if x1 > x0 and y1 > y0:
        img[y0:y1, x0:x1] = (img[y0:y1, x0:x1] * 0.4).astype(img.dtype)
    # the outline is the text itself shifted by one pixel each way: a thicker stroke would also widen OpenCV's
    # letter advance, and the outline would run past the text
    for dx, dy in ((-1, -1), (-1, 0), (-1, 1), (0, -1), (0, 1), (1, -1), (1, 0), (1, 1)):
        cv2.putText(img, text, (org[0] + dx, org[1] + dy), cv2.FONT_HERSHEY_SIMPLEX, scale, (0, 0, 0), thick,
                    cv2.LINE_AA)
    cv2.putText(img, text, org, cv2.FONT_HERSHEY_SIMPLEX, scale, colour, thick, cv2.LINE_AA)


def text_width(text: str, scale: float = 0.45) -> int:
    return cv2.getTextSize(text, cv2.FONT_HERSHEY_SIMPLEX, scale, 1 if scale < 0.6 else 2)[0][0]


def wrap_text(text: str, width: int, scale: float = 0.45) -> list[str]:
    """Split ``text`` at spaces into lines of at most ``width`` pixels; a word wider than that is cut into pieces."""
    lines: list[str] = []
    for word in text.split():
        if lines and text_width(f"{lines[-1]} {word}", scale) <= width:
            lines[-1] = f"{lines[-1]} {word}"
            continue
        while len(word) > 1 and text_width(word, scale) > width:
            cut = next((i for i in range(len(word) - 1, 0, -1) if text_width(word[:i], scale) <= width), 1)
            lines.append(word[:cut])
            word = word[cut:]
        lines.append(word)
    return lines or [""]


def _ticks(lo: float, hi: float) -> list[float]:
    step = next(s for s in (0.1, 0.2, 0.25, 0.5, 1.0, 2.0, 5.0, 10.0, float("inf")) if (hi - lo) / s <= 6)
    if step == float("inf"):
        return [lo, hi]
    first = np.ceil(lo / step - 1e-9) * step
    return [round(float(t), 6) for t in np.arange(first, hi + 1e-9, step)]


def depth_colorbar(height: int, lo: float, hi: float, width: int = 56) -> np.ndarray:
    """A vertical colour bar for :func:`depth_bgr` with range ``lo..hi``: [height, width, 3] BGR, near at the top
    (as the colours run), ticks labelled in metres."""
    panel = np.full((height, width, 3), 24, np.uint8)
    top, bottom = 18, height - 6
    if bottom - top < 8:
        return panel
    rows = np.linspace(lo, hi, bottom - top)[:, None].repeat(12, 1)
    panel[top:bottom, 4:16] = depth_bgr(rows, lo, hi)
    put_label(panel, "depth", (2, 12), 0.35)
    for t in _ticks(lo, hi):
        y = int(round(top + (t - lo) / max(hi - lo, 1e-6) * (bottom - top - 1)))
        cv2.line(panel, (16, y), (20, y), (255, 255, 255), 1)
        put_label(panel, f"{t:g} m", (22, min(max(y + 4, top + 4), bottom)), 0.33)
    return panel


def depth_scale_strip(img: np.ndarray, lo: float, hi: float) -> None:
    """Draw a horizontal colour bar for range ``lo..hi`` with its ends labelled in metres along the bottom of a depth
    image (in place), where a frame has no room for a :func:`depth_colorbar` beside it."""
    h, w = img.shape[:2]
    if h < 48 or w < 64:
        return
    y0, y1, x0, x1 = h - 9, h - 3, 4, w - 4
    row = np.linspace(lo, hi, x1 - x0)[None].repeat(y1 - y0, 0)
    cv2.rectangle(img, (x0 - 1, y0 - 1), (x1, y1), (0, 0, 0), 1)
    img[y0:y1, x0:x1] = depth_bgr(row, lo, hi)
    put_label(img, f"{lo:g}", (x0, y0 - 3), 0.33)
    label = f"{hi:g} m"
    put_label(img, label, (x1 - text_width(label, 0.33), y0 - 3), 0.33)


def write_png(img_bgr: np.ndarray, out: str | Path) -> Path:
    ok, buf = cv2.imencode(".png", np.ascontiguousarray(img_bgr))
    if not ok:
        raise RuntimeError(f"cannot encode PNG for {out}")
    atomic_write_bytes(out, buf.tobytes())
    return Path(out)


class VideoCodecWarning(UserWarning):
    """The H.264 encoder (PyAV) is missing: the video was written as MPEG-4 Part 2 (mp4v) instead."""


def _h264_codec() -> str | None:
    """The name of a usable H.264 encoder in PyAV, or None (PyAV not installed, or built without one)."""
    try:
        import av  # noqa: PLC0415 - optional at import: the fallback below must stay reachable
    except ImportError:
        return None
    for name in ("libx264", "h264"):
        try:
            av.codec.Codec(name, "w")
            return name
        except Exception:  # noqa: BLE001 - PyAV raises its own error types for an unknown encoder
            continue
    return None


def _even(frame: np.ndarray) -> np.ndarray:
    return np.ascontiguousarray(frame[: frame.shape[0] // 2 * 2, : frame.shape[1] // 2 * 2])  # yuv420p: even sizes


def _write_h264(frames: Iterator[np.ndarray], first: np.ndarray, tmp: str, fps: int, codec: str) -> None:
    import av  # noqa: PLC0415

    h, w = first.shape[:2]
    # faststart puts the index first, so browsers start playing before the whole file is loaded
    with av.open(tmp, mode="w", format="mp4", container_options={"movflags": "+faststart"}) as container:
        stream = container.add_stream(codec, rate=fps)
        stream.width, stream.height, stream.pix_fmt = w, h, "yuv420p"
        stream.options = {"crf": "18"}  # near-lossless: labels and token cells stay sharp
        for frame in itertools.chain([first], frames):
            frame = _even(frame)
            if frame.shape[:2] != (h, w):
                raise ValueError(f"video frames differ in size: {frame.shape[:2]} after {(h, w)}")
            for packet in stream.encode(av.VideoFrame.from_ndarray(frame, format="bgr24")):
                container.mux(packet)
        for packet in stream.encode():
            container.mux(packet)


def _write_mp4v(frames: Iterator[np.ndarray], first: np.ndarray, tmp: str, fps: int, out: Path) -> None:
    h, w = first.shape[:2]
    writer = cv2.VideoWriter(tmp, cv2.VideoWriter_fourcc(*"mp4v"), fps, (w, h))
    try:
        if not writer.isOpened():
            raise RuntimeError(f"cannot write {out}: neither PyAV's H.264 encoder (`pip install av`) nor OpenCV's "
                               "mp4v encoder is available")
        for frame in itertools.chain([first], frames):
            writer.write(_even(frame))
    finally:
        writer.release()


def write_mp4(frames_bgr: Iterable[np.ndarray], out: str | Path, fps: int = 20) -> Path:
    """Stream BGR frames (all of one size) into an H.264 MP4 (yuv420p, plays in browsers and editors) that appears only
    when complete. Without PyAV's H.264 encoder it writes MPEG-4 Part 2 (OpenCV's mp4v) and warns
    (:class:`VideoCodecWarning`) saying how to get H.264."""
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    frames = iter(frames_bgr)
    first = next(frames, None)
    if first is None:
        raise ValueError(f"no frames to write to {out}")
    first = _even(first)
    fd, tmp = make_temp_file(out.parent, prefix=f".{out.stem}.", suffix=".tmp.mp4")
    os.close(fd)
    try:
        codec = _h264_codec()
        if codec is not None:
            _write_h264(frames, first, tmp, fps, codec)
        else:
            warnings.warn(f"{out}: no H.264 encoder (PyAV is missing or built without one; `pip install av`): wrote "
                          "MPEG-4 Part 2 (mp4v), which browsers may not play", VideoCodecWarning, stacklevel=2)
            _write_mp4v(frames, first, tmp, fps, out)
        os.replace(tmp, out)
    finally:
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
