"""Stock readers and the compressed layouts: TensorDict.load_memmap reads a raw dataset's data/; on a zstd (or zlib)
one it fails with a message naming `di2 convert --layout raw`, instead of returning the steps without their images.
The project's reader reads both, the same."""

from __future__ import annotations

import pytest
from tensordict import TensorDict

from di2_trl.cli import main
from di2_trl.data.combine import combine_datasets
from di2_trl.data.storage import open_dataset
from di2_trl.data.synthetic import make_synthetic_dataset


@pytest.fixture(scope="module")
def raw(tmp_path_factory):
    return make_synthetic_dataset(tmp_path_factory.mktemp("zstd") / "raw", episodes_per_task=1, tasks=2,
                                  lengths=(5, 7))


@pytest.mark.parametrize("layout", ["zstd", "zlib"])
def test_a_stock_load_of_a_compressed_dataset_names_the_conversion(raw, tmp_path, layout):
    comp = combine_datasets([raw], tmp_path / layout, layout=layout).root
    with pytest.raises(Exception, match=rf"compressed \({layout}.*di2 convert DATASET_DIR --out NEW_DIR --layout raw"):
        TensorDict.load_memmap(comp / "data", allow_pickle=False)
    # the project's reader: the same rows, images included, as the raw dataset's
    a, b = open_dataset(raw, verify="full"), open_dataset(comp, verify="full")
    assert b.layout == layout and b.data.batch_size == a.data.batch_size
    assert (a.rows(slice(0, a.num_steps)) == b.rows(slice(0, b.num_steps))).all()


def test_the_converted_dataset_loads_with_stock_tensordict(raw, tmp_path):
    comp = combine_datasets([raw], tmp_path / "zstd", layout="zstd").root
    assert main(["convert", str(comp), "--out", str(tmp_path / "back"), "--layout", "raw"]) == 0
    td = TensorDict.load_memmap(tmp_path / "back" / "data", allow_pickle=False)
    ref = TensorDict.load_memmap(raw / "data", allow_pickle=False)
    assert set(td.keys(True, True)) == set(ref.keys(True, True)) and ("rgb", "front") in td.keys(True, True)
    assert (td == ref).all()
