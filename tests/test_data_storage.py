"""Dataset storage on synthetic TED episodes: round trip, manifest, and every kind of bad input."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest
import torch
from tensordict import TensorDict
from torchrl.data import LazyMemmapStorage, TensorDictReplayBuffer, TensorStorage

from di2_trl import keys
from di2_trl.data.depth_codec import decode_depth, encode_depth
from di2_trl.data.manifest import DatasetError
from di2_trl.data.storage import episode_to_steps, open_dataset, write_dataset
from di2_trl.data.synthetic import make_synthetic_dataset, synthetic_cameras, synthetic_rollout
from di2_trl.data.transforms import DecodeFrames


@pytest.fixture(scope="module")
def clean(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return make_synthetic_dataset(tmp_path_factory.mktemp("ds") / "clean")


def _copy(src: Path, tmp_path: Path) -> Path:
    dst = tmp_path / "copy"
    shutil.copytree(src, dst)
    return dst


def test_depth_codec_roundtrip_is_millimetre_exact() -> None:
    d = torch.rand(2, 1, 8, 8) * 3
    d[0, 0, 0, 0] = 0.0
    back = decode_depth(encode_depth(d))
    assert back.dtype == torch.float32
    assert (back - d).abs().max() <= 0.0005 + 1e-6
    assert back[0, 0, 0, 0] == 0.0  # a hole stays a hole
    mm = encode_depth(d)
    assert torch.equal(encode_depth(decode_depth(mm)), mm)  # stored values are a fixed point


def test_roundtrip_ted_layout(clean: Path) -> None:
    ds = open_dataset(clean, verify="full")
    assert ds.num_episodes == 6 and ds.num_steps == sum(e["length"] for e in ds.manifest["episodes"])
    td = ds.data
    assert td.get(keys.rgb("front")).dtype == torch.uint8
    assert td.get(keys.depth("wrist")).dtype == torch.uint16
    assert td.get(("next", keys.DONE)).dtype == torch.bool
    # every episode ends with next.done, and only there
    starts, lengths = ds.episode_bounds()
    done = td.get(("next", keys.DONE)).squeeze(-1)
    assert done.sum() == ds.num_episodes and bool(done[starts + lengths - 1].all())
    # the stored step t+1 observation is the root of row t+1 (observations stored once)
    ro = synthetic_rollout(20, size=16, seed=0)
    ep0 = ds.episode(0)
    assert torch.equal(ep0.get(keys.rgb("front")), ro.get(keys.rgb("front")))
    assert torch.allclose(ep0.get(keys.depth("front")), ro.get(keys.depth("front")), atol=6e-4)
    assert torch.equal(ds.final.get(keys.rgb("front"))[0], ro.get(("next", *keys.rgb("front")))[-1])
    assert ds.instructions == ["do thing 0", "do thing 1"]
    assert ds.episode_tasks().tolist() == [0, 0, 0, 1, 1, 1]


def test_readable_by_plain_tensordict_and_torchrl_storage(clean: Path) -> None:
    td = TensorDict.load_memmap(clean / "data", allow_pickle=False)
    assert td.batch_size[0] == open_dataset(clean).num_steps
    rb = TensorDictReplayBuffer(storage=TensorStorage(td), batch_size=5)
    assert rb.sample().get(keys.rgb("front")).shape == (5, 3, 16, 16)
    # torch has no index_put for uint16: copying into a LazyMemmapStorage goes through decoded depth
    lazy = LazyMemmapStorage(td.shape[0], scratch_dir=clean.parent / "scratch")
    rb2 = TensorDictReplayBuffer(storage=lazy, batch_size=4)
    rb2.extend(DecodeFrames()(td[:10].clone()))
    assert rb2.sample().get(keys.depth("front")).dtype == torch.float32


def test_manifest_records_what_the_issue_asks(clean: Path) -> None:
    man = json.loads((clean / "manifest.json").read_text())
    for field in ("cameras", "depth", "image_orientation", "packages", "seed", "episodes", "arrays", "tasks"):
        assert field in man
    cam = man["cameras"]["front"]
    assert {"intrinsics", "extrinsics", "near", "far"} <= set(cam)
    assert man["depth"]["units"] == "mm"
    assert all("sha256" in a and "bytes" in a for a in man["arrays"].values())
    assert all({"length", "success"} <= set(e) for e in man["episodes"])
    assert {"torch", "torchrl", "tensordict"} <= set(man["packages"])


def test_truncated_array_is_named(clean: Path, tmp_path: Path) -> None:
    ds = _copy(clean, tmp_path)
    f = ds / "data" / "rgb" / "front.memmap"
    f.write_bytes(f.read_bytes()[:-100])
    with pytest.raises(DatasetError, match=r"front\.memmap.*truncated"):
        open_dataset(ds)


def test_corrupted_array_fails_checksum(clean: Path, tmp_path: Path) -> None:
    ds = _copy(clean, tmp_path)
    f = ds / "data" / "depth" / "wrist.memmap"
    raw = bytearray(f.read_bytes())
    raw[100] ^= 0xFF
    f.write_bytes(bytes(raw))
    open_dataset(ds, verify="size")  # same size: only the checksum can see it
    with pytest.raises(DatasetError, match=r"wrist\.memmap.*checksum"):
        open_dataset(ds, verify="full")


def test_missing_key_is_named(clean: Path, tmp_path: Path) -> None:
    ds = _copy(clean, tmp_path)
    (ds / "data" / "action.memmap").unlink()
    with pytest.raises(DatasetError, match=r"action\.memmap.*missing"):
        open_dataset(ds)


def test_manifest_not_matching_arrays(clean: Path, tmp_path: Path) -> None:
    ds = _copy(clean, tmp_path)
    man = json.loads((ds / "manifest.json").read_text())
    man["episodes"][0]["length"] += 1
    man["episodes"][1]["length"] -= 1
    (ds / "manifest.json").write_text(json.dumps(man))
    with pytest.raises(DatasetError, match="episode"):
        open_dataset(ds)
    man = json.loads((clean / "manifest.json").read_text())
    man["arrays"]["data:proprio"]["shape"] = [man["num_steps"], 99]
    (ds / "manifest.json").write_text(json.dumps(man))
    with pytest.raises(DatasetError, match="proprio"):
        open_dataset(ds)


def test_incompatible_version_and_not_a_dataset(clean: Path, tmp_path: Path) -> None:
    ds = _copy(clean, tmp_path)
    man = json.loads((ds / "manifest.json").read_text())
    man["format_version"] = 99
    (ds / "manifest.json").write_text(json.dumps(man))
    with pytest.raises(DatasetError, match="version 99 is incompatible"):
        open_dataset(ds)
    (ds / "manifest.json").unlink()
    with pytest.raises(DatasetError, match="not a di2 dataset"):
        open_dataset(ds)
    (ds / "manifest.json").write_text("{broken")
    with pytest.raises(DatasetError, match="not valid JSON"):
        open_dataset(ds)


def test_existing_dataset_is_never_overwritten(clean: Path) -> None:
    steps, final = episode_to_steps(synthetic_rollout(5), keys.CAMERAS, task_index=0)
    before = (clean / "manifest.json").read_bytes()
    with pytest.raises(FileExistsError, match="refusing to overwrite"):
        write_dataset(clean, [(steps, final, {"task_index": 0})], tasks=[{"index": 0, "name": "x", "instruction": "x"}],
                      cameras=synthetic_cameras(16), extra={})
    assert (clean / "manifest.json").read_bytes() == before


def test_mismatched_episode_schema_is_named(tmp_path: Path) -> None:
    a = episode_to_steps(synthetic_rollout(5, size=16), keys.CAMERAS, task_index=0)
    b = episode_to_steps(synthetic_rollout(5, size=8), keys.CAMERAS, task_index=0)
    with pytest.raises(DatasetError, match="episode 1"):
        write_dataset(tmp_path / "x", [(*a, {"task_index": 0}), (*b, {"task_index": 0})],
                      tasks=[{"index": 0, "name": "x", "instruction": "x"}], cameras=synthetic_cameras(16), extra={})
    assert not (tmp_path / "x" / "manifest.json").exists()
