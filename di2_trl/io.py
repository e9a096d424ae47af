"""Atomic file writes (temp file in the same directory, fsync, rename) and hashing helpers."""

from __future__ import annotations

import contextlib
import errno
import hashlib
import json
import os
import shutil
import tempfile
from collections.abc import Iterator
from pathlib import Path
from typing import Any


def _umask() -> int:
    # Linux shows the umask in /proc without changing it; elsewhere os.umask can only be read by setting it (a
    # thread creating a file in between would get 022 for that instant), so /proc first
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("Umask:"):
                return int(line.split()[1], 8)
    except (OSError, ValueError, IndexError):
        pass
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


def _chmod_like_open(fd_or_path: int | str | Path, directory: bool = False) -> None:
    """Give a mkstemp/mkdtemp result (0600/0700) the mode a plain ``open``/``mkdir`` would: 0666/0777 less the umask,
    so collaborators and cluster workers read what the umask lets them."""
    mode = (0o777 if directory else 0o666) & ~_umask()
    if isinstance(fd_or_path, int):
        os.fchmod(fd_or_path, mode)
    else:
        os.chmod(fd_or_path, mode)


def make_temp_file(directory: Path, prefix: str, suffix: str) -> tuple[int, str]:
    """``tempfile.mkstemp`` in ``directory`` with the umask's mode instead of 0600."""
    fd, tmp = tempfile.mkstemp(prefix=prefix, suffix=suffix, dir=directory)
    try:
        _chmod_like_open(fd)
    except BaseException:
        os.close(fd)
        os.unlink(tmp)
        raise
    return fd, tmp


def full_disk_error(err: OSError, path: str | Path, nbytes: int | None = None) -> OSError:
    """``err`` itself, or for a full disk (ENOSPC, EDQUOT) an ``OSError`` of the same errno naming ``path``
    (the system's own message names no file)."""
    if err.errno not in (errno.ENOSPC, errno.EDQUOT) or str(path) in str(err):
        return err
    size = f" ({nbytes / 2**20:.2f} MiB)" if nbytes is not None else ""
    try:
        free = f"; {shutil.disk_usage(Path(path).parent).free / 2**20:.1f} MiB free there"
    except OSError:
        free = ""
    what = "no space left on device" if err.errno == errno.ENOSPC else "disk quota exceeded"
    return OSError(err.errno, f"{what} while writing {path}{size}{free}; free some space and rerun the command")


def atomic_write_bytes(path: str | Path, data: bytes) -> None:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    try:
        fd, tmp = make_temp_file(path.parent, prefix=f".{path.name}.", suffix=".tmp")
    except OSError as err:
        raise full_disk_error(err, path, len(data)) from err
    try:
        with os.fdopen(fd, "wb") as fh:
            fh.write(data)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException as err:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        if isinstance(err, OSError):
            raise full_disk_error(err, path, len(data)) from err
        raise


def atomic_write_text(path: str | Path, text: str) -> None:
    atomic_write_bytes(path, text.encode("utf-8"))


def atomic_write_json(path: str | Path, obj: Any) -> None:
    """Strict JSON: NaN and infinity are refused (other readers reject the file they would make)."""
    try:
        text = json.dumps(obj, indent=2, sort_keys=False, allow_nan=False)
    except ValueError as err:
        raise ValueError(f"{path}: refusing to write a non-finite number into JSON ({err})") from err
    atomic_write_text(path, text + "\n")


def _no_constants(name: str) -> Any:
    raise ValueError(f"{name} is not valid JSON")


def read_json(path: str | Path, what: str = "file") -> Any:
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{what} not found: {path}")
    try:
        return json.loads(path.read_text(), parse_constant=_no_constants)
    except (json.JSONDecodeError, UnicodeDecodeError, ValueError) as err:
        raise ValueError(f"{path}: {what} is not valid JSON ({err})") from err


@contextlib.contextmanager
def atomic_dir(path: str | Path) -> Iterator[Path]:
    """Build a directory under a temporary name and rename it into place only on success (mode: 0777 less the
    umask, like ``mkdir``)."""
    path = Path(path)
    if path.exists():
        raise FileExistsError(f"refusing to overwrite existing directory: {path}")
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent))
    try:
        _chmod_like_open(tmp, directory=True)
        yield tmp
        os.replace(tmp, path)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise


def sha256_file(path: str | Path, chunk: int = 1 << 20) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        while block := fh.read(chunk):
            h.update(block)
    return h.hexdigest()


def sha256_bytes(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()
