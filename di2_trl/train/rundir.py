"""Who may write a training run directory: one process at a time (a lock the OS drops on kill -9), and
an existing run is continued (``resume``) or replaced (``overwrite``) only when asked, never silently
mixed with a new one."""

from __future__ import annotations

import contextlib
import shutil
from collections.abc import Iterator
from pathlib import Path

from di2_trl.resources import exclusive_dir, remove_stale_temporaries

# what a run writes into its directory (combined_data/, a derived dataset, is kept on --overwrite)
RUN_ENTRIES = ("run.yaml", "checkpoints", "logs", "model", "summary.json")


@contextlib.contextmanager
def own_run_dir(out: str | Path, *, resume: bool, overwrite: bool, is_main: bool = True) -> Iterator[None]:
    """Hold ``out`` for the block. A directory that already holds a run needs ``resume`` (continue it)
    or ``overwrite`` (delete it first); temporaries left by a killed run are removed."""
    if resume and overwrite:
        raise ValueError("--resume and --overwrite exclude each other: continue the run, or replace it")
    if not is_main:  # rank 0 owns the directory for all ranks
        yield
        return
    out = Path(out)
    with exclusive_dir(out, "`di2 train`"):
        existing = [n for n in RUN_ENTRIES if (out / n).exists()]
        if existing and not (resume or overwrite):
            raise FileExistsError(f"{out}: holds a training run ({', '.join(existing)}); pass --resume to continue "
                                  "it, --overwrite to replace it, or choose another out_dir")
        if overwrite:
            for name in existing:
                p = out / name
                shutil.rmtree(p) if p.is_dir() else p.unlink()
        remove_stale_temporaries(out)
        remove_stale_temporaries(out / "checkpoints")
        yield
