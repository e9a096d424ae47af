"""History-window replay buffer, splits and buffer-side transforms on a synthetic dataset."""

from __future__ import annotations

import pytest
import torch

from di2_trl import keys
from di2_trl.data.storage import Dataset, open_dataset
from di2_trl.data.synthetic import make_synthetic_dataset
from di2_trl.data.windows import WindowConfig, make_window_buffer, make_window_buffers, split_episodes, window_table


@pytest.fixture(scope="module")
def ds(tmp_path_factory: pytest.TempPathFactory) -> Dataset:
    root = make_synthetic_dataset(tmp_path_factory.mktemp("win") / "ds", episodes_per_task=4, lengths=(20, 9, 31, 12))
    return open_dataset(root)


def test_batch_keys_shapes_and_dtypes(ds: Dataset) -> None:
    rb = make_window_buffer(ds, cfg=WindowConfig(batch_size=5))
    b = rb.sample()
    assert b.batch_size == (5, 12)
    assert b.get(keys.rgb("front")).shape == (5, 12, 3, 16, 16) and b.get(keys.rgb("front")).dtype == torch.float32
    assert 0.0 <= float(b.get(keys.rgb("wrist")).min()) and float(b.get(keys.rgb("wrist")).max()) <= 1.0
    assert b.get(keys.depth("front")).shape == (5, 12, 1, 16, 16) and b.get(keys.depth("front")).dtype == torch.float32
    assert b.get(keys.ACTION).shape == (5, 12, 7)
    assert b.get(keys.MASK).shape == (5, 12) and b.get(keys.MASK).dtype == torch.bool
    instr = b.get(keys.INSTRUCTION).tolist()
    assert len(instr) == 5 and len(instr[0]) == 12 and instr[0][0] in ds.instructions
    assert [row[0] for row in instr] == [ds.instructions[t] for t in b.get(keys.TASK_INDEX)[:, 0].tolist()]
    assert b.get(("next", keys.DONE)).shape == (5, 12, 1)


def test_windows_are_consecutive_steps_of_one_episode_with_start_padding(ds: Dataset) -> None:
    rb = make_window_buffer(ds, cfg=WindowConfig(batch_size=64, sample_seed=3))
    b = rb.sample()
    ep = b.get(keys.EPISODE)
    assert bool((ep == ep[:, :1]).all())  # never crosses episodes
    step = b.get(keys.STEP).squeeze(-1)
    mask = b.get(keys.MASK)
    for i in range(64):
        m = mask[i]
        n_pad = int((~m).sum())
        assert bool(m[n_pad:].all())  # padding only at the start
        real = step[i, n_pad:]
        assert torch.equal(real, torch.arange(int(real[0]), int(real[0]) + len(real)))
        if n_pad:
            assert int(real[0]) == 0 and bool((step[i, :n_pad] == 0).all())  # padded with the first frame
    # the step number is also painted into the image: the frames are the right ones
    assert torch.equal((b.get(keys.rgb("front"))[..., 0, 0, 0] * 255).round().long(), step % 256)


def test_window_starts_follow_the_release_stride() -> None:
    one = (torch.tensor([0]), torch.tensor([20]), [0])
    idx, mask = window_table(*one, WindowConfig(window=12, stride=6, pad=11))
    assert idx[:, 0].tolist() == [0, 0, 6, 8]  # starts -6 (padded), 0, 6, and the last window (8)
    assert idx[:, -1].tolist() == [5, 11, 17, 19]
    assert (~mask).sum(1).tolist() == [6, 0, 0, 0]
    # the release: range(0, L - T, 6)
    idx, mask = window_table(*one, WindowConfig(pad=0, include_last=False))
    assert idx[:, 0].tolist() == list(range(0, 20 - 12, 6)) and bool(mask.all())
    # an episode shorter than a window still gives one (padded) window
    idx, mask = window_table(torch.tensor([0]), torch.tensor([5]), [0], WindowConfig(pad=0, include_last=False))
    assert idx.tolist() == [[0] * 8 + [1, 2, 3, 4]] and (~mask).sum().item() == 7


def test_split_by_episode_is_disjoint_per_task_and_deterministic(ds: Dataset) -> None:
    train, val = split_episodes(ds, 0.25, seed=1)
    assert not set(train) & set(val) and sorted(train + val) == list(range(ds.num_episodes))
    tasks = ds.episode_tasks()
    assert sorted(tasks[val].tolist()) == [0, 1]  # one per task
    assert split_episodes(ds, 0.25, seed=1) == (train, val)
    tr, va = make_window_buffers(ds, WindowConfig(val_fraction=0.25, split_seed=1, batch_size=16))
    assert set(tr.sample().get(keys.EPISODE)[:, 0].tolist()) <= set(train)
    assert va is not None and set(va.sample().get(keys.EPISODE)[:, 0].tolist()) <= set(val)


