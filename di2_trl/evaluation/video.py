"""Rollout videos: per camera RGB | depth (when the policy saw it) | the depth tokens it fused, shown as
an image through a PCA of the tokens (3 components → RGB, one cell per token), with the outcome marked. Depth is
coloured over the env's fixed clip range (a metre scale along the bottom of each depth cell); labels are outlined."""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import torch

from di2_trl import keys
from di2_trl.media import depth_bgr, depth_scale_strip, put_label, wrap_text, write_mp4

_TITLE_SCALE = 0.4


def tokens_pca_images(tokens: Sequence[torch.Tensor], size: int) -> list[np.ndarray]:
    """``tokens``: per camera ``[L, K, D]``. One PCA over the episode (all cameras) so colours are
    comparable across frames and cameras; returns per camera uint8 ``[L, size, size, 3]`` (BGR)."""
    flat = torch.cat([t.reshape(-1, t.shape[-1]).float() for t in tokens])
    # a policy gone numerically wrong (its episode fails on a non-finite action) must not stop the evaluation here
    flat = torch.nan_to_num(flat, nan=0.0, posinf=0.0, neginf=0.0)
    centred = flat - flat.mean(0)
    q = min(3, centred.shape[0], centred.shape[1])
    _, _, v = torch.linalg.svd(centred, full_matrices=False)
    proj = centred @ v[:q].T
    if q < 3:
        proj = torch.cat([proj, proj.new_zeros(proj.shape[0], 3 - q)], 1)
    lo, hi = proj.amin(0), proj.amax(0)
    proj = (proj - lo) / (hi - lo).clamp_min(1e-6)
    out, start = [], 0
    for t in tokens:
        n_frames, k = t.shape[0], t.shape[1]
        p = proj[start:start + n_frames * k].reshape(n_frames, k, 3)
        start += n_frames * k
        side = math.ceil(math.sqrt(k))
        grid = torch.zeros(n_frames, side * side, 3)
        grid[:, :k] = p
        img = (255 * grid.reshape(n_frames, side, side, 3)).to(torch.uint8).numpy()
        out.append(np.stack([cv2.resize(f, (size, size), interpolation=cv2.INTER_NEAREST) for f in img]))
    return out


def rollout_frames(traj: Any, episode: Any, *, cams: Sequence[str], token_keys: Sequence[Any] = (),
                   depth_range: tuple[float, float] = (0.01, 3.0), min_size: int = 160) -> list[np.ndarray]:
    n = traj.shape[0]
    h = traj.get(keys.rgb(cams[0])).shape[-2]
    scale = max(1, math.ceil(min_size / h))
    size = h * scale
    has_depth = keys.depth(cams[0]) in traj.keys(True)
    pcas = tokens_pca_images([traj.get(k) for k in token_keys], size) if token_keys else []
    # one colour = one distance in every frame and every video: the env's clip range, with its scale drawn in the cell
    lo, hi = depth_range
    colour = (60, 180, 60) if episode.success else (40, 40, 220)
    reason = getattr(episode, "failure", "")
    outcome = "  SUCCESS" if episode.success else "  FAIL" + (f" ({reason})" if reason else "")
    width = size * (1 + has_depth + bool(pcas))
    # the title wraps (22 px a line) rather than run off a narrow (RGB-only) frame; every frame gets as many lines
    # as the longest title, so that all frames of the video have one size
    titles = [wrap_text(f"{episode.task}  #{episode.init_index}  step {t + 1}/{n}" + (outcome if t == n - 1 else ""),
                        width - 14, _TITLE_SCALE) for t in range(n)]
    n_lines = max(len(x) for x in titles)
    frames = []
    for t in range(n):
        rows = []
        for ci, c in enumerate(cams):
            rgb = traj.get(keys.rgb(c))[t].permute(1, 2, 0).numpy()
            cells = [cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR)]
            if has_depth:
                cells.append(depth_bgr(traj.get(keys.depth(c))[t, 0].numpy(), lo, hi))
            cells = [cv2.resize(x, (size, size), interpolation=cv2.INTER_NEAREST) for x in cells]
            if has_depth:
                depth_scale_strip(cells[1], lo, hi)
            if pcas:
                cells.append(pcas[ci][t])
            row = np.concatenate(cells, axis=1)
            put_label(row, c, (4, 14))
            rows.append(row)
        body = np.concatenate(rows, axis=0)
        last = t == n - 1
        lines = titles[t]
        banner = np.full((22 * n_lines, body.shape[1], 3), 30, np.uint8)
        if last:
            banner[:] = colour
        for i, line in enumerate(lines):
            put_label(banner, line, (4, 15 + 22 * i), _TITLE_SCALE)
        frame = np.concatenate([banner, body], axis=0)
        if last:
            cv2.rectangle(frame, (0, 0), (frame.shape[1] - 1, frame.shape[0] - 1), colour, 3)
        frames.append(frame[: frame.shape[0] - frame.shape[0] % 2, : frame.shape[1] - frame.shape[1] % 2])
    return frames + [frames[-1]] * 10  # hold the outcome for half a second


def write_rollout_video(traj: Any, out: str | Path, episode: Any, *, cams: Sequence[str],
                        token_keys: Sequence[Any] = (), depth_range: tuple[float, float] = (0.01, 3.0)) -> Path:
    return write_mp4(rollout_frames(traj, episode, cams=cams, token_keys=token_keys, depth_range=depth_range), out)
