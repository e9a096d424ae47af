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
VERIFIED = "verified.json"  # the last full verification and what it saw (see storage.open_dataset)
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
    validate_manifest(man, path)
    return man


def _need(ok: bool, path: Path, field: str, value: Any, want: str) -> None:
    if not ok:
        raise DatasetError(f"{path}: field '{field}' is {value!r}; expected {want}")


def _is_int(v: Any, low: int = 0) -> bool:
    return isinstance(v, int) and not isinstance(v, bool) and v >= low


def validate_manifest(man: dict[str, Any], path: Path) -> None:
    """Types, ranges and consistency of every field a reader relies on: the array table, the task
    table and the episode table (contiguous offsets from 0, lengths >= 1, task indices in range)."""
    arrays, tasks, episodes, cameras = man["arrays"], man["tasks"], man["episodes"], man["cameras"]
    _need(isinstance(arrays, dict) and len(arrays) > 0, path, "arrays", arrays, "a non-empty mapping")
    for name, e in arrays.items():
        f = f"arrays.{name}"
        _need(isinstance(e, dict), path, f, e, "a mapping")
        _need(isinstance(e.get("file"), str) and e["file"] and not Path(e["file"]).is_absolute()
              and ".." not in Path(e["file"]).parts, path, f"{f}.file", e.get("file"),
              "a relative path inside the dataset")
        _need(isinstance(e.get("dtype"), str), path, f"{f}.dtype", e.get("dtype"), "a dtype name")
        _need(isinstance(e.get("shape"), list) and all(_is_int(d) for d in e["shape"]) and len(e["shape"]) >= 1,
              path, f"{f}.shape", e.get("shape"), "a list of non-negative integers")
        _need(_is_int(e.get("bytes")), path, f"{f}.bytes", e.get("bytes"), "a non-negative integer")
        if "sha256" in e:
            _need(isinstance(e["sha256"], str) and len(e["sha256"]) == 64, path, f"{f}.sha256", e["sha256"],
                  "a sha256 hex digest")
    _need(isinstance(cameras, dict) and len(cameras) > 0 and all(isinstance(c, str) for c in cameras), path,
          "cameras", cameras, "a non-empty mapping of camera names")
    _need(isinstance(tasks, list) and len(tasks) > 0, path, "tasks", tasks, "a non-empty list")
    for i, t in enumerate(tasks):
        _need(isinstance(t, dict), path, f"tasks[{i}]", t, "a mapping")
        _need(t.get("index") == i and _is_int(t.get("index")), path, f"tasks[{i}].index", t.get("index"), str(i))
        for k in ("name", "instruction"):
            _need(isinstance(t.get(k), str) and t[k] != "", path, f"tasks[{i}].{k}", t.get(k), "a non-empty string")
    _need(_is_int(man["num_steps"]), path, "num_steps", man["num_steps"], "a non-negative integer")
    _need(isinstance(episodes, list) and len(episodes) > 0, path, "episodes", episodes, "a non-empty list")
    start = 0
    for i, e in enumerate(episodes):
        f = f"episodes[{i}]"
        _need(isinstance(e, dict), path, f, e, "a mapping")
        _need(_is_int(e.get("start")) and e["start"] == start, path, f"{f}.start", e.get("start"),
              f"{start} (episodes are stored back to back from step 0)")
        _need(_is_int(e.get("length"), 1), path, f"{f}.length", e.get("length"), "an integer >= 1")
        _need(_is_int(e.get("task_index")) and e["task_index"] < len(tasks), path, f"{f}.task_index",
              e.get("task_index"), f"an integer in [0, {len(tasks)})")
        if "success" in e:
            _need(isinstance(e["success"], bool), path, f"{f}.success", e["success"], "true or false")
        start += e["length"]
    _need(start == man["num_steps"], path, "num_steps", man["num_steps"], f"{start} (the sum of the episode lengths)")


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
