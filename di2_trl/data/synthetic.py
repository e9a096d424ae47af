"""Synthetic TED episodes with the env's schema, for tests and benchmarks of the data layer
(no simulator needed). Images carry the episode/step numbers so that tests can check indexing."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import torch
from tensordict import TensorDict

from di2_trl import keys
from di2_trl.data.storage import episode_to_steps, write_dataset


def synthetic_rollout(length: int, *, size: int = 16, cams: Sequence[str] = keys.CAMERAS, seed: int = 0) -> TensorDict:
    """An env-like rollout ``[L]`` (root = t, next = t+1) with float depth in metres."""
    g = torch.Generator().manual_seed(seed)

    def obs(t0: int) -> dict[str, Any]:
        steps = torch.arange(t0, t0 + length)
        out: dict[str, Any] = {"rgb": {}, "depth": {}}
        for ci, cam in enumerate(cams):
            rgb = torch.randint(0, 256, (length, 3, size, size), generator=g, dtype=torch.uint8)
            rgb[:, 0, 0, 0] = (steps % 256).to(torch.uint8)  # pixel (0,0) of red = step number
            rgb[:, 1, 0, 0] = seed % 256
            out["rgb"][cam] = rgb
            depth = 0.3 + 1.5 * torch.rand(length, 1, size, size, generator=g) + 0.1 * ci
            depth[:, 0, 0, 0] = 0.001 * (steps + 1)
            out["depth"][cam] = depth
        out[keys.PROPRIO] = torch.randn(length, 15, generator=g)
        return out

    done = torch.zeros(length, 1, dtype=torch.bool)
    done[-1] = True
    nxt = TensorDict(
        {
            **obs(1),
            keys.REWARD: done.float(),
            keys.DONE: done,
            keys.TERMINATED: done.clone(),
            keys.TRUNCATED: torch.zeros_like(done),
            keys.SUCCESS: done.clone(),
            keys.DIVERGED: torch.zeros_like(done),
        },
        [length],
    )
    return TensorDict(
        {
            **obs(0),
            keys.ACTION: torch.rand(length, keys.ACTION_DIM, generator=g) * 2 - 1,
            keys.STEP: torch.arange(length).unsqueeze(-1),
            keys.INIT_SEED: torch.full((length,), seed, dtype=torch.int64),
            "next": nxt,
        },
        [length],
    )


def synthetic_cameras(size: int, cams: Sequence[str] = keys.CAMERAS) -> dict[str, Any]:
    f = size / 2 / 0.7
    return {
        cam: {
            "intrinsics": [[f, 0.0, size / 2], [0.0, f, size / 2], [0.0, 0.0, 1.0]],
            "extrinsics": torch.eye(4).tolist(),
            "near": 0.01,
            "far": 5.0,
            "height": size,
            "width": size,
            "depth_units": "m",
        }
        for cam in cams
    }


def make_synthetic_dataset(
    root: str | Path,
    *,
    episodes_per_task: int = 3,
    tasks: int = 2,
    lengths: Sequence[int] = (20, 9, 31),
    size: int = 16,
    cams: Sequence[str] = keys.CAMERAS,
) -> Path:
    root = Path(root)
    eps = []
    for t in range(tasks):
        for k in range(episodes_per_task):
            seed = 1000 * t + k
            ro = synthetic_rollout(lengths[(t + k) % len(lengths)], size=size, cams=cams, seed=seed)
            steps, final = episode_to_steps(ro, cams, task_index=t)
            eps.append((steps, final, {"task_index": t, "attempt": k, "init_seed": seed, "success": True}))
    table = [
        {"index": t, "name": f"synthetic/task{t}", "instruction": f"do thing {t}", "discarded": 0} for t in range(tasks)
    ]
    extra = {"seed": 0, "suite": "synthetic"}
    write_dataset(root, eps, tasks=table, cameras=synthetic_cameras(size, cams), extra=extra)
    return root
