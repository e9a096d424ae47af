"""Frozen-feature cache: a frozen encoder's outputs for every frame of a dataset, computed once and
stored beside it (memory-mapped, fp16) under ``DIR/cache/<key>/``. The key hashes the encoder's
class, keys, structure (repr), every parameter and buffer, and the input preprocessing, so a changed
encoder never reads a stale cache."""

from __future__ import annotations

import contextlib
import hashlib
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tqdm.auto import tqdm

from di2_trl.data import manifest as mf
from di2_trl.data.finite import check_finite, nonfinite_rows, where
from di2_trl.data.storage import Dataset
from di2_trl.data.transforms import DecodeFrames
from di2_trl.io import atomic_dir, atomic_write_json, read_json, sha256_file
from di2_trl.resources import (
    check_disk,
    exclusive_dir,
    memmap_like_allocated,
    remove_stale_temporaries,
    torch_threads_for,
)

CACHE_DIR = "cache"
CACHE_INFO = "cache.json"
VERIFIED = "verified.json"  # the last full verification of a cache and what it saw (like the dataset's)
CACHE_VERSION = 1
Preprocess = Callable[[TensorDictBase], TensorDictBase]


class FeatureCacheMissing(FileNotFoundError):
    """No cache for this encoder beside the dataset (or it was made for another encoder)."""


def encoder_key(encoder: TensorDictModuleBase, preprocess: Any = None) -> str:
    """sha256 over what determines the encoder's outputs: class, in/out keys, repr, weights, buffers."""
    h = hashlib.sha256()
    h.update(f"v{CACHE_VERSION}|{type(encoder).__module__}.{type(encoder).__qualname__}".encode())
    h.update(repr([list(map(str, encoder.in_keys)), list(map(str, stored_keys(encoder)))]).encode())
    h.update(repr(encoder).encode())
    h.update(repr(preprocess).encode())
    for name, t in sorted(encoder.state_dict().items()):
        t = t.detach().cpu().contiguous()
        h.update(f"{name}|{t.dtype}|{list(t.shape)}".encode())
        h.update(t.view(torch.uint8).numpy().tobytes() if t.numel() else b"")
    return h.hexdigest()


def stored_keys(encoder: TensorDictModuleBase) -> list[Any]:
    """The encoder's final outputs: its ``out_keys`` minus intermediates that a later step of a
    ``TensorDictSequential`` consumes (e.g. the normalised images fed to the ViT)."""
    consumed: set[Any] = set()
    subs = getattr(encoder, "module", None)
    if isinstance(subs, torch.nn.ModuleList):
        for m in subs:
            consumed |= set(getattr(m, "in_keys", ()))
    return [k for k in encoder.out_keys if k not in consumed]


def cache_dir(ds: Dataset, key: str) -> Path:
    return ds.root / CACHE_DIR / key[:16]


def dataset_id(ds: Dataset) -> str:
    return sha256_file(ds.root / mf.MANIFEST)


@torch.no_grad()
def build_feature_cache(
    ds: Dataset,
    encoder: TensorDictModuleBase,
    *,
    batch_size: int = 64,
    preprocess: Preprocess | None = None,
    device: str | torch.device = "cpu",
    dtype: torch.dtype = torch.float16,
    progress: bool = True,
    overlap: bool | None = None,
    num_threads: int = 0,
) -> Path:
    """Run ``encoder`` over every frame (``preprocess`` defaults to :class:`DecodeFrames`: RGB float
    [0, 1], depth metres) and store its ``out_keys`` as ``dtype``. Returns the cache directory;
    an existing valid cache for the same encoder is reused. ``overlap``: read the next batch in a thread
    while the encoder runs (default: on an accelerator only; on CPU the encoder keeps every core busy and
    a reader thread only contends with it, docs/BENCHMARKS.md). ``num_threads``: the build's torch threads
    (0: one per available core, less one for the reader thread, :func:`di2_trl.resources.torch_threads`); the
    caller's count is restored after the build."""
    preprocess = preprocess if preprocess is not None else DecodeFrames(ds.cameras)
    key = encoder_key(encoder, preprocess)
    path = cache_dir(ds, key)
    if (path / CACHE_INFO).is_file():
        load_feature_cache(ds, encoder, preprocess=preprocess)  # validates
        return path
    with exclusive_dir(ds.root / CACHE_DIR, "feature-cache build"):
        if (path / CACHE_INFO).is_file():  # built by a concurrent run while we waited
            load_feature_cache(ds, encoder, preprocess=preprocess)
            return path
        remove_stale_temporaries(ds.root / CACHE_DIR)
        overlap = torch.device(device).type != "cpu" if overlap is None else overlap
        with torch_threads_for(num_threads, busy_processes=1 if overlap else 0):
            return _build(ds, encoder, key, path, batch_size=batch_size, preprocess=preprocess, device=device,
                          dtype=dtype, progress=progress, overlap=overlap)


