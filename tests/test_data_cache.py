"""Frozen-feature cache with a small real conv encoder (a TensorDictModule built here)."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch
from tensordict.nn import TensorDictModule
from torch import nn

from di2_trl import keys
from di2_trl.data.cache import FeatureCacheMissing, build_feature_cache, encoder_key, load_feature_cache
from di2_trl.data.manifest import DatasetError
from di2_trl.data.storage import Dataset, open_dataset
from di2_trl.data.synthetic import make_synthetic_dataset
from di2_trl.data.transforms import DecodeFrames
from di2_trl.data.windows import WindowConfig, make_window_buffer


class ConvPatches(nn.Module):
    """4x4 patches -> 8-d tokens: [..., C, 16, 16] -> [..., 16, 8] (same weights for RGB and depth)."""

    def __init__(self) -> None:
        super().__init__()
        self.rgb = nn.Conv2d(3, 8, 4, 4)
        self.depth = nn.Conv2d(1, 8, 4, 4)

    def forward(self, rf: torch.Tensor, rw: torch.Tensor, df: torch.Tensor, dw: torch.Tensor) -> tuple:
        def tok(conv: nn.Module, x: torch.Tensor) -> torch.Tensor:
            lead = x.shape[:-3]
            y = conv(x.reshape(-1, *x.shape[-3:])).flatten(2).transpose(1, 2)
            return y.reshape(*lead, *y.shape[1:])

        return tok(self.rgb, rf), tok(self.rgb, rw), tok(self.depth, df), tok(self.depth, dw)


def make_encoder(seed: int = 0) -> TensorDictModule:
    torch.manual_seed(seed)
    cams = keys.CAMERAS
    return TensorDictModule(
        ConvPatches().eval(),
        in_keys=[keys.rgb(c) for c in cams] + [keys.depth(c) for c in cams],
        out_keys=[keys.vit_rgb(c) for c in cams] + [keys.vit_depth(c) for c in cams],
    )


@pytest.fixture()
def ds(tmp_path: Path) -> Dataset:
    return open_dataset(make_synthetic_dataset(tmp_path / "ds"))


def test_cache_matches_the_encoder_and_feeds_the_buffer(ds: Dataset) -> None:
    enc = make_encoder()
    path = build_feature_cache(ds, enc, batch_size=7, progress=False)
    assert path.parent == ds.root / "cache"
    feats = load_feature_cache(ds, enc, verify=True)
    assert feats.shape[0] == ds.num_steps
    assert feats.get(keys.vit_rgb("front")).dtype == torch.float16
    assert feats.get(keys.vit_depth("wrist")).shape == (ds.num_steps, 16, 8)
    with torch.no_grad():
        ref = enc(DecodeFrames()(ds.data[10:13].clone()))
    assert torch.allclose(feats.get(keys.vit_rgb("wrist"))[10:13].float(), ref.get(keys.vit_rgb("wrist")), atol=2e-3)
    # training reads the cache instead of images
    rb = make_window_buffer(ds, cfg=WindowConfig(batch_size=4), features=feats)
    b = rb.sample()
    assert b.get(keys.vit_rgb("front")).shape == (4, 12, 16, 8)
    assert keys.rgb("front") not in b.keys(True) and keys.depth("front") not in b.keys(True)
    i = b.get("index")
    assert torch.equal(b.get(keys.vit_depth("front")), feats.get(keys.vit_depth("front"))[i])
    assert b.get(keys.ACTION).shape == (4, 12, 7) and b.get(keys.MASK).shape == (4, 12)
    # building again reuses it
    assert build_feature_cache(ds, enc, progress=False) == path


def test_changed_encoder_invalidates_the_cache(ds: Dataset) -> None:
    enc = make_encoder()
    build_feature_cache(ds, enc, progress=False)
    other = make_encoder(seed=1)  # same architecture, other weights
    assert encoder_key(other) != encoder_key(enc)
    with pytest.raises(FeatureCacheMissing, match="no feature cache for this encoder"):
        load_feature_cache(ds, other)
    with torch.no_grad():
        enc.module.rgb.weight.add_(1e-3)  # fine-tuned in place: a new key
    with pytest.raises(FeatureCacheMissing):
        load_feature_cache(ds, enc)


def test_damaged_cache_is_named(ds: Dataset) -> None:
    enc = make_encoder()
    path = build_feature_cache(ds, enc, progress=False)
    f = path / "features" / "features" / "vit_rgb" / "front.memmap"
    f.write_bytes(f.read_bytes()[:-10])
    with pytest.raises(DatasetError, match=r"front\.memmap.*truncated"):
        load_feature_cache(ds, enc)


def test_sequential_encoder_stores_only_its_final_outputs(ds: Dataset) -> None:
    from tensordict.nn import TensorDictSequential

    norm = TensorDictModule(lambda x: x * 2 - 1, in_keys=[keys.rgb("front")], out_keys=[keys.rgb_in("front")])
    conv = TensorDictModule(nn.Conv2d(3, 4, 4, 4), in_keys=[keys.rgb_in("front")], out_keys=[keys.vit_rgb("front")])
    enc = TensorDictSequential(norm, conv)
    build_feature_cache(ds, enc, progress=False)
    feats = load_feature_cache(ds, enc)
    assert set(feats.keys(True, True)) == {keys.vit_rgb("front")}


@pytest.mark.parametrize("overlap", [True, False])
def test_the_read_ahead_thread_changes_nothing(tmp_path: Path, overlap: bool) -> None:
    """With or without the thread that reads the next batch while the encoder runs (on by default on an
    accelerator only), the same features, batch by batch, including a last partial batch."""
    ds = open_dataset(make_synthetic_dataset(tmp_path / "ds"))
    enc = make_encoder()
    build_feature_cache(ds, enc, batch_size=7, progress=False, overlap=overlap)
    feats = load_feature_cache(ds, enc)
    with torch.no_grad():
        ref = enc(DecodeFrames()(ds.data[:].clone()))
    for k in (keys.vit_rgb("front"), keys.vit_depth("wrist")):
        assert torch.allclose(feats.get(k).float(), ref.get(k), atol=2e-3), k
