"""Random-shift augmentation: the shift formula against pad-and-crop, RGB and depth moving together,
training-only, refused on cached features, and restored exactly on resume."""

from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F
from tensordict import TensorDict

from di2_trl import keys
from di2_trl.data.storage import open_dataset
from di2_trl.data.synthetic import make_synthetic_dataset
from di2_trl.data.transforms import RandomShift, shift_images
from di2_trl.data.windows import WindowConfig, make_window_buffer, make_window_buffers
from di2_trl.recipes.data import load_sampler_state, sampler_state


@pytest.fixture(scope="module")
def ds(tmp_path_factory: pytest.TempPathFactory):
    return open_dataset(make_synthetic_dataset(tmp_path_factory.mktemp("aug") / "d", episodes_per_task=4, tasks=1,
                                               size=16))


def test_shift_equals_replicate_pad_then_crop() -> None:
    g = torch.Generator().manual_seed(0)
    x = torch.rand(5, 3, 12, 10, generator=g)
    pad = 3
    dx, dy = torch.randint(0, 2 * pad + 1, (5,), generator=g), torch.randint(0, 2 * pad + 1, (5,), generator=g)
    padded = F.pad(x, (pad, pad, pad, pad), mode="replicate")
    want = torch.stack([padded[i, :, dy[i]:dy[i] + 12, dx[i]:dx[i] + 10] for i in range(5)])
    torch.testing.assert_close(shift_images(x, dx, dy, pad), want, rtol=0, atol=0)
    centre = torch.full((5,), pad)
    assert torch.equal(shift_images(x, centre, centre, pad), x)  # offset (pad, pad) moves nothing
    u8 = (x * 255).to(torch.uint8)
    assert torch.equal(shift_images(u8, dx, dy, pad), (want * 255).to(torch.uint8))  # any dtype


def test_rgb_and_depth_move_together_and_frames_independently() -> None:
    rgb = torch.rand(4, 6, 3, 16, 16)
    td = TensorDict({keys.rgb("front"): rgb.clone(), keys.depth("front"): rgb[:, :, :1].clone()}, [4, 6])
    out = RandomShift({"front": 4}, seed=1)(td)
    assert torch.equal(out.get(keys.depth("front")), out.get(keys.rgb("front"))[:, :, :1])
    moved = [not torch.equal(out.get(keys.rgb("front"))[b, t], rgb[b, t]) for b in range(4) for t in range(6)]
    assert sum(moved) >= 18  # 24 frames, each its own offset (identity with probability 1/81)


def test_training_only_and_not_on_cached_features(ds) -> None:
    cfg = WindowConfig(window=4, batch_size=2, val_fraction=0.25, random_shift={"front": 2})
    train, val = make_window_buffers(ds, cfg)
    assert "RandomShift" in repr(train._transform) and "RandomShift" not in repr(val._transform)
    feats = TensorDict({"f": torch.zeros(ds.num_steps, 3)}, [ds.num_steps])
    with pytest.raises(ValueError, match="random_shift .* needs images"):
        make_window_buffer(ds, cfg=cfg, features=feats)
    with pytest.raises(ValueError, match="random_shift takes"):
        WindowConfig(random_shift={"top": 3})


def test_resume_restores_the_shift_rng(ds) -> None:
    cfg = WindowConfig(window=4, batch_size=2, random_shift={"front": 3, "wrist": 1}, depth_noise=0.5)
    a = make_window_buffer(ds, cfg=cfg)
    a.sample()
    state = sampler_state(a)
    assert len(state["transforms"]) == 2  # the shift and the depth noise
    want = a.sample()
    b = make_window_buffer(ds, cfg=cfg)
    load_sampler_state(b, state)
    got = b.sample()
    for k in (keys.rgb("front"), keys.rgb("wrist"), keys.depth("front")):
        assert torch.equal(got.get(k), want.get(k))