def _build(ds: Dataset, encoder: TensorDictModuleBase, key: str, path: Path, *, batch_size: int,
           preprocess: Preprocess, device: str | torch.device, dtype: torch.dtype, progress: bool,
           overlap: bool) -> Path:
    encoder = encoder.to(device).eval()
    n = ds.num_steps
    in_keys = list(encoder.in_keys)
    out_keys = stored_keys(encoder)
    if n == 0:
        raise mf.DatasetError(f"{ds.root}: the dataset has no frames to cache")
    starts = list(range(0, n, batch_size))
    ep_starts = ds.episode_bounds()[0]
    if not ds.fully_verified:  # its open checked every value already
        check_finite(ds.root, {mf.DATA_DIR: ds.data, mf.FINAL_DIR: ds.final}, ds.manifest["arrays"], ep_starts)

    def read(i: int) -> TensorDictBase:
        rows = ds.rows(slice(starts[i], min(starts[i] + batch_size, n)), in_keys)
        return rows if ds.frames is not None else rows.clone()  # decoded frames are copies already

    with atomic_dir(path) as tmp, ThreadPoolExecutor(1) as pool:
        out: TensorDict | None = None
        pending = pool.submit(read, 0) if overlap else None
        for i in tqdm(range(len(starts)), desc="feature cache", unit="batch", disable=not progress):
            start, end = starts[i], min(starts[i] + batch_size, n)
            frames = pending.result() if pending is not None else read(i)
            if overlap and i + 1 < len(starts):
                pending = pool.submit(read, i + 1)
            frames = preprocess(frames).to(device)
            res = encoder(frames).select(*out_keys)
            missing = [k for k in out_keys if k not in res.keys(True)]
            if missing:
                raise ValueError(f"encoder {type(encoder).__name__} did not write its out_keys {missing}")
            res = res.apply(lambda t: t.to("cpu", dtype) if t.is_floating_point() else t.cpu())
            for k in out_keys:
                bad = nonfinite_rows(res.get(k))
                if bad:
                    raise mf.DatasetError(
                        f"{ds.root}: encoder {type(encoder).__name__} gives NaN/inf for key "
                        f"'{mf.key_name(k)}' at {where([start + r for r in bad], ep_starts)} (as {dtype}: "
                        "beyond its range?); no feature cache was written")
            if out is None:
                row = res[0]
                need = sum(t.numel() * t.element_size() for t in row.values(True, True)) * n
                check_disk(tmp, need, f"the feature cache of {n} frames")
                out = memmap_like_allocated(row.expand(n), tmp / "features")
            out[start:end] = res
        del out
        feats = TensorDict.load_memmap(tmp / "features", allow_pickle=False)
        arrays = mf.array_entries(tmp, "features", feats)
        info = {
            "version": CACHE_VERSION,
            "key": key,
            "dataset": dataset_id(ds),
            "encoder": type(encoder).__qualname__,
            "encoder_repr": repr(encoder)[:2000],
            "preprocess": repr(preprocess),
            "in_keys": [list(k) if isinstance(k, tuple) else k for k in in_keys],
            "out_keys": [list(k) if isinstance(k, tuple) else k for k in out_keys],
            "dtype": str(dtype).removeprefix("torch."),
            "num_frames": n,
            "arrays": arrays,
        }
        atomic_write_json(tmp / CACHE_INFO, info)  # written last inside the temp dir: marks completion
    return path


