"""Dataset directories on disk: per-episode chunks (collection), the final TED memmap, and reading.

Layout of a finished dataset ``DIR``::

    manifest.json   written last, atomically: a dataset is valid only if it exists and matches
    config.yaml     the collection config
    data/           TensorDict memmap [N steps], TED layout: root = step t, "next" = step t+1 flags
    final/          TensorDict memmap [E episodes]: the observation after each episode's last step

Observations are stored once: ``next`` holds the step-t+1 reward/done/terminated/truncated/success
flags, not a second copy of the images (the t+1 observation of a step is the root of row t+1 of the
same episode, or the episode's ``final`` row). This keeps a stored frame at the size of its raw
uint8 RGB + uint16 depth.
"""

from __future__ import annotations

import contextlib
import shutil
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
from tensordict import MemoryMappedTensor, TensorDict, TensorDictBase

from di2_trl import keys
from di2_trl.data import manifest as mf
from di2_trl.data.depth_codec import DEPTH_DTYPE, decode_depth, encode_depth
from di2_trl.data.finite import check_finite
from di2_trl.data.frames import (
    DEFAULT_CHUNK,
    FRAMES_DIR,
    LAYOUTS,
    LEVELS,
    FrameStore,
    FrameWriter,
    is_frame_key,
    mark_stock_unreadable,
)
from di2_trl.io import atomic_dir, atomic_write_json, read_json, sha256_file
from di2_trl.resources import memmap_allocated, memmap_like_allocated

CHUNKS_DIR = "chunks"
CHUNK_INFO = "episode.json"
NEXT_FLAGS = (keys.REWARD, keys.DONE, keys.TERMINATED, keys.TRUNCATED, keys.SUCCESS, keys.DIVERGED)
STEP_KEYS = (keys.PROPRIO, keys.ACTION, keys.STEP, keys.INIT_SEED)


def episode_to_steps(
    rollout: TensorDictBase, cams: Sequence[str], *, task_index: int, episode: int = 0
) -> tuple[TensorDict, TensorDict]:
    """Env rollout ``[L]`` (TED, float depth in metres) -> stored steps ``[L]`` and final obs ``[1]``."""
    if rollout.ndim != 1:
        raise ValueError(f"episode_to_steps expects a rollout with batch [L], got {list(rollout.batch_size)}")
    length = rollout.shape[0]
    steps = TensorDict({}, [length])
    final = TensorDict({}, [1])
    nxt = rollout.get("next")
    for cam in cams:
        steps.set(keys.rgb(cam), rollout.get(keys.rgb(cam)).to(torch.uint8).contiguous())
        steps.set(keys.depth(cam), encode_depth(rollout.get(keys.depth(cam))))
        final.set(keys.rgb(cam), nxt.get(keys.rgb(cam))[-1:].to(torch.uint8).contiguous())
        final.set(keys.depth(cam), encode_depth(nxt.get(keys.depth(cam))[-1:]))
    for key in STEP_KEYS:
        if key in rollout.keys():
            steps.set(key, rollout.get(key).clone())
    # with action noise the executed action is not the label: keep the expert's clean action (DART)
    label = rollout.get(keys.EXPERT_ACTION, None)
    if label is not None and not torch.equal(label, rollout.get(keys.ACTION)):
        steps.set(keys.EXPERT_ACTION, label.clone())
    if keys.STEP not in steps.keys():
        steps.set(keys.STEP, torch.arange(length, dtype=torch.int64).unsqueeze(-1))
    final.set(keys.PROPRIO, nxt.get(keys.PROPRIO)[-1:].clone())
    steps.set(keys.EPISODE, torch.full((length,), episode, dtype=torch.int64))
    steps.set(keys.TASK_INDEX, torch.full((length,), task_index, dtype=torch.int64))
    for key in NEXT_FLAGS:
        if key in nxt.keys():
            steps.set(("next", key), nxt.get(key).clone())
    return steps, final


# ---------------------------------------------------------------------------------------- chunks
def chunk_name(task_index: int, attempt: int) -> str:
    return f"t{task_index:03d}_a{attempt:06d}"


