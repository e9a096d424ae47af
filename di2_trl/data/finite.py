"""Non-finite values named at their source: a NaN or infinity in a dataset's actions, proprioception,
depth or any other floating-point column is refused with the file, the key, the episode and the step,
before it reaches a loss (where it only says "non-finite loss at step 0")."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import torch
from tensordict import TensorDictBase

from di2_trl.data import manifest as mf


def nonfinite_rows(t: torch.Tensor, rows: int = 65536) -> list[int]:
    """The rows (first dim) of ``t`` holding a NaN or an infinity, read ``rows`` at a time (a memory map)."""
    if not t.is_floating_point() or t.ndim == 0:
        return []
    bad: list[int] = []
    for start in range(0, t.shape[0], rows):
        part = t[start:start + rows]
        ok = torch.isfinite(part.reshape(part.shape[0], -1)).all(1)
        bad += (start + (~ok).nonzero().flatten()).tolist()
    return bad


def where(rows: list[int], starts: torch.Tensor, per_episode: bool = False) -> str:
    """``"episode 3 step 17"`` for the first row, then how many more and in which episodes."""
    if per_episode:
        eps, steps = rows, None
    else:
        eps = [int(torch.searchsorted(starts, r, right=True)) - 1 for r in rows]
        steps = [r - int(starts[e]) for r, e in zip(rows, eps, strict=True)]
    first = f"episode {eps[0]}" + (f" step {steps[0]}" if steps is not None else " (final observation)")
    if len(rows) == 1:
        return first
    others = sorted(set(eps))
    return f"{first}, {len(rows)} rows in all (episodes {others[:10]}{' ...' if len(others) > 10 else ''})"


def check_finite(root: Path, tds: dict[str, TensorDictBase], arrays: dict[str, dict[str, Any]],
                 starts: torch.Tensor) -> None:
    """Refuse a NaN/inf in any floating-point column of ``tds`` (``{"data": [N steps], "final": [E]}``,
    as stored under ``root``), naming the array file, the key, the episode and the step."""
    problems = []
    for sub, td in tds.items():
        for key in td.keys(include_nested=True, leaves_only=True):
            bad = nonfinite_rows(td.get(key))
            if bad:
                name = mf.key_name(key)
                entry = arrays.get(f"{sub}:{name}", {})
                path = root / entry["file"] if "file" in entry else root / sub
                problems.append(f"{path}: key '{name}' holds NaN/inf at {where(bad, starts, sub == mf.FINAL_DIR)}")
    if problems:
        raise mf.DatasetError("; ".join(problems) + " (non-finite values cannot be trained on: recollect the "
                              "dataset or drop those episodes)")