def load_feature_cache(
    ds: Dataset, encoder: TensorDictModuleBase | str, *, preprocess: Any = None, verify: bool | str = "auto"
) -> TensorDict:
    """The cached features ``[N]`` for ``encoder`` (or a cache key). Raises
    :class:`FeatureCacheMissing` when there is none for this exact encoder.

    ``verify`` is the dataset's (:func:`di2_trl.data.storage.open_dataset`): ``"size"`` (``False``) checks
    that every array file has its recorded size, ``"full"`` (``True``) also its sha256 and that every value
    is finite; ``"auto"`` is full on the first use after a build, whenever the dataset was itself fully
    verified by this open, and whenever a file changed since the last full check (``verified.json``)."""
    if isinstance(encoder, str):
        key = encoder
    else:
        preprocess = preprocess if preprocess is not None else DecodeFrames(ds.cameras)
        key = encoder_key(encoder, preprocess)
    path = cache_dir(ds, key)
    info_path = path / CACHE_INFO
    if not info_path.is_file():
        have = sorted(p.name for p in (ds.root / CACHE_DIR).glob("*") if (p / CACHE_INFO).is_file())
        raise FeatureCacheMissing(
            f"{ds.root}: no feature cache for this encoder (key {key[:16]}; caches present: {have or 'none'}); "
            "build it with build_feature_cache / `di2 cache`"
        )
    info = read_json(info_path, "feature cache info")
    if info.get("version") != CACHE_VERSION or info.get("key") != key:
        raise mf.DatasetError(f"{info_path}: cache version/key mismatch (stale or foreign cache); "
                              f"{rebuild_hint(ds, path)}")
    if info.get("dataset") != dataset_id(ds):
        raise mf.DatasetError(f"{info_path}: cache was built for another dataset manifest; "
                              f"{rebuild_hint(ds, path)}")
    mode = ("full" if verify else "size") if isinstance(verify, bool) else verify
    if mode not in ("auto", "size", "full"):
        raise ValueError(f"verify must be 'auto', 'size' or 'full', got {verify!r}")
    arrays = info.get("arrays")
    if not isinstance(arrays, dict) or not arrays:
        raise mf.DatasetError(f"{info_path}: no 'arrays' table; {rebuild_hint(ds, path)}")
    stamp = _stamp(path, arrays)
    full = mode == "full" or (mode == "auto" and (ds.fully_verified or not _verified(path, stamp)))
    try:
        mf.check_arrays(path, arrays, checksums=full)
        try:
            feats = TensorDict.load_memmap(path / "features", allow_pickle=False)
        except Exception as err:
            raise mf.DatasetError(f"{path / 'features'}: cannot be loaded ({type(err).__name__}: {err})") from err
        if feats.shape[0] != ds.num_steps:
            raise mf.DatasetError(f"{path}: cache has {feats.shape[0]} frames, dataset has {ds.num_steps}")
        if full:
            check_finite(path, {"features": feats}, arrays, ds.episode_bounds()[0])
    except mf.DatasetError as err:
        raise mf.DatasetError(f"{err}; {rebuild_hint(ds, path)}") from err
    if full:
        with contextlib.suppress(OSError):  # a read-only cache is verified again next time
            atomic_write_json(path / VERIFIED, stamp)
    return feats


def rebuild_hint(ds: Dataset, path: Path) -> str:
    return (f"rebuild the feature cache: rm -r {path}, then rerun the training (it builds the cache on first use) "
            f"or `di2 cache {ds.root} --encoder ...`")


def _stamp(path: Path, arrays: dict[str, Any]) -> dict[str, Any]:
    """What a full verification vouches for: ``cache.json``'s bytes and each array file's size and mtime."""
    files = {}
    for e in arrays.values():
        with contextlib.suppress(OSError, KeyError, TypeError):
            st = (path / e["file"]).stat()
            files[e["file"]] = [st.st_size, st.st_mtime_ns]
    return {"info_sha256": sha256_file(path / CACHE_INFO), "files": files, "checks": ["sizes", "sha256", "finite"]}


def _verified(path: Path, stamp: dict[str, Any]) -> bool:
    try:
        return read_json(path / VERIFIED, "verification record") == stamp
    except (OSError, ValueError):
        return False


def verify_caches(ds: Dataset, verify: str = "full") -> list[Path]:
    """Check every feature cache beside ``ds`` (``di2 info --verify full``); returns their directories."""
    out = []
    for p in sorted((ds.root / CACHE_DIR).glob("*")):
        if (p / CACHE_INFO).is_file():
            key = read_json(p / CACHE_INFO, "feature cache info").get("key")
            if not isinstance(key, str) or cache_dir(ds, key) != p:
                raise mf.DatasetError(f"{p / CACHE_INFO}: 'key' {key!r} does not name this directory; "
                                      f"{rebuild_hint(ds, p)}")
            load_feature_cache(ds, key, verify=verify)
            out.append(p)
    return out


def list_caches(ds: Dataset) -> list[dict[str, Any]]:
    out = []
    for p in sorted((ds.root / CACHE_DIR).glob("*")):
        if (p / CACHE_INFO).is_file():
            info = read_json(p / CACHE_INFO, "feature cache info")
            fields = ("key", "encoder", "out_keys", "dtype", "num_frames")
            out.append({k: info.get(k) for k in fields} | {"dir": str(p)})
    return out