def write_chunk(path: Path, info: dict[str, Any], steps: TensorDict | None, final: TensorDict | None) -> None:
    """One episode, atomically (temp dir + rename): a chunk either exists complete or not at all.
    Discarded (failed) episodes are written without arrays so that a resumed run skips them too."""
    with atomic_dir(path) as tmp:
        if steps is not None and final is not None:
            memmap_allocated(steps, tmp / "steps")
            memmap_allocated(final, tmp / "final")
        atomic_write_json(tmp / CHUNK_INFO, info)


def read_chunk_info(path: Path) -> dict[str, Any]:
    return read_json(path / CHUNK_INFO, "episode chunk info")


def load_chunk(path: Path) -> tuple[TensorDict, TensorDict]:
    try:
        steps = TensorDict.load_memmap(path / "steps", allow_pickle=False)
        final = TensorDict.load_memmap(path / "final", allow_pickle=False)
    except Exception as err:  # tensordict raises assorted errors on damaged chunks
        raise mf.DatasetError(f"{path}: episode chunk cannot be read ({type(err).__name__}: {err})") from err
    return steps, final


# ------------------------------------------------------------------------------------ finalising
def finalize(
    root: Path,
    chunk_paths: Sequence[Path],
    *,
    tasks: list[dict[str, Any]],
    cameras: dict[str, Any],
    extra: dict[str, Any],
    layout: str = "raw",
) -> dict[str, Any]:
    """Concatenate episode chunks (in the given order) into the dataset; the manifest comes last."""
    episodes = [(*load_chunk(p), read_chunk_info(p)) for p in chunk_paths]
    return write_dataset(root, episodes, tasks=tasks, cameras=cameras, extra=extra, where=list(chunk_paths),
                         layout=layout)


