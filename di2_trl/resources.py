"""Disk, memory and lock checks shared by every writer (collection, the feature cache, training, evaluation).

A memory-mapped file is created sparse: writing its pages on a full disk kills the process with
SIGBUS, without a message. Every memmap the project writes is therefore allocated first
(``posix_fallocate``), which turns a full disk into an ``OSError`` (ENOSPC) naming the file.
"""

from __future__ import annotations

import contextlib
import errno
import fcntl
import os
import shutil
from collections.abc import Iterator
from pathlib import Path

from tensordict import TensorDict, TensorDictBase

MiB = float(1 << 20)


class InsufficientResources(ValueError):
    """The plan needs more disk or memory than the machine has free; the message gives the numbers."""


def free_disk_bytes(path: str | Path) -> int:
    """Free bytes on the filesystem that holds ``path`` (or its nearest existing parent)."""
    p = Path(path).absolute()
    while not p.exists():
        p = p.parent
    return shutil.disk_usage(p).free


def available_memory_bytes() -> int:
    """MemAvailable of /proc/meminfo (what can be allocated without swapping)."""
    try:
        for line in Path("/proc/meminfo").read_text().splitlines():
            if line.startswith("MemAvailable:"):
                return int(line.split()[1]) * 1024
    except OSError:
        pass
    return os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")


def check_disk(path: str | Path, need: int, what: str) -> None:
    free = free_disk_bytes(path)
    if need > free:
        raise InsufficientResources(
            f"{what} needs about {need / MiB:.1f} MiB of disk at {path}, but only {free / MiB:.1f} MiB are free; "
            "free some space or write elsewhere"
        )


def check_memory(need: int, what: str, hint: str = "") -> None:
    avail = available_memory_bytes()
    if need > avail:
        raise InsufficientResources(
            f"{what} needs about {need / MiB:.0f} MiB of memory, but only {avail / MiB:.0f} MiB are available"
            + (f"; {hint}" if hint else "")
        )


def allocate_files(td: TensorDictBase, where: str | Path) -> None:
    """Reserve the blocks of every memory-mapped file of ``td`` (ENOSPC here, not SIGBUS later)."""
    for key in td.keys(include_nested=True, leaves_only=True):
        name = getattr(td.get(key), "filename", None)
        if not name:
            continue
        size = os.path.getsize(name)
        fd = os.open(name, os.O_RDWR)
        try:
            os.posix_fallocate(fd, 0, size)
        except OSError as err:
            if err.errno in (errno.ENOSPC, errno.EDQUOT):
                raise OSError(err.errno, f"no space left on device for {size / MiB:.1f} MiB while writing {where} "
                              f"({free_disk_bytes(name) / MiB:.1f} MiB free)", str(name)) from err
            if err.errno not in (errno.EOPNOTSUPP, errno.EINVAL):  # a filesystem without fallocate
                raise
        finally:
            os.close(fd)


def memmap_like_allocated(td: TensorDictBase, prefix: str | Path) -> TensorDict:
    """``td.memmap_like(prefix)`` with its files' blocks reserved."""
    try:
        out = td.memmap_like(prefix=prefix)
    except RuntimeError as err:  # tensordict reports a full disk as "unable to write to file <F>: ... (28)"
        text = str(err)
        if "No space left on device" not in text and "Disk quota exceeded" not in text:
            raise
        code = errno.ENOSPC if "No space left" in text else errno.EDQUOT
        raise OSError(code, f"no space left on device while writing {prefix} ({text}; "
                            f"{free_disk_bytes(prefix) / MiB:.1f} MiB free)") from err
    allocate_files(out, prefix)
    return out


def memmap_allocated(td: TensorDictBase, prefix: str | Path) -> TensorDict:
    """``td.memmap(prefix)``, but a full disk raises ``OSError`` instead of killing the process."""
    out = memmap_like_allocated(td, prefix)
    out.update_(td)
    return out


