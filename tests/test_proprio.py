"""head.use_proprio done properly: selection, min/max normalisation from the data, whole-vector dropout."""

from __future__ import annotations

import json

import pytest
import torch

from di2_trl import keys
from di2_trl.checkpoint import load_checkpoint
from di2_trl.config import ConfigError
from di2_trl.data.storage import column_stats, open_dataset
from di2_trl.data.synthetic import make_synthetic_dataset
from di2_trl.modules.config import PROPRIO_EE_GRIPPER, HeadConfig, tiny_config
from di2_trl.modules.proprio import ProprioInput
from di2_trl.policies import build_policy, head_in_dim
from di2_trl.recipes.train_stage import run_stage
from tests._di2_batch import frame_batch, window_batch


def test_selection_and_normalisation_by_hand():
    m = ProprioInput(4, select=(0, 3), low=(0.0, -1.0), high=(2.0, 3.0)).eval()
    p = torch.tensor([[1.0, 9.0, 9.0, 3.0], [0.0, 9.0, 9.0, -1.0], [3.0, 0.0, 0.0, 0.0]])
    # dim 0: offset 1, scale 1; dim 3: offset 1, scale 2
    expected = torch.tensor([[0.0, 1.0], [-1.0, -1.0], [2.0, -0.5]])
    assert torch.equal(m(p), expected)


def test_zero_spread_maps_to_zero_never_inf():
    m = ProprioInput(2, low=(0.04, -1.0), high=(0.04, 1.0)).eval()  # a gripper that never moved in the data
    out = m(torch.tensor([[0.04, 0.5], [0.08, 0.5]]))
    assert torch.isfinite(out).all()
    torch.testing.assert_close(out, torch.tensor([[0.0, 0.5], [0.04, 0.5]]))


def test_bad_statistics_and_inputs_are_refused():
    with pytest.raises(ValueError, match="need 2 values each"):
        ProprioInput(4, select=(0, 1), low=(0.0,), high=(1.0,))
    with pytest.raises(ValueError, match="finite with low <= high"):
        ProprioInput(2, low=(0.0, float("nan")), high=(1.0, 1.0))
    with pytest.raises(ValueError, match="finite with low <= high"):
        ProprioInput(2, low=(1.0, 0.0), high=(0.0, 1.0))
    with pytest.raises(ValueError, match="head.proprio_dim = 15"):
        ProprioInput(15)(torch.zeros(3, 8))
    with pytest.raises(ValueError, match="proprio_low / head.proprio_high: 8 values"):
        HeadConfig(proprio_select=PROPRIO_EE_GRIPPER, proprio_low=(0.0,) * 15, proprio_high=(1.0,) * 15)
    with pytest.raises(ValueError, match="distinct indices"):
        HeadConfig(proprio_select=(0, 15))
    with pytest.raises(ConfigError, match="proprio_dropout"):
        HeadConfig.from_dict({"proprio_dropout": 1.0})


def test_dropout_rate_whole_vectors_and_eval_never_drops():
    m = ProprioInput(3, dropout=0.25)
    x = torch.rand(40_000, 3) + 1.0  # never zero on its own
    torch.manual_seed(0)
    out = m.train()(x)
    dropped = (out == 0).all(-1)
    assert ((out == 0).any(-1) == dropped).all()  # whole vectors, never single dims
    assert torch.equal(out[~dropped], x[~dropped])
    assert abs(dropped.float().mean().item() - 0.25) < 0.01  # 40k Bernoulli(0.25): std 0.002
    assert torch.equal(m.eval()(x), x)
    assert ProprioInput.from_config(HeadConfig(proprio_dropout=0.5), training=False).p == 0.0


def test_policy_with_proprio_options():
    cfg = tiny_config().replace(head={"use_proprio": True, "window": 4, "proprio_select": PROPRIO_EE_GRIPPER,
                                      "proprio_low": (-1.0,) * 8, "proprio_high": (3.0,) * 8,
                                      "proprio_dropout": 0.5})
    assert head_in_dim(cfg) == cfg.width + 8
    ch = build_policy("rgb", cfg)
    assert ch.modules["head"].in_dim == cfg.width + 8
    ch.train.train()
    torch.manual_seed(0)
    td = ch.train(window_batch(cfg, B=2, T=4))
    head_in = td.get(keys.HEAD_IN)[..., cfg.width:]
    want = (td.get(keys.PROPRIO)[..., :8] - 1.0) / 2.0
    kept = (head_in != 0).any(-1)
    assert kept.any() and (~kept).any()  # p = 0.5 over 8 frames, seeded
    torch.testing.assert_close(head_in[kept], want[kept])
    # deployment never drops, whatever the mode
    ch.deploy.train()
    f = ch.deploy(frame_batch(cfg, B=2, depth=False))
    torch.testing.assert_close(f.get(keys.PROPRIO_IN), (f.get(keys.PROPRIO)[..., :8] - 1.0) / 2.0)


def test_dataset_records_proprio_stats_and_older_datasets_compute_them(tmp_path):
    root = make_synthetic_dataset(tmp_path / "d", episodes_per_task=2, tasks=1, size=16)
    ds = open_dataset(root)
    recorded = ds.manifest["proprio_stats"]
    column = ds.data.get(keys.PROPRIO).double()
    assert recorded["min"] == column.amin(0).tolist() and recorded["max"] == column.amax(0).tolist()
    assert len(recorded["mean"]) == len(recorded["std"]) == column.shape[-1]
    man = json.loads((root / "manifest.json").read_text())
    del man["proprio_stats"]  # a dataset collected before the key
    (root / "manifest.json").write_text(json.dumps(man))
    assert open_dataset(root).proprio_stats() == column_stats(column)
    with pytest.raises(ValueError, match=r"non-empty \[N, P\]"):
        column_stats(torch.zeros(0, 3))


@pytest.mark.slow
def test_tiny_pretrain_normalises_the_proprio_from_the_data(tmp_path):
    from tests.test_recipes import tiny_run

    data = make_synthetic_dataset(tmp_path / "d", episodes_per_task=2, tasks=2, size=16)
    model = tiny_config().replace(head={"use_proprio": True, "window": 4, "hidden": 32, "layers": 1,
                                        "proprio_select": PROPRIO_EE_GRIPPER, "proprio_normalize": True,
                                        "proprio_dropout": 0.3}, codebook={"num_codes": 16})
    out = run_stage(tiny_run(data, tmp_path / "pre", model=model.to_dict()))
    head = load_checkpoint(out).cfg.head
    stats = open_dataset(data).proprio_stats()
    assert list(head.proprio_low) == stats["min"][:8] and list(head.proprio_high) == stats["max"][:8]
    assert head.proprio_dropout == 0.3
    # normalising the proprio of a head trained on raw proprio is refused
    raw = run_stage(tiny_run(data, tmp_path / "raw", train={"steps": 2}))
    with pytest.raises(ConfigError, match="unnormalised proprio"):
        run_stage(tiny_run(data, tmp_path / "ft", stage="baseline", init_from=str(raw),
                           model_overrides=["head.proprio_normalize=true"]))