def write_dataset(
    root: Path,
    episodes: Sequence[tuple[TensorDictBase, TensorDictBase, dict[str, Any]]],
    *,
    tasks: list[dict[str, Any]],
    cameras: dict[str, Any],
    extra: dict[str, Any],
    where: Sequence[Any] | None = None,
    layout: str = "raw",
    chunk: int = DEFAULT_CHUNK,
) -> dict[str, Any]:
    """Write ``(steps [L], final [1], info)`` episodes as one dataset. ``info["task_index"]`` is
    authoritative for the task column; episodes are renumbered in order. Stale ``data``/``final``
    left by an interrupted run are rebuilt; a directory holding a manifest is never overwritten.
    ``layout="zstd"`` or ``"zlib"`` stores the image columns compressed (:mod:`di2_trl.data.frames`),
    losslessly."""
    if layout not in LAYOUTS:
        raise ValueError(f"layout must be one of {LAYOUTS}, got {layout!r}")
    root = Path(root)
    if (root / mf.MANIFEST).exists():
        raise FileExistsError(f"{root}: already holds a dataset ({mf.MANIFEST} exists); refusing to overwrite")
    if not episodes:
        raise ValueError(f"{root}: no episodes to write")
    _check_writable(root)
    where = list(where) if where is not None else [f"episode {i}" for i in range(len(episodes))]
    ref_steps, ref_final, _ = episodes[0]
    for w, (s, f, info) in zip(where, episodes, strict=True):
        _check_same_schema(ref_steps[:1], s[:1], f"{w} (steps)")
        _check_same_schema(ref_final[:1], f[:1], f"{w} (final)")
        if not 0 <= int(info["task_index"]) < len(tasks):
            raise ValueError(f"{w}: task_index {info['task_index']} outside the task table of {len(tasks)}")
    n = sum(s.shape[0] for s, _, _ in episodes)
    for sub in (mf.DATA_DIR, mf.FINAL_DIR, FRAMES_DIR):
        shutil.rmtree(root / sub, ignore_errors=True)
    frame_keys = [k for k in ref_steps.keys(True, True) if is_frame_key(k)] if layout != "raw" else []
    table = []
    with atomic_dir(root / mf.DATA_DIR) as tmp:
        data = memmap_like_allocated(ref_steps[0].exclude(*frame_keys).expand(n), tmp)
        start = 0
        for i, (s, _, info) in enumerate(episodes):
            end = start + s.shape[0]
            data[start:end] = s.exclude(*frame_keys)
            data[keys.EPISODE][start:end] = i
            data[keys.TASK_INDEX][start:end] = int(info["task_index"])
            table.append({**info, "index": i, "start": start, "length": s.shape[0]})
            start = end
        del data
        data = TensorDict.load_memmap(tmp, allow_pickle=False)  # before a stock load is made to fail, below
        if frame_keys:
            mark_stock_unreadable(tmp, layout, sorted({k[0] for k in frame_keys}))
    with atomic_dir(root / mf.FINAL_DIR) as tmp:
        fin = memmap_like_allocated(ref_final[0].expand(len(episodes)), tmp)
        for i, (_, f, _) in enumerate(episodes):
            fin[i : i + 1] = f
        del fin
    frames: dict[str, Any] = {}
    if frame_keys:
        with atomic_dir(root / FRAMES_DIR) as tmp:
            for k in frame_keys:
                w = FrameWriter(tmp, k, chunk, codec=layout)
                for s, _, _ in episodes:
                    w.append(s.get(k))
                frames[f"{FRAMES_DIR}:{mf.key_name(k)}"] = w.close()
    fin = TensorDict.load_memmap(root / mf.FINAL_DIR, allow_pickle=False)
    arrays = mf.array_entries(root, mf.DATA_DIR, data) | mf.array_entries(root, mf.FINAL_DIR, fin) | frames
    stats = {k: action_stats(data.get(k)) for k in (keys.ACTION, keys.EXPERT_ACTION) if k in data.keys()}
    pstats = column_stats(data.get(keys.PROPRIO)) if keys.PROPRIO in data.keys() else None
    man = {
        "format": mf.FORMAT,
        "format_version": mf.FORMAT_VERSION,
        **extra,
        "packages": mf.package_versions(),
        "cameras": cameras,
        "depth": {"dtype": "uint16", "units": "mm", "scale_m": 0.001, "missing_value": 0},
        "image_orientation": mf.IMAGE_ORIENTATION,
        "layout": "TED: root = step t; next = step t+1 flags (observations stored once; see final/)",
        **({"image_storage": {"codec": layout, "level": LEVELS[layout], "chunk": chunk}} if frame_keys else {}),
        "tasks": tasks,
        "num_steps": n,
        "num_episodes": len(episodes),
        "episodes": table,
        "arrays": arrays,
        "action_stats": stats,  # per-dimension min/max/mean/std of the actions (the chunk head's normalisation)
        # the same of the proprio column (head.proprio_normalize); absent from datasets written before it
        **({"proprio_stats": pstats} if pstats is not None else {}),
    }
    atomic_write_json(root / mf.MANIFEST, man)
    return man


def action_stats(actions: torch.Tensor) -> dict[str, list[float]]:
    """Per-dimension ``min``, ``max``, ``mean``, ``std`` of an ``[N, 7]`` action column."""
    return column_stats(actions)


def column_stats(column: torch.Tensor) -> dict[str, list[float]]:
    """Per-dimension ``min``, ``max``, ``mean``, ``std`` (population) of an ``[N, P]`` column."""
    a = torch.as_tensor(column).double()
    if a.dim() != 2 or a.shape[0] == 0:
        raise ValueError(f"column statistics need a non-empty [N, P] column, got shape {list(a.shape)}")
    return {"min": a.amin(0).tolist(), "max": a.amax(0).tolist(), "mean": a.mean(0).tolist(),
            "std": a.std(0, correction=0).tolist()}


_OWN_ENTRIES = {"collect.json", mf.CONFIG, CHUNKS_DIR, mf.DATA_DIR, mf.FINAL_DIR, FRAMES_DIR, mf.VERIFIED}


