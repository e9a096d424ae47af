"""Shared pieces of the fault tests: a small tmpfs (a disk that fills up) where this machine allows mounts."""

from __future__ import annotations

import subprocess
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest


@pytest.fixture
def small_disk(tmp_path: Path) -> Iterator[Callable[[int], Path]]:
    """``small_disk(kib)`` mounts a tmpfs of that size (remounting it resizes it); skipped without mount rights."""
    mnt = tmp_path / "disk"
    mnt.mkdir()
    mounted = []

    def make(kib: int) -> Path:
        opts = f"size={kib}k" if not mounted else f"remount,size={kib}k"
        r = subprocess.run(["mount", "-t", "tmpfs", "-o", opts, "tmpfs", str(mnt)], capture_output=True, text=True)
        if r.returncode:
            pytest.skip(f"cannot mount a tmpfs here: {r.stderr.strip()}")
        mounted.append(True)
        return mnt

    yield make
    if mounted:
        subprocess.run(["umount", "-l", str(mnt)], capture_output=True)
