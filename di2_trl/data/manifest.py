"""The dataset manifest: what a dataset directory holds, written last so that its presence marks a
complete dataset. Checksums and sizes of every stored array let a reader reject truncated, corrupted
or mismatched files with an error naming the file."""

from __future__ import annotations

import importlib.metadata
import platform
from pathlib import Path
from typing import Any

from di2_trl.io import read_json, sha256_file

FORMAT = "di2-trl-dataset"
FORMAT_VERSION = 1
MANIFEST = "manifest.json"
DATA_DIR = "data"  # the TED memmap TensorDict, one row per step
FINAL_DIR = "final"  # the observation after the last step of each episode, one row per episode
CONFIG = "config.yaml"
IMAGE_ORIENTATION = "row 0 is the top of the image; channels first [C, H, W]; RGB order"

_PACKAGES = ("torch", "torchrl", "tensordict", "mujoco", "dm-control", "numpy", "di2-trl")


class DatasetError(ValueError):
    """A dataset on disk is incomplete, corrupted or incompatible; the message names the file."""


def package_versions() -> dict[str, str]:
    out = {"python": platform.python_version()}
    for name in _PACKAGES:
        try:
            out[name] = importlib.metadata.version(name)
        except importlib.metadata.PackageNotFoundError:
            out[name] = "not installed"
    return out


def key_name(key: str | tuple[str, ...]) -> str:
    return key if isinstance(key, str) else ".".join(key)


def array_entries(root: Path, sub: str, td: Any, *, checksums: bool = True) -> dict[str, dict[str, Any]]:
    """Describe every memmap file of ``td`` (saved under ``root/sub``): file, dtype, shape, bytes, sha256."""
    out: dict[str, dict[str, Any]] = {}
    for key in td.keys(include_nested=True, leaves_only=True):
        tup = (key,) if isinstance(key, str) else tuple(key)
        rel = Path(sub, *tup[:-1], f"{tup[-1]}.memmap")
        path = root / rel
        t = td.get(key)
        entry = {
            "file": rel.as_posix(),
            "dtype": str(t.dtype).removeprefix("torch."),
            "shape": list(t.shape),
            "bytes": path.stat().st_size,
        }
        if checksums:
            entry["sha256"] = sha256_file(path)
        out[f"{sub}:{key_name(tup)}"] = entry
    return out


def read_manifest(root: Path) -> dict[str, Any]:
    path = root / MANIFEST
    if not path.is_file():
        if (root / "collect.json").is_file() or (root / "chunks").is_dir():
            raise DatasetError(
                f"{root}: incomplete dataset ({MANIFEST} missing: collection was interrupted or is running); "
                "rerun the same `di2 collect` command to resume"
            )
        raise DatasetError(f"{root}: not a di2 dataset ({MANIFEST} not found)")
    try:
        man = read_json(path, "dataset manifest")
    except ValueError as err:
        raise DatasetError(str(err)) from err
    if not isinstance(man, dict) or man.get("format") != FORMAT:
        raise DatasetError(f"{path}: not a di2 dataset manifest (format {man.get('format')!r}, want {FORMAT!r})")
    version = man.get("format_version")
    if version != FORMAT_VERSION:
        raise DatasetError(
            f"{path}: dataset format version {version!r} is incompatible with this di2-trl "
            f"(reads version {FORMAT_VERSION}); written by di2-trl {man.get('packages', {}).get('di2-trl', '?')}"
        )
    for field in ("arrays", "episodes", "tasks", "num_steps", "cameras"):
        if field not in man:
            raise DatasetError(f"{path}: manifest lacks the field '{field}'")
    return man


def check_arrays(root: Path, arrays: dict[str, dict[str, Any]], *, checksums: bool) -> None:
    """Existence and size of every array file (catches truncation); optionally its sha256 (corruption)."""
    for name, entry in arrays.items():
        path = root / entry["file"]
        if not path.is_file():
            raise DatasetError(f"{path}: array file for key '{name}' is missing")
        size = path.stat().st_size
        if size != entry["bytes"]:
            raise DatasetError(
                f"{path}: key '{name}' is {size} bytes, the manifest says {entry['bytes']} (truncated or corrupted)"
            )
        if checksums and "sha256" in entry and sha256_file(path) != entry["sha256"]:
            raise DatasetError(f"{path}: key '{name}' fails its sha256 checksum (corrupted)")