def _check_writable(root: Path) -> None:
    """Only an empty/new directory or our own unfinished collection may receive a dataset."""
    if not root.is_dir():
        return
    names = {p.name for p in root.iterdir() if not p.name.startswith(".")}
    foreign = sorted(names - _OWN_ENTRIES)
    if foreign:
        raise FileExistsError(f"{root}: holds other files ({foreign[:5]}); refusing to write a dataset there")
    if names & {mf.DATA_DIR, mf.FINAL_DIR} and "collect.json" not in names:
        raise FileExistsError(f"{root}: holds data/ or final/ not from a di2 collection; refusing to overwrite")


def _check_same_schema(ref: TensorDictBase, other: TensorDictBase, where: Any) -> None:
    rk = set(ref.keys(True, True))
    ok = set(other.keys(True, True))
    if rk != ok:
        raise mf.DatasetError(f"{where}: keys differ from the first episode: {sorted(map(str, rk ^ ok))}")
    for k in rk:
        a, b = ref.get(k), other.get(k)
        if a.shape != b.shape or a.dtype != b.dtype:
            raise mf.DatasetError(
                f"{where}: key {k} is {b.dtype}{list(b.shape[1:])}, the first episode has {a.dtype}{list(a.shape[1:])}"
            )


# --------------------------------------------------------------------------------------- reading
@dataclass
class Dataset:
    """A finished dataset: memory-mapped steps (``data``, TED, [N]) and final observations ([E]).
    In the compressed layout ``data`` lacks the image columns, which ``frames`` holds: read steps
    through :meth:`rows`, which is the same for both layouts."""

    root: Path
    manifest: dict[str, Any]
    data: TensorDict
    final: TensorDict
    frames: FrameStore | None = None
    fully_verified: bool = False  # whether this open checked every sha256, frame and value

    @property
    def layout(self) -> str:
        return self.manifest.get("image_storage", {}).get("codec", "raw") if self.frames is not None else "raw"

    def rows(self, index: slice | torch.Tensor, keys_: Sequence[Any] | None = None) -> TensorDict:
        """Steps ``index`` (a slice or integer rows) as a TensorDict, images included (decoded from
        the compressed layout if need be); ``keys_`` selects columns. A raw dataset's rows of a slice
        are views of its memory map; compressed rows are copies."""
        td = self.data[index]
        if keys_ is not None:
            td = td.select(*[k for k in keys_ if not (self.frames and k in self.frames.keys)], strict=False)
        if self.frames is not None:
            # copied out of the memory map into a plain TensorDict (torch's foreach ops, which a TensorDict
            # clone uses, have no uint16 kernels: the decoded frames are fresh tensors already)
            td = TensorDict({}, td.batch_size).update(td.clone())
            rows = index if isinstance(index, slice) else torch.as_tensor(index)
            for k in self.frames.keys:
                if keys_ is None or k in keys_:
                    td.set(k, self.frames.get(k, rows).reshape(*td.batch_size, *self.frames.shape(k)))
        return td

    @property
    def num_steps(self) -> int:
        return int(self.manifest["num_steps"])

    @property
    def num_episodes(self) -> int:
        return len(self.manifest["episodes"])

    @property
    def cameras(self) -> list[str]:
        return list(self.manifest["cameras"])

    @property
    def instructions(self) -> list[str]:
        return [t["instruction"] for t in self.manifest["tasks"]]

    @property
    def task_names(self) -> list[str]:
        return [t["name"] for t in self.manifest["tasks"]]

    def episode_bounds(self) -> tuple[torch.Tensor, torch.Tensor]:
        eps = self.manifest["episodes"]
        return (
            torch.tensor([ep["start"] for ep in eps], dtype=torch.int64),
            torch.tensor([ep["length"] for ep in eps], dtype=torch.int64),
        )

    def action_stats(self, key: str | None = None) -> dict[str, list[float]]:
        """:func:`action_stats` of the label column (``expert_action`` where the data has it, else ``action``):
        recorded in the manifest at collection, computed here for a dataset written before."""
        key = key or (keys.EXPERT_ACTION if keys.EXPERT_ACTION in self.data.keys() else keys.ACTION)
        recorded = (self.manifest.get("action_stats") or {}).get(key)
        return recorded if recorded is not None else action_stats(self.data.get(key))

    def proprio_stats(self) -> dict[str, list[float]]:
        """:func:`column_stats` of the ``proprio`` column: recorded in the manifest at collection, computed here for
        a dataset written before (or an error naming the dataset when it has no proprio column)."""
        recorded = self.manifest.get("proprio_stats")
        if recorded is not None:
            return recorded
        if keys.PROPRIO not in self.data.keys():
            raise ValueError(f"{self.root}: no '{keys.PROPRIO}' column to take proprio statistics from")
        return column_stats(self.data.get(keys.PROPRIO))

    def episode_tasks(self) -> torch.Tensor:
        return torch.tensor([ep["task_index"] for ep in self.manifest["episodes"]], dtype=torch.int64)

    def episode(self, index: int, *, decode: bool = True) -> TensorDict:
        """Steps of one episode ``[L]`` (copied out of the memmap); depth decoded to float metres."""
        if not 0 <= index < self.num_episodes:
            raise ValueError(f"{self.root}: episode {index} out of range (dataset has {self.num_episodes})")
        ep = self.manifest["episodes"][index]
        td = self.rows(slice(ep["start"], ep["start"] + ep["length"]))
        td = td.clone() if self.frames is None else td  # compressed rows are copies already
        if decode:
            for cam in self.cameras:
                td.set(keys.depth(cam), decode_depth(td.get(keys.depth(cam))))
        return td