def test_sampling_is_reproducible(ds: Dataset) -> None:
    a = make_window_buffer(ds, cfg=WindowConfig(batch_size=8, sample_seed=5)).sample()
    b = make_window_buffer(ds, cfg=WindowConfig(batch_size=8, sample_seed=5)).sample()
    assert torch.equal(a.get("index"), b.get("index"))


def test_depth_preprocess_and_noise_on_the_buffer_side(ds: Dataset) -> None:
    b = make_window_buffer(ds, cfg=WindowConfig(batch_size=4, depth_preprocess=True)).sample()
    x = b.get(keys.depth_in("front"))
    assert x.shape == (4, 12, 3, 16, 16)
    d = b.get(keys.depth("front"))
    expect = ((d.clamp(0.01, 5.0) / 5.0) - 0.48145466) / 0.26862954
    assert torch.allclose(x[..., 0:1, :, :], expect, atol=1e-5)
    noisy = make_window_buffer(ds, cfg=WindowConfig(batch_size=4, depth_noise=1.0, sample_seed=0)).sample()
    clean = make_window_buffer(ds, cfg=WindowConfig(batch_size=4, sample_seed=0)).sample()
    assert torch.equal(noisy.get("index"), clean.get("index"))
    assert not torch.equal(noisy.get(keys.depth("front")), clean.get(keys.depth("front")))
    assert ds.data.get(keys.depth("front")).dtype == torch.uint16  # on disk: untouched


def test_sequential_validation_pass_covers_every_window(ds: Dataset) -> None:
    rb = make_window_buffer(ds, [0, 1], WindowConfig(batch_size=3), shuffle=False)
    seen = torch.cat([rb.sample().get("index")[:, -1] for _ in range((rb.num_windows + 2) // 3)])
    idx, _ = window_table(*ds.episode_bounds(), [0, 1], WindowConfig())
    assert set(seen.tolist()) == set(idx[:, -1].tolist())


def test_uint8_rgb_and_prefetch_options(ds: Dataset) -> None:
    rb = make_window_buffer(ds, cfg=WindowConfig(batch_size=4, rgb_float=False, prefetch=2))
    for _ in range(3):
        b = rb.sample()
        assert b.batch_size == (4, 12)
        assert b.get(keys.rgb("front")).dtype == torch.uint8 and b.get(keys.depth("front")).dtype == torch.float32


def test_rgb_only_windows_leave_depth_out(ds: Dataset) -> None:
    b = make_window_buffer(ds, cfg=WindowConfig(batch_size=2, rgb_float=False, depth=False)).sample()
    assert b.get(keys.rgb("wrist")).dtype == torch.uint8
    assert not [k for k in b.keys(True, True) if isinstance(k, tuple) and k[0] == keys.DEPTH]


def test_image_fed_recipes_sample_uint8_and_only_the_depth_they_read(ds: Dataset, tmp_path) -> None:
    from di2_trl.recipes.data import make_data
    from di2_trl.train.distributed import DistInfo
    from tests.test_recipes import tiny_run

    for variant, stage, depth in (("rgb", "pretrain", False), ("rgbd", "baseline", True)):
        cfg = tiny_run(ds.root, tmp_path / variant, stage=stage, variant=variant, use_cache=False)
        b = make_data(cfg, ds, None, DistInfo()).train.sample()
        assert b.get(keys.rgb("front")).dtype == torch.uint8
        assert (keys.depth("front") in b.keys(True)) == depth


def test_sampler_dumps_and_loads_its_order(ds: Dataset, tmp_path) -> None:
    """``ReplayBuffer.dumps``/``loads`` keep the sampler's generator and cursor (as JSON)."""
    cfg = WindowConfig(batch_size=3, sample_seed=5)
    a = make_window_buffer(ds, cfg=cfg)
    a.sample()
    a.sampler.dumps(tmp_path / "s")
    want = a.sample().get(keys.STEP)
    b = make_window_buffer(ds, cfg=cfg)
    b.sampler.loads(tmp_path / "s")
    assert torch.equal(b.sample().get(keys.STEP), want)
    other, _ = make_window_buffers(ds, WindowConfig(batch_size=3, val_fraction=0.5))  # fewer windows
    with pytest.raises(ValueError, match=r"window_sampler.json: saved for \d+ windows, this sampler has"):
        other.sampler.loads(tmp_path / "s")