def remove_stale_temporaries(directory: str | Path) -> list[Path]:
    """Delete the ``.NAME.*.tmp`` files and directories that an interrupted atomic write left in
    ``directory``. Only call it while holding the directory's lock: a live writer's temporaries
    look the same."""
    d = Path(directory)
    if not d.is_dir():
        return []
    gone = []
    for p in d.glob(".*.tmp"):
        if p.is_dir() and not p.is_symlink():
            shutil.rmtree(p, ignore_errors=True)
        else:
            with contextlib.suppress(FileNotFoundError):
                p.unlink()
        gone.append(p)
    return gone


@contextlib.contextmanager
def exclusive_dir(directory: str | Path, what: str) -> Iterator[None]:
    """Hold ``directory/.lock`` for the block: one writer per directory. The OS drops the lock when
    the process dies (kill -9), so a crashed run never blocks the next one."""
    d = Path(directory)
    created = [p for p in (d, *d.absolute().parents) if not p.exists()]  # made here, deepest first
    d.mkdir(parents=True, exist_ok=True)
    lock = d / ".lock"
    new_lock = not lock.exists()
    with open(lock, "w") as fh:
        try:
            fcntl.flock(fh, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError as err:
            raise FileExistsError(f"{d}: another {what} is writing this directory") from err
        try:
            yield
        except BaseException:
            # a run refused before it wrote anything leaves nothing behind (not even its lock or directory)
            if new_lock and [p.name for p in d.iterdir()] == [lock.name]:
                lock.unlink()
                for p in created:
                    with contextlib.suppress(OSError):  # not empty: something else is there
                        p.rmdir()
            raise


BUSY_ENV = "DI2_BUSY_PROCESSES"  # heavy processes beside this one that the run cannot see (another job)


def available_cores() -> int:
    """The cores this process may run on (its CPU affinity: a container's or ``taskset``'s share, not the
    machine's count)."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except (AttributeError, OSError):  # no affinity on this platform
        return max(1, os.cpu_count() or 1)


def _env_int(name: str) -> int | None:
    text = os.environ.get(name, "").strip()
    if not text:
        return None
    try:
        value = int(text)
    except ValueError as err:
        raise ValueError(f"environment variable {name}={text!r} is not an integer") from err
    if value < 0:
        raise ValueError(f"environment variable {name}={value} must be >= 0")
    return value


def torch_threads(requested: int = 0, busy_processes: int = 0) -> int:
    """The torch thread count of a heavy process: ``requested`` when > 0 (an explicit value wins), else one
    thread per available core left after ``busy_processes`` other heavy processes of the same run (evaluation
    workers, a cache reader) and ``$DI2_BUSY_PROCESSES`` ones outside it, at least 1, and at most
    ``$OMP_NUM_THREADS`` where that is set (Ray sets it to a task's CPUs). Why: on a 2-core machine busy with
    another job, 2 torch threads ran 2.8-3.8x slower per step than 1 (docs/TRAINING.md)."""
    if requested < 0 or busy_processes < 0:
        raise ValueError(f"torch threads: requested ({requested}) and busy_processes ({busy_processes}) must be >= 0")
    if requested:
        return requested
    threads = available_cores() - busy_processes - (_env_int(BUSY_ENV) or 0)
    cap = _env_int("OMP_NUM_THREADS")
    if cap:
        threads = min(threads, cap)
    return max(1, threads)


def local_peers() -> int:
    """The other ranks of a ``torchrun`` job on this machine (``LOCAL_WORLD_SIZE`` - 1; 0 outside one)."""
    return max(0, (_env_int("LOCAL_WORLD_SIZE") or 1) - 1)


def set_torch_threads(requested: int = 0, busy_processes: int = 0) -> int:
    """``torch.set_num_threads`` by :func:`torch_threads`; returns the count set."""
    import torch

    threads = torch_threads(requested, busy_processes)
    if threads != torch.get_num_threads():
        torch.set_num_threads(threads)
    return threads


@contextlib.contextmanager
def torch_threads_for(requested: int = 0, busy_processes: int = 0) -> Iterator[int]:
    """:func:`set_torch_threads` for the block, the previous count restored after it."""
    import torch

    before = torch.get_num_threads()
    try:
        yield set_torch_threads(requested, busy_processes)
    finally:
        if torch.get_num_threads() != before:
            torch.set_num_threads(before)