def open_dataset(root: str | Path, *, verify: str = "auto") -> Dataset:
    """Open and check a dataset. ``verify``: ``"size"`` (files exist with the manifest's sizes, shapes,
    dtypes, episode table), ``"full"`` (also every sha256, every frame, see :func:`check_frames`, and every
    floating-point value finite, see :func:`di2_trl.data.finite.check_finite`),
    ``"auto"`` (full once: the result is remembered in ``verified.json`` beside the manifest, and
    later opens check sizes only while the manifest and the array files are unchanged since)."""
    root = Path(root)
    if not root.is_dir():
        raise FileNotFoundError(f"dataset directory not found: {root}")
    if verify not in ("auto", "size", "full"):
        raise ValueError(f"verify must be 'auto', 'size' or 'full', got {verify!r}")
    man = mf.read_manifest(root)
    arrays = man["arrays"]
    stamp = _file_stamp(root, arrays)
    full = verify == "full" or (verify == "auto" and not _verified(root, stamp))
    mf.check_arrays(root, arrays, checksums=full)
    frame_entries = {k.split(":", 1)[1]: v for k, v in arrays.items() if k.startswith(FRAMES_DIR + ":")}
    tds = {}
    for sub in (mf.DATA_DIR, mf.FINAL_DIR):
        if sub == mf.DATA_DIR and frame_entries:
            # a stock load of a compressed dataset's data/ fails on purpose (frames.STOCK_LOAD_MESSAGE)
            tds[sub] = _map_from_manifest(root, sub, arrays, man["num_steps"])
            continue
        try:
            tds[sub] = TensorDict.load_memmap(root / sub, allow_pickle=False)
        except Exception as err:  # tensordict raises assorted errors on damaged metadata
            raise mf.DatasetError(f"{root / sub}: cannot be loaded ({type(err).__name__}: {err})") from err
        _check_against_manifest(root, sub, tds[sub], arrays)
    frames = None
    if frame_entries:
        if full:
            for e in frame_entries.values():
                if sha256_file(root / e["offsets"]) != e.get("offsets_sha256"):
                    raise mf.DatasetError(f"{root / e['offsets']}: fails its sha256 checksum (corrupted)")
        frames = FrameStore(root, frame_entries)
    # a feature cache opened for this dataset is verified as fully (data.cache)
    ds = Dataset(root, man, tds[mf.DATA_DIR], tds[mf.FINAL_DIR], frames, fully_verified=full)
    _check_episode_table(ds)
    if full:
        check_frames(ds)
        check_finite(root, tds, arrays, ds.episode_bounds()[0])
        with contextlib.suppress(OSError):  # a read-only dataset is verified again next time
            atomic_write_json(root / mf.VERIFIED, stamp)
    return ds


