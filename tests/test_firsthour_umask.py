"""Every file and directory the project writes keeps the user's umask (0644/0755 under umask 022): collaborators on a
shared filesystem and the workers of a cluster can read them. Atomic writes go through mkstemp/mkdtemp (0600/0700)."""

from __future__ import annotations

import os
import stat
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest
import torch

from di2_trl.checkpoint import save_checkpoint
from di2_trl.data.combine import combine_datasets
from di2_trl.data.synthetic import make_synthetic_dataset
from di2_trl.evaluation.report import build_report
from di2_trl.evaluation.results import EvalResults
from di2_trl.evaluation.runner import EvalConfig, evaluate
from di2_trl.io import atomic_dir, atomic_write_text
from di2_trl.modules.config import tiny_config
from di2_trl.policies import build_policy


@pytest.fixture
def umask() -> Iterator[Callable[[int], int]]:
    old = os.umask(0o077)
    os.umask(old)

    def set_mask(mask: int) -> int:
        os.umask(mask)
        return mask

    try:
        yield set_mask
    finally:
        os.umask(old)


def _modes(root: Path) -> dict[str, int]:
    """Mode bits of ``root`` and of every file and directory under it (no links are written)."""
    out = {".": stat.S_IMODE(root.stat().st_mode)}
    for p in root.rglob("*"):
        out[str(p.relative_to(root))] = stat.S_IMODE(p.stat().st_mode)
    return out


def _assert_umask(root: Path, mask: int) -> None:
    modes = _modes(root)
    assert len(modes) > 1, f"nothing written under {root}"
    want_file, want_dir = 0o666 & ~mask, 0o777 & ~mask
    bad = {name: oct(m) for name, m in modes.items()
           if m != (want_dir if (root / name).is_dir() else want_file)}
    assert not bad, f"under {root}: expected {oct(want_file)} files / {oct(want_dir)} dirs, got {bad}"


@pytest.mark.parametrize("mask", [0o022, 0o027])
def test_atomic_writes_follow_the_umask(tmp_path, umask, mask):
    umask(mask)
    atomic_write_text(tmp_path / "a" / "f.txt", "x")
    with atomic_dir(tmp_path / "a" / "d") as d:
        (d / "inner.bin").write_bytes(b"1")
    _assert_umask(tmp_path / "a", mask)


def test_a_dataset_raw_and_zstd_is_readable_by_others(tmp_path, umask):
    mask = umask(0o022)
    raw = make_synthetic_dataset(tmp_path / "raw", episodes_per_task=1, tasks=1, lengths=(5,))
    _assert_umask(raw, mask)
    combine_datasets([raw], tmp_path / "zstd", layout="zstd")
    _assert_umask(tmp_path / "zstd", mask)


def test_a_checkpoint_an_evaluation_and_a_report_are_readable_by_others(tmp_path, umask):
    mask = umask(0o022)
    torch.manual_seed(0)
    env = {"height": 32, "width": 32}
    ck = save_checkpoint(tmp_path / "ck", build_policy("rgb", tiny_config()), extra={"env": env})
    _assert_umask(ck, mask)
    # a video too: it is written through its own temporary file
    evaluate(ck, ["spatial/bowl_behind_plate"], tmp_path / "eval", EvalConfig(trials=1, max_steps=2, video=1,
                                                                               progress=False))
    assert list((tmp_path / "eval").rglob("*.mp4"))
    _assert_umask(tmp_path / "eval", mask)
    build_report([EvalResults.load(tmp_path / "eval")], tmp_path / "report" / "report.md")
    assert list((tmp_path / "report").glob("*.png"))
    _assert_umask(tmp_path / "report", mask)
