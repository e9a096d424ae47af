"""Where a command may write one output file (``--out FILE``): never over a file that it did not write, and
never into a dataset, a checkpoint, a feature cache or an evaluation directory (a report named
``manifest.json`` there would destroy the data it describes)."""

from __future__ import annotations

from collections.abc import Callable, Iterable
from pathlib import Path

# a file in a directory that says what the directory is (the first one found walking up from the output)
MARKERS: dict[str, str] = {
    "manifest.json": "a dataset",
    "collect.json": "a dataset being collected",
    "cache.json": "a feature cache",
    "checkpoint.json": "a checkpoint",
    "train_state.json": "a step checkpoint",
    "results.json": "an evaluation",
    "run.json": "an evaluation",
}


class OutputRefused(ValueError):
    """An output path that would overwrite someone else's file or write into a data directory."""


def owning_directory(path: str | Path) -> tuple[Path, str] | None:
    """The nearest directory at or above ``path``'s parent that is a dataset, checkpoint, cache or
    evaluation: ``(directory, what it is)``, or None."""
    start = Path(path).absolute().parent
    for d in (start, *start.parents):
        for marker, what in MARKERS.items():
            if (d / marker).is_file():
                return d, what
    return None


def check_output_file(path: str | Path, *, kind: str, is_own: Callable[[Path], bool], overwrite: bool,
                      beside: Iterable[str | Path] = (), flag: str = "--out") -> Path:
    """Refuse ``path`` (and the files written ``beside`` it) unless it is new, or it is ``kind`` written by
    this command earlier (``is_own``) and ``overwrite`` is set. Never inside a data directory."""
    path = Path(path)
    if path.is_dir():
        raise OutputRefused(f"{flag} {path}: is a directory; name the {kind} file to write")
    owner = owning_directory(path)
    if owner is not None:
        d, what = owner
        raise OutputRefused(f"{flag} {path}: refusing to write into {d}, which is {what}; "
                            f"write the {kind} outside it")
    if path.exists():
        if not is_own(path):
            raise OutputRefused(f"{flag} {path}: exists and is not a {kind}; refusing to overwrite it "
                                "(choose another path)")
        if not overwrite:
            raise OutputRefused(f"{flag} {path}: a {kind} exists there; pass --overwrite to replace it")
    for other in map(Path, beside):
        if other.exists() and not (path.exists() and is_own(path) and overwrite):
            raise OutputRefused(f"{flag} {path}: would overwrite {other}, which exists and was not written with "
                                f"this {kind}; choose another path")
    return path


def starts_with(prefix: bytes, offset: int = 0) -> Callable[[Path], bool]:
    """An ``is_own`` test: the file's bytes at ``offset`` are ``prefix`` (a heading, a format's magic)."""

    def test(path: Path) -> bool:
        try:
            with open(path, "rb") as fh:
                fh.seek(offset)
                return fh.read(len(prefix)) == prefix
        except OSError:
            return False

    return test