def _map_from_manifest(root: Path, sub: str, arrays: dict[str, Any], rows: int) -> TensorDict:
    """``root/sub`` as a TensorDict ``[rows]`` of memory maps, each array as the manifest describes it (file, dtype,
    shape: sizes checked by :func:`manifest.check_arrays` already); read-only mappings (copy-on-write)."""
    td = TensorDict({}, batch_size=[rows])
    for name, e in arrays.items():
        if not name.startswith(sub + ":"):
            continue
        dtype = getattr(torch, str(e.get("dtype")), None)
        if not isinstance(dtype, torch.dtype) or not e.get("shape") or e["shape"][0] != rows:
            raise mf.DatasetError(f"{root}: manifest entry {name!r} has dtype {e.get('dtype')!r} and shape "
                                  f"{e.get('shape')}, not a torch dtype and [{rows}, ...]")
        td.set(tuple(name.split(":", 1)[1].split(".")), MemoryMappedTensor.from_filename(
            root / e["file"], dtype=dtype, shape=torch.Size(e["shape"]), mode="r"))
    return td


def _file_stamp(root: Path, arrays: dict[str, Any]) -> dict[str, Any]:
    """What a full verification vouches for: the manifest's bytes and each array file's size and mtime."""
    files = {}
    for e in arrays.values():
        with contextlib.suppress(OSError):
            st = (root / e["file"]).stat()
            files[e["file"]] = [st.st_size, st.st_mtime_ns]
    return {"manifest_sha256": sha256_file(root / mf.MANIFEST), "files": files,
            "checks": ["sizes", "sha256", "shapes", "episode table", "frames", "finite"]}


def _verified(root: Path, stamp: dict[str, Any]) -> bool:
    try:
        return read_json(root / mf.VERIFIED, "verification record") == stamp
    except (OSError, ValueError):
        return False


def check_frames(ds: Dataset, rows: int = 2048) -> None:
    """Refuse frames no correct render produces: two cameras' RGB images byte-identical, or a depth
    image at the near plane everywhere (nothing drawn). Both are what a damaged GL context gives
    (the render-context bug fixed in session 5: a collection with several envs per process stored
    the wrist image as the front one, or a 10 mm constant depth)."""
    cams = ds.cameras
    near_mm = {c: int(round(float(ds.manifest["cameras"][c].get("near", 0.0)) * 1000)) for c in cams}
    bad: dict[str, list[int]] = {}
    for start in range(0, ds.num_steps, rows):
        part = ds.rows(slice(start, start + rows), [k for c in cams for k in (keys.rgb(c), keys.depth(c))])
        rgb = {c: part.get(keys.rgb(c)).flatten(1) for c in cams}
        for i, a in enumerate(cams):
            for b in cams[i + 1:]:
                same = (rgb[a] == rgb[b]).all(1).nonzero().flatten()
                bad.setdefault(f"'{a}' and '{b}' RGB identical", []).extend((same + start).tolist())
        for c in cams:
            d = part.get(keys.depth(c)).flatten(1).to(torch.int32)  # no uint16 reductions in torch
            flat = (d.amax(1) <= near_mm[c] + 1).nonzero().flatten()
            bad.setdefault(f"'{c}' depth at the near plane everywhere", []).extend((flat + start).tolist())
    bad = {k: v for k, v in bad.items() if v}
    if bad:
        starts, _ = ds.episode_bounds()
        def where(steps: list[int]) -> str:
            eps = sorted({int(torch.searchsorted(starts, s, right=True)) - 1 for s in steps})
            return f"{len(steps)} frames in episodes {eps[:10]}{' ...' if len(eps) > 10 else ''}"
        lines = "; ".join(f"{k}: {where(v)}" for k, v in bad.items())
        raise mf.DatasetError(f"{ds.root / mf.DATA_DIR}: corrupted renders ({lines}); recollect this dataset")


