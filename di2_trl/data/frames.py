"""The compressed dataset layouts: images stored as compressed chunks of consecutive frames (zstd or zlib).

A raw dataset keeps every image in ``data/`` as a memory map (128 px, two cameras: 160 kB a frame).
Rendered tabletop frames compress losslessly by an order of magnitude (flat shading, a static
scene), so ``layout: "zstd"`` (or ``"zlib"``, the standard library's, slower to read) moves the image
columns (``("rgb", cam)`` uint8 and ``("depth", cam)`` uint16 mm) into ``frames/``: for each key one
file of concatenated compressed blobs, ``chunk`` frames a blob, and an offsets table. Everything else
stays in ``data/``. Both codecs are lossless: a frame read back is byte-identical to the one written.
Readers go through :meth:`FrameStore.get` (random rows: only the chunks they touch are inflated; a
small cache keeps the last ones for the consecutive frames of a window).

Stock readers: ``TensorDict.load_memmap(DIR/"data")`` (and so TorchRL's storages) read the raw layout only. In a
compressed dataset ``data/meta.json`` lists the image groups (``rgb``, ``depth``) as entries that make such a load
fail with :data:`STOCK_LOAD_MESSAGE` (it would otherwise return the steps without their images, silently); the
project's reader (:func:`di2_trl.data.storage.open_dataset`) maps ``data/`` from the manifest instead.
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import threading
import warnings
import zlib
from collections import OrderedDict
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import torch

from di2_trl.data.manifest import DatasetError, key_name
from di2_trl.io import atomic_write_text, full_disk_error, sha256_file

FRAMES_DIR = "frames"
DEFAULT_CHUNK = 8  # frames per blob: a 12-frame window touches 2-3 blobs
# measured on the quickstart's 64 px frames (docs/BENCHMARKS.md): zlib-1 12x smaller, 410 MB/s to inflate;
# zstd-3 21x smaller, 2.4 GB/s
LEVELS = {"zlib": 1, "zstd": 3}
LAYOUTS = ("raw", *LEVELS)


def _codec(name: str) -> tuple[Any, Any, type[Exception]]:
    """(compress(bytes), decompress(bytes), its error type) of a codec."""
    if name == "zlib":
        return (lambda b: zlib.compress(b, LEVELS["zlib"])), zlib.decompress, zlib.error
    if name == "zstd":
        import zstandard  # noqa: PLC0415

        # with its content checksum, a damaged blob is an error when read, as zlib's adler32 makes it
        cctx = zstandard.ZstdCompressor(level=LEVELS["zstd"], write_checksum=True)
        local = threading.local()  # a zstd context is not thread-safe: one per reading thread

        def decompress(blob: bytes) -> bytes:
            if not hasattr(local, "dctx"):
                local.dctx = zstandard.ZstdDecompressor()
            return local.dctx.decompress(blob)

        return cctx.compress, decompress, zstandard.ZstdError
    raise DatasetError(f"unknown frame codec {name!r}; known: {sorted(LEVELS)}")


# no path in it: it is stored in the dataset, which can be moved
STOCK_LOAD_MESSAGE = (
    "this di2 dataset stores its images compressed ({codec}, in frames/ beside data/), which TensorDict.load_memmap "
    "and TorchRL's storages cannot read. Convert it to the raw layout, which they read: "
    "`di2 convert DATASET_DIR --out NEW_DIR --layout raw` (DATASET_DIR: the directory holding this data/); "
    "or open it with di2_trl.data.storage.open_dataset(DATASET_DIR)"
)


def mark_stock_unreadable(data_dir: Path, codec: str, groups: Sequence[str]) -> None:
    """Turn each image group of ``data_dir/meta.json`` (an empty nested TensorDict once its columns moved to
    ``frames/``) into an entry whose dtype is :data:`STOCK_LOAD_MESSAGE`: a stock ``load_memmap`` of ``data_dir``
    fails on it with that message (tensordict looks the dtype name up and raises a KeyError naming it)."""
    meta_path = data_dir / "meta.json"
    meta = json.loads(meta_path.read_text())
    message = STOCK_LOAD_MESSAGE.format(codec=codec)
    for group in groups:
        if not isinstance(meta.get(group), dict) or meta[group].get("type") is None:
            raise ValueError(f"{meta_path}: {group!r} is not an (emptied) nested TensorDict entry")
        # no file data/<group>.memmap and an empty shape: tensordict builds the tensor from the dtype name
        meta[group] = {"device": "cpu", "shape": [0], "dtype": message, "is_nested": False}
        shutil.rmtree(data_dir / group)
    atomic_write_text(meta_path, json.dumps(meta))


def is_frame_key(key: Any) -> bool:
    """The image columns the compressed layout moves out of ``data/``."""
    return isinstance(key, tuple) and len(key) == 2 and key[0] in ("rgb", "depth")


def _names(key: tuple[str, str], codec: str) -> tuple[str, str]:
    name = key_name(key)
    return f"{name}.{codec}", f"{name}.offsets.json"


class FrameWriter:
    """Streams one image column into ``directory`` (the dataset's ``frames/``, or the temporary
    directory renamed to it when complete): frames are appended episode by episode and compressed
    ``chunk`` at a time."""

    def __init__(self, directory: Path, key: tuple[str, str], chunk: int = DEFAULT_CHUNK, codec: str = "zstd") -> None:
        self.dir, self.key, self.chunk, self.codec = directory, key, chunk, codec
        self._compress = _codec(codec)[0]
        self.blob_file, self.off_file = _names(key, codec)
        self._fh = open(directory / self.blob_file, "wb")  # noqa: SIM115 - closed in close()
        self._pending: list[torch.Tensor] = []
        self._count = 0
        self._frame: tuple[torch.dtype, tuple[int, ...]] | None = None
        self.offsets = [0]

    def append(self, frames: torch.Tensor) -> None:
        if self._frame is None:
            self._frame = (frames.dtype, tuple(frames.shape[1:]))
        self._pending.append(frames)
        self._count += frames.shape[0]
        while sum(f.shape[0] for f in self._pending) >= self.chunk:
            self._flush(self.chunk)

    def _flush(self, n: int) -> None:
        block = torch.cat(self._pending) if len(self._pending) > 1 else self._pending[0]
        blob = self._compress(block[:n].contiguous().numpy().tobytes())
        try:
            self._fh.write(blob)
        except OSError as err:
            raise full_disk_error(err, self.dir / self.blob_file, len(blob)) from err
        self.offsets.append(self.offsets[-1] + len(blob))
        self._pending = [block[n:]] if block.shape[0] > n else []

    def close(self) -> dict[str, Any]:
        """Write the last partial chunk and the offsets; returns the manifest entry."""
        if self._frame is None:
            self._fh.close()
            raise ValueError(f"{self.dir / self.blob_file}: no frames were appended")
        if self._pending:
            self._flush(sum(f.shape[0] for f in self._pending))
        try:
            self._fh.flush()
            os.fsync(self._fh.fileno())
        except OSError as err:
            with contextlib.suppress(OSError):  # closing flushes again, and fails again
                self._fh.close()
            raise full_disk_error(err, self.dir / self.blob_file) from err
        self._fh.close()
        atomic_write_text(self.dir / self.off_file, json.dumps(self.offsets))
        dtype, shape = self._frame
        return {"file": f"{FRAMES_DIR}/{self.blob_file}", "offsets": f"{FRAMES_DIR}/{self.off_file}",
                "dtype": str(dtype).removeprefix("torch."), "shape": [self._count, *shape], "chunk": self.chunk,
                "codec": self.codec,
                "bytes": self.offsets[-1], "sha256": sha256_file(self.dir / self.blob_file),
                "offsets_sha256": sha256_file(self.dir / self.off_file)}


class FrameStore:
    """Random access to the compressed image columns of a dataset."""

    def __init__(self, root: Path, entries: dict[str, dict[str, Any]], cache_chunks: int = 64) -> None:
        self.root = root
        self._entries: dict[tuple[str, str], dict[str, Any]] = {}
        self._offsets: dict[tuple[str, str], list[int]] = {}
        self._cache: OrderedDict[tuple[tuple[str, str], int], torch.Tensor] = OrderedDict()
        self._cache_chunks = cache_chunks
        self._decoders: dict[tuple[str, str], tuple[Any, type[Exception]]] = {}
        for name, e in entries.items():
            key = tuple(name.split("."))
            if not is_frame_key(key):
                raise DatasetError(f"{root}: compressed frame entry {name!r} is not an image column")
            try:
                offsets = json.loads((root / e["offsets"]).read_text())
            except (OSError, json.JSONDecodeError) as err:
                raise DatasetError(f"{root / e['offsets']}: cannot read the chunk offsets ({err})") from err
            n_chunks = -(-e["shape"][0] // e["chunk"])
            if (not isinstance(offsets, list) or len(offsets) != n_chunks + 1 or offsets[0] != 0
                    or any(b < a for a, b in zip(offsets, offsets[1:], strict=False)) or offsets[-1] != e["bytes"]):
                raise DatasetError(f"{root / e['offsets']}: chunk offsets do not describe {n_chunks} chunks of "
                                   f"{e['file']} ({e['bytes']} bytes)")
            size = (root / e["file"]).stat().st_size if (root / e["file"]).is_file() else -1
            if size != e["bytes"]:
                raise DatasetError(f"{root / e['file']}: {size} bytes, the manifest says {e['bytes']} (truncated?)")
            if not isinstance(getattr(torch, str(e.get("dtype")), None), torch.dtype):
                raise DatasetError(f"{root}: frame entry {name!r} names dtype {e.get('dtype')!r}, not a torch dtype")
            self._entries[key], self._offsets[key] = e, offsets  # type: ignore[index]
            self._decoders[key] = _codec(e.get("codec", "zlib"))[1:]  # type: ignore[index]
        # pread: no shared file offset, so prefetch threads can read at once (both codecs release the GIL)
        self._fd = {k: os.open(root / e["file"], os.O_RDONLY) for k, e in self._entries.items()}
        self._lock = threading.Lock()

    @property
    def keys(self) -> list[tuple[str, str]]:
        return list(self._entries)

    def shape(self, key: tuple[str, str]) -> tuple[int, ...]:
        """One frame's shape."""
        return tuple(self._entries[key]["shape"][1:])

    def dtype(self, key: tuple[str, str]) -> torch.dtype:
        return getattr(torch, self._entries[key]["dtype"])

    def _chunk(self, key: tuple[str, str], c: int) -> torch.Tensor:
        with self._lock:
            hit = self._cache.get((key, c))
            if hit is not None:
                self._cache.move_to_end((key, c))
                return hit
        e, off = self._entries[key], self._offsets[key]
        raw = os.pread(self._fd[key], off[c + 1] - off[c], off[c])
        n = min(e["chunk"], e["shape"][0] - c * e["chunk"])
        decompress, error = self._decoders[key]
        try:
            data = decompress(raw)
        except error as err:
            raise DatasetError(f"{self.root / e['file']}: chunk {c} is corrupted ({err})") from err
        dtype = getattr(torch, e["dtype"])
        with warnings.catch_warnings():
            # read-only bytes, no copy: a chunk is never handed out, only copied from (get)
            warnings.simplefilter("ignore", UserWarning)
            t = torch.frombuffer(data, dtype=dtype)
        if t.numel() != n * _prod(e["shape"][1:]):
            raise DatasetError(f"{self.root / e['file']}: chunk {c} holds {t.numel()} values, expected "
                               f"{n} frames of {e['shape'][1:]}")
        t = t.view(n, *e["shape"][1:])
        with self._lock:
            self._cache[(key, c)] = t
            if len(self._cache) > self._cache_chunks:
                self._cache.popitem(last=False)
        return t

    def get(self, key: tuple[str, str], rows: torch.Tensor | Sequence[int] | slice) -> torch.Tensor:
        """Frames ``rows`` of ``key`` (a slice or integer rows, any order, repeats allowed)."""
        e = self._entries[key]
        n = e["shape"][0]
        if isinstance(rows, slice):
            start, stop, step = rows.indices(n)
            if step == 1:
                return self._range(key, start, max(start, stop))
            rows = torch.arange(n)[rows]
        rows = torch.as_tensor(rows, dtype=torch.int64).reshape(-1)
        if rows.numel() and (int(rows.min()) < 0 or int(rows.max()) >= n):
            raise IndexError(f"{self.root}: rows outside [0, {n}) of {key}")
        dtype = getattr(torch, e["dtype"])
        signed = _SIGNED.get(dtype, dtype)  # torch has no cat / index kernels for uint16: move the same bytes
        chunk = e["chunk"]
        cids = rows // chunk
        uniq = torch.unique(cids)  # sorted: one inflate per touched chunk, then one gather
        parts = [self._chunk(key, c).view(signed) for c in uniq.tolist()]
        if not parts:
            return torch.empty((0, *e["shape"][1:]), dtype=dtype)
        sizes = torch.tensor([p.shape[0] for p in parts])
        starts = torch.cumsum(sizes, 0) - sizes
        idx = starts[torch.searchsorted(uniq, cids)] + (rows - cids * chunk)
        blocks = parts[0] if len(parts) == 1 else torch.cat(parts)
        return blocks.index_select(0, idx).view(dtype)

    def _range(self, key: tuple[str, str], start: int, stop: int) -> torch.Tensor:
        """Frames ``start:stop``: each touched chunk copied once into the result (the feature cache's
        sequential read; :meth:`get`'s gather would copy twice)."""
        e = self._entries[key]
        dtype = getattr(torch, e["dtype"])
        signed = _SIGNED.get(dtype, dtype)
        out = torch.empty((stop - start, *e["shape"][1:]), dtype=signed)
        chunk = e["chunk"]
        for c in range(start // chunk, -(-stop // chunk)):
            lo, hi = max(start, c * chunk), min(stop, (c + 1) * chunk)
            out[lo - start:hi - start] = self._chunk(key, c).view(signed)[lo - c * chunk:hi - c * chunk]
        return out.view(dtype)

    def close(self) -> None:
        fds = getattr(self, "_fd", {})  # absent when __init__ refused the entries
        for fd in fds.values():
            os.close(fd)
        fds.clear()

    def __del__(self) -> None:
        self.close()


_SIGNED = {torch.uint16: torch.int16, torch.uint32: torch.int32, torch.uint64: torch.int64}


def _prod(xs: Sequence[int]) -> int:
    p = 1
    for x in xs:
        p *= int(x)
    return p
