"""The depth controls' data (issue 31): the same windows as DI²'s, whose depth carries no information about them.

- ``shuffled``: each row reads the depth of the same time step of *another episode of the same task* (a fixed,
  seeded derangement of the task's episodes; the time index clamped to that episode's last step), so the
  depth statistics, the extra tokens, the codebook and the schedule stay and the pairing with the actions goes.
- ``mean``: each row reads one constant depth input, the mean over the training split's rows of the frozen
  ViT's depth features (the feature cache). The mean of the *features* rather than the mean depth *image*: the
  depth modules read the frozen ViT's features, and the ViT of a blurred mean image is neither the mean feature
  nor an input the ViT has seen; the mean feature is the one constant that is the first moment of what DI² reads.

Both act on the rows the window buffer gathers (:func:`di2_trl.data.windows.make_window_buffer`'s
``depth_rows`` / ``depth_values``); the model code is DI²'s unchanged.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any, Literal

import torch
from tensordict import TensorDictBase

from di2_trl import keys

DepthControl = Literal["shuffled", "mean"]
CONTROLS: tuple[str, ...] = ("shuffled", "mean")


def depth_keys(cameras: Sequence[str]) -> list[Any]:
    """Every key whose value is (made from) a camera's real depth: the image, the ViT-ready image, its features."""
    return [k for cam in cameras for k in (keys.depth(cam), keys.depth_in(cam), keys.vit_depth(cam))]


def check_has_depth(ds: Any, control: str) -> None:
    """Refuse a dataset that stores no depth image for some camera: a depth control needs real depth to hide."""
    stored = set(ds.data.keys(True, True)) | set(ds.frames.keys if ds.frames is not None else ())
    missing = [cam for cam in ds.cameras if keys.depth(cam) not in stored]
    if missing:
        raise ValueError(f"depth control '{control}': dataset {ds.root} has no depth for camera(s) {missing}; "
                         "the controls replace real depth and need a dataset collected with it")


def partner_episodes(tasks: torch.Tensor, seed: int = 0, *, where: str = "dataset") -> torch.Tensor:
    """``[E]``: for each episode, another episode of the same task (a derangement within each task: one cycle
    through the task's episodes in a seeded random order, so no episode is its own partner). A task with a
    single episode has no other one: an error naming it."""
    tasks = torch.as_tensor(tasks).reshape(-1)
    gen = torch.Generator().manual_seed(seed)
    partner = torch.empty_like(tasks, dtype=torch.int64)
    for t in sorted(set(tasks.tolist())):
        eps = torch.nonzero(tasks == t).flatten()
        if len(eps) < 2:
            raise ValueError(f"depth control 'shuffled': task {t} of {where} has {len(eps)} episode(s); another "
                             "episode of the same task is needed to take its depth from")
        order = eps[torch.randperm(len(eps), generator=gen)]
        partner[order] = torch.roll(order, -1)  # order[i] reads order[i + 1]: one cycle, no fixed point
    return partner


def partner_rows(starts: torch.Tensor, lengths: torch.Tensor, partner: torch.Tensor) -> torch.Tensor:
    """``[N]``: the row whose depth each row reads: step ``t`` of episode ``e`` → step ``min(t, L_p − 1)`` of
    its partner ``p``."""
    starts, lengths = torch.as_tensor(starts).long(), torch.as_tensor(lengths).long()
    n = int(starts[-1] + lengths[-1]) if len(starts) else 0
    rows = torch.empty(n, dtype=torch.int64)
    for e, (s0, length) in enumerate(zip(starts.tolist(), lengths.tolist(), strict=True)):
        p = int(partner[e])
        t = torch.arange(length, dtype=torch.int64).clamp_max(int(lengths[p]) - 1)
        rows[s0: s0 + length] = int(starts[p]) + t
    return rows


def shuffled_rows(ds: Any, seed: int = 0) -> torch.Tensor:
    """The ``shuffled`` control's ``[N]`` row map of dataset ``ds`` (:func:`partner_rows`)."""
    check_has_depth(ds, "shuffled")
    starts, lengths = ds.episode_bounds()
    return partner_rows(starts, lengths, partner_episodes(ds.episode_tasks(), seed, where=f"dataset {ds.root}"))


def mean_depth_values(ds: Any, features: TensorDictBase | None, train_episodes: Sequence[int],
                      chunk: int = 4096) -> dict[Any, torch.Tensor]:
    """The ``mean`` control's constant: ``{key: mean over the training rows}`` of every depth feature in the
    cache (float32, computed once, in chunks of rows so a memory-mapped cache is never read whole)."""
    check_has_depth(ds, "mean")
    if features is None:
        raise ValueError(f"depth control 'mean' is the mean of the frozen ViT's depth features: it needs the "
                         f"feature cache (use_cache=true) of dataset {ds.root}")
    present = set(features.keys(True, True))
    feats = [k for k in depth_keys(ds.cameras) if k in present]
    if not feats:
        raise ValueError(f"depth control 'mean': the feature cache of dataset {ds.root} holds no depth features "
                         "(a pre-training, RGB-only cache)")
    starts, lengths = ds.episode_bounds()
    rows = torch.cat([torch.arange(int(starts[e]), int(starts[e] + lengths[e])) for e in train_episodes])
    out = {}
    for k in feats:
        col = features.get(k)
        total = torch.zeros(col.shape[1:], dtype=torch.float64)
        for i in range(0, len(rows), chunk):
            total += torch.as_tensor(col[rows[i: i + chunk]]).double().sum(0)
        out[k] = (total / len(rows)).to(torch.float32)
    return out


__all__ = ["CONTROLS", "DepthControl", "check_has_depth", "depth_keys", "mean_depth_values", "partner_episodes",
           "partner_rows", "shuffled_rows"]