def _check_against_manifest(root: Path, sub: str, td: TensorDictBase, arrays: dict[str, Any]) -> None:
    want = {k.split(":", 1)[1]: v for k, v in arrays.items() if k.startswith(sub + ":")}
    have = {mf.key_name(k): td.get(k) for k in td.keys(True, True)}
    if set(want) != set(have):
        missing, extra = sorted(set(want) - set(have)), sorted(set(have) - set(want))
        raise mf.DatasetError(f"{root / sub}: arrays do not match the manifest (missing {missing}, unexpected {extra})")
    for name, t in have.items():
        exp = want[name]
        dtype = str(t.dtype).removeprefix("torch.")
        if list(t.shape) != exp["shape"] or dtype != exp["dtype"]:
            raise mf.DatasetError(
                f"{root / exp['file']}: key '{name}' is {dtype}{list(t.shape)}, "
                f"the manifest says {exp['dtype']}{exp['shape']}"
            )


def _check_episode_table(ds: Dataset) -> None:
    starts, lengths = ds.episode_bounds()
    n = ds.data.shape[0]
    if int(lengths.sum()) != n or ds.num_steps != n:
        raise mf.DatasetError(
            f"{ds.root / mf.MANIFEST}: episode lengths sum to {int(lengths.sum())} and num_steps is "
            f"{ds.num_steps}, but {ds.root / mf.DATA_DIR} holds {n} steps"
        )
    ep = ds.data.get(keys.EPISODE)
    want = torch.repeat_interleave(torch.arange(len(lengths)), lengths)
    if not torch.equal(torch.as_tensor(ep), want):
        raise mf.DatasetError(f"{ds.root / mf.DATA_DIR}: the 'episode' column does not match the manifest's episodes")
    ti = ds.data.get(keys.TASK_INDEX)
    if ti.numel() and (int(ti.min()) < 0 or int(ti.max()) >= len(ds.manifest["tasks"])):
        raise mf.DatasetError(f"{ds.root / mf.DATA_DIR}: task_index outside the manifest's task table")
    for cam in ds.cameras:
        d = ds.frames.dtype(keys.depth(cam)) if ds.frames and keys.depth(cam) in ds.frames.keys else None
        d = d if d is not None else getattr(ds.data.get(keys.depth(cam), None), "dtype", None)
        if d != DEPTH_DTYPE:
            raise mf.DatasetError(f"{ds.root / mf.DATA_DIR}: depth of camera '{cam}' missing or not uint16")


def describe(man: dict[str, Any]) -> str:
    """Human summary of a manifest (for ``di2 info``)."""
    eps = man["episodes"]
    lines = [
        f"format      {man['format']} v{man['format_version']}  (di2-trl {man['packages'].get('di2-trl', '?')})",
        f"steps       {man['num_steps']} in {len(eps)} episodes",
        "cameras     " + ", ".join(f"{c} {v.get('height')}x{v.get('width')}" for c, v in man["cameras"].items()),
        f"depth       {man['depth']['dtype']} {man['depth']['units']} (0 = missing)",
        "images      " + (f"{man['image_storage']['codec']} chunks of {man['image_storage']['chunk']} frames (lossless)"
                          if "image_storage" in man
                          else "raw memory maps"),
        f"seed        {man.get('seed')}",
    ]
    for t in man["tasks"]:
        te = [e for e in eps if e["task_index"] == t["index"]]
        ln = [e["length"] for e in te]
        succ = sum(bool(e.get("success")) for e in te)
        mean = sum(ln) / len(ln) if ln else 0.0
        lines.append(
            f"task {t['index']:>3}    {t['name']}: {len(te)} episodes ({succ} successful), mean length {mean:.1f}, "
            f"discarded {t.get('discarded', 0)}" + (f" ({t['diverged']} diverged)" if t.get("diverged") else "")
            + f" — \"{t['instruction']}\""
        )
    total = sum(int(a["bytes"]) for a in man["arrays"].values())
    lines.append(f"stored      {total / 2**20:.1f} MiB, {total / max(man['num_steps'], 1):.0f} bytes/step")
    return "\n".join(lines)
