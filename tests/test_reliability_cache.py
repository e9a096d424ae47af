"""The feature cache is verified like its dataset (issue 33 item 2): overwriting its values with finite
numbers trained with exit 0; now sizes are checked on every open, every sha256 and value on the first use
after a build, whenever a file changed, and with `di2 info --verify full`; a mismatch names the file and
says how to rebuild."""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import pytest
import torch

from di2_trl.cli import main
from di2_trl.data.cache import CACHE_INFO, VERIFIED, build_feature_cache, load_feature_cache
from di2_trl.data.manifest import DatasetError
from di2_trl.data.storage import open_dataset
from di2_trl.data.synthetic import make_synthetic_dataset
from tests.test_data_cache import make_encoder


@pytest.fixture()
def built(tmp_path: Path):  # noqa: ANN201
    open_dataset(make_synthetic_dataset(tmp_path / "ds"))  # its full verification, remembered
    ds = open_dataset(tmp_path / "ds")
    assert not ds.fully_verified  # so the cache's own record decides
    enc = make_encoder()
    path = build_feature_cache(ds, enc, batch_size=16, progress=False)
    return ds, enc, path


def _one_array(path: Path) -> tuple[Path, dict]:
    info = json.loads((path / CACHE_INFO).read_text())
    entry = next(iter(info["arrays"].values()))
    return path / entry["file"], entry


def _overwrite(file: Path, entry: dict, value: float, keep_mtime: bool = False) -> None:
    st = file.stat()
    arr = np.memmap(file, dtype=entry["dtype"], mode="r+", shape=tuple(entry["shape"]))
    arr[3] = value
    arr.flush()
    del arr
    if keep_mtime:
        os.utime(file, ns=(st.st_atime_ns, st.st_mtime_ns))


def test_first_use_after_a_build_checks_every_checksum(built) -> None:
    ds, enc, path = built
    assert not (path / VERIFIED).exists()
    file, entry = _one_array(path)
    _overwrite(file, entry, 0.25)  # finite, wrong
    with pytest.raises(DatasetError, match=rf"{file}: key .* fails its sha256 checksum .*rm -r {path}"):
        load_feature_cache(ds, enc)


def test_a_cache_changed_after_its_verification_is_verified_again(built) -> None:
    ds, enc, path = built
    load_feature_cache(ds, enc)
    assert (path / VERIFIED).is_file()  # verified once: later opens check sizes
    file, entry = _one_array(path)
    _overwrite(file, entry, 0.5)
    with pytest.raises(DatasetError, match="fails its sha256 checksum"):
        load_feature_cache(ds, enc)


def test_bytes_changed_with_the_mtime_restored_are_found_by_a_full_verification(built, capsys) -> None:
    ds, enc, path = built
    load_feature_cache(ds, enc)
    file, entry = _one_array(path)
    _overwrite(file, entry, 0.75, keep_mtime=True)
    load_feature_cache(ds, enc)  # the documented limit: size and mtime unchanged
    with pytest.raises(DatasetError, match="fails its sha256 checksum"):
        load_feature_cache(ds, enc, verify="full")
    with pytest.raises(DatasetError, match="fails its sha256 checksum"):
        load_feature_cache(open_dataset(ds.root, verify="full"), enc)  # the dataset's level decides
    assert main(["info", str(ds.root), "--verify", "full"]) == 2
    err = capsys.readouterr().err
    assert f"{file}: key" in err and "rebuild the feature cache" in err and "Traceback" not in err


def test_a_truncated_cache_is_refused_on_every_open(built, capsys) -> None:
    ds, enc, path = built
    load_feature_cache(ds, enc)
    file, _ = _one_array(path)
    with open(file, "r+b") as fh:
        fh.truncate(file.stat().st_size - 2)
    with pytest.raises(DatasetError, match=rf"{file}: key .* bytes, the manifest says"):
        load_feature_cache(ds, enc, verify="size")
    assert main(["info", str(ds.root), "--verify", "size"]) == 2
    assert "rebuild the feature cache" in capsys.readouterr().err


def test_non_finite_cached_features_are_refused(built) -> None:
    ds, enc, path = built
    file, entry = _one_array(path)
    _overwrite(file, entry, float("nan"))
    info = json.loads((path / CACHE_INFO).read_text())
    from di2_trl.io import sha256_file

    next(iter(info["arrays"].values()))["sha256"] = sha256_file(file)
    (path / CACHE_INFO).write_text(json.dumps(info))
    with pytest.raises(DatasetError, match=r"holds NaN/inf at episode 0 step 3"):
        load_feature_cache(ds, enc)


def test_an_encoder_giving_nan_writes_no_cache(tmp_path: Path) -> None:
    ds = open_dataset(make_synthetic_dataset(tmp_path / "ds"))
    enc = make_encoder()
    with torch.no_grad():
        enc.module.rgb.bias.fill_(float("inf"))
    with pytest.raises(DatasetError, match=r"gives NaN/inf for key 'features.vit_rgb.front' at episode 0 step 0"):
        build_feature_cache(ds, enc, batch_size=16, progress=False)
    assert not [p for p in (ds.root / "cache").glob("*") if (p / CACHE_INFO).exists()]
