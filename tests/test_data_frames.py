"""The compressed dataset layouts (images as zstd or zlib chunks): lossless, read the same by every reader
(rows, episodes, window batches, the feature cache, the frame check), and damage is a clear error."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch

from di2_trl import keys
from di2_trl.cli import main
from di2_trl.data.cache import build_feature_cache, load_feature_cache
from di2_trl.data.collect import CollectConfig, collect
from di2_trl.data.combine import combine_datasets
from di2_trl.data.manifest import DatasetError
from di2_trl.data.storage import open_dataset
from di2_trl.data.synthetic import make_synthetic_dataset
from di2_trl.data.windows import WindowConfig, make_window_buffer
from di2_trl.modules.config import tiny_config
from di2_trl.policies import build_vit_encoder


@pytest.fixture(scope="module", params=["zstd", "zlib"])
def pair(tmp_path_factory: pytest.TempPathFactory, request):
    root = tmp_path_factory.mktemp("frames")
    raw = make_synthetic_dataset(root / "raw", episodes_per_task=3, tasks=2, size=32)
    z = combine_datasets([raw], root / "z", layout=request.param, chunk=5)  # chunks straddle episodes
    return open_dataset(raw), z


def _same(a, b) -> None:
    assert set(a.keys(True, True)) == set(b.keys(True, True))
    for k in a.keys(True, True):
        assert torch.equal(a.get(k), b.get(k)), k


def test_every_reader_sees_the_same_frames(pair) -> None:
    raw, z = pair
    assert z.layout in ("zstd", "zlib") and keys.rgb("front") not in z.data.keys(True)
    _same(raw.rows(slice(None)), z.rows(slice(None)))
    idx = torch.tensor([7, 0, 7, raw.num_steps - 1, 3])  # any order, repeats
    _same(raw.rows(idx), z.rows(idx))
    _same(raw.episode(4), z.episode(4))
    cfg = WindowConfig(window=4, batch_size=3, random_shift={"front": 2})
    _same(make_window_buffer(raw, cfg=cfg).sample().exclude(keys.INSTRUCTION),
          make_window_buffer(z, cfg=cfg).sample().exclude(keys.INSTRUCTION))
    cfg = tiny_config()
    enc = build_vit_encoder(cfg)
    build_feature_cache(raw, enc, progress=False)
    build_feature_cache(z, enc, progress=False)
    _same(load_feature_cache(raw, enc), load_feature_cache(z, enc))
    back = combine_datasets([z], z.root.parent / "back", layout="raw")
    _same(raw.rows(slice(None)), back.rows(slice(None)))


def test_slices_read_the_same_frames(pair) -> None:
    """Contiguous slices take their own path (each chunk copied once): every edge of a chunk of 5."""
    raw, z = pair
    n = raw.num_steps
    for sl in (slice(0, 5), slice(4, 6), slice(3, 17), slice(n - 2, n + 9), slice(5, 5), slice(8, 3),
               slice(-7, None), slice(1, 20, 3)):
        for k in z.frames.keys:
            got = z.frames.get(k, sl)
            assert got.dtype == raw.data.get(k).dtype and torch.equal(got, raw.data.get(k)[sl]), (sl, k)
    _same(raw.rows(slice(2, 13)), z.rows(slice(2, 13)))


def test_threads_may_read_at_once(pair) -> None:
    from concurrent.futures import ThreadPoolExecutor

    raw, z = pair
    g = torch.Generator().manual_seed(0)
    batches = [torch.randint(0, raw.num_steps, (40,), generator=g) for _ in range(60)]
    z.frames._cache_chunks = 0  # every read inflates
    with ThreadPoolExecutor(4) as pool:  # as a buffer's prefetch threads and the cache's read-ahead do
        got = list(pool.map(lambda rows: z.rows(rows, [keys.rgb("wrist"), keys.depth("front")]), batches))
    for rows, td in zip(batches, got, strict=True):
        assert torch.equal(td.get(keys.rgb("wrist")), raw.data.get(keys.rgb("wrist"))[rows])
        assert torch.equal(td.get(keys.depth("front")), raw.data.get(keys.depth("front"))[rows])


def test_it_is_smaller_on_rendered_frames(tmp_path: Path) -> None:
    cfg = CollectConfig(suite="goal", tasks=["open_drawer"], demos=1, seed=3, size=32)
    raw = open_dataset(collect(cfg, tmp_path / "raw", workers=1, progress=False))
    z = open_dataset(collect(cfg.replace(layout="zstd"), tmp_path / "z", workers=1, progress=False), verify="full")
    _same(raw.rows(slice(None)), z.rows(slice(None)))
    size = {d.layout: sum(a["bytes"] for a in d.manifest["arrays"].values()) for d in (raw, z)}
    assert size["zstd"] * 3 < size["raw"], size


def _copy(z, tmp_path: Path) -> Path:
    import shutil

    out = tmp_path / "copy"
    shutil.copytree(z.root, out)
    (out / "verified.json").unlink(missing_ok=True)
    return out


def test_damage_is_a_clear_error(pair, tmp_path: Path, capsys) -> None:
    _, z = pair
    root = _copy(z, tmp_path)
    blob = root / "frames" / f"rgb.front.{z.layout}"
    raw = bytearray(blob.read_bytes())
    raw[10] ^= 0xFF
    blob.write_bytes(bytes(raw))
    with pytest.raises(DatasetError, match=r"rgb.front.z.*sha256"):
        open_dataset(root, verify="full")
    ds = open_dataset(root, verify="size")
    with pytest.raises(DatasetError, match=r"rgb.front.z[a-z]+: chunk 0 (is corrupted|holds)"):
        ds.rows(slice(0, 3))
    assert main(["info", str(root), "--verify", "full"]) == 2
    assert "sha256" in capsys.readouterr().err
    root2 = tmp_path / "two"
    root2.mkdir()
    root2 = _copy(z, root2)
    off = root2 / "frames" / "depth.wrist.offsets.json"
    offsets = json.loads(off.read_text())
    off.write_text(json.dumps(offsets[:-1]))
    with pytest.raises(DatasetError, match=r"depth.wrist.offsets.json"):
        open_dataset(root2, verify="size")


def test_a_frame_dtype_that_is_not_a_torch_dtype_is_refused(pair, tmp_path: Path) -> None:
    _, z = pair
    root = _copy(z, tmp_path)
    m = json.loads((root / "manifest.json").read_text())
    m["arrays"]["frames:rgb.front"]["dtype"] = "os"  # a torch attribute, but a module, not a dtype
    (root / "manifest.json").write_text(json.dumps(m))
    with pytest.raises(DatasetError, match=r"'rgb.front' names dtype 'os', not a torch dtype"):
        open_dataset(root, verify="size")


def test_a_writer_without_frames_is_an_error(tmp_path: Path) -> None:
    from di2_trl.data.frames import FrameWriter

    w = FrameWriter(tmp_path, keys.rgb("front"))
    with pytest.raises(ValueError, match=r"rgb.front.zstd: no frames were appended"):
        w.close()
