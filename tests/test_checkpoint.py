"""Checkpoints: safetensors + JSON round-trip, clear mismatch errors, no pickle."""

from __future__ import annotations

import json

import pytest
import torch

from di2_trl import keys
from di2_trl.checkpoint import (
    HEADER,
    WEIGHTS,
    CheckpointError,
    load_checkpoint,
    load_weights,
    read_header,
    save_checkpoint,
)
from di2_trl.modules import tiny_config
from di2_trl.policies import build_policy
from tests._di2_batch import frame_batch, window_batch

CFG = tiny_config()


def test_roundtrip_same_outputs(tmp_path):
    torch.manual_seed(0)
    ch = build_policy("di2", CFG)
    ch.train.train()
    ch.train(window_batch(CFG, 2, 4))  # move the codebook usage buffer off zero
    save_checkpoint(tmp_path / "ck", ch, extra={"stage": "codebook"})
    header = read_header(tmp_path / "ck")
    assert header["variant"] == "di2" and header["format_version"] == 1 and header["extra"]["stage"] == "codebook"
    assert (tmp_path / "ck" / WEIGHTS).read_bytes()[8:9] == b"{"  # safetensors: length + JSON, no pickle
    ch2 = load_checkpoint(tmp_path / "ck")
    torch.testing.assert_close(ch2.modules["codebook"].usage, ch.modules["codebook"].usage)
    ch.deploy.eval()
    ch2.deploy.eval()
    f = frame_batch(CFG, 1, depth=False)
    torch.testing.assert_close(ch.deploy(f.clone())[keys.ACTION], ch2.deploy(f.clone())[keys.ACTION])
    fresh = build_policy("di2", CFG)
    load_weights(fresh, tmp_path / "ck")
    torch.testing.assert_close(fresh.modules["head"].lstm.weight_hh_l0, ch.modules["head"].lstm.weight_hh_l0)


def test_mismatch_errors_list_differences(tmp_path):
    ch = build_policy("rgb", CFG)
    save_checkpoint(tmp_path / "ck", ch)
    with pytest.raises(CheckpointError, match="variant: checkpoint 'rgb' != requested 'di2'"):
        load_checkpoint(tmp_path / "ck", variant="di2")
    other = CFG.replace(width=48)
    with pytest.raises(CheckpointError, match=r"config width: 32 != 48"):
        load_checkpoint(tmp_path / "ck", cfg=other)
    with pytest.raises(CheckpointError, match="variant"):
        load_weights(build_policy("rgbd", CFG), tmp_path / "ck")


def test_corrupt_or_missing(tmp_path):
    with pytest.raises(CheckpointError, match="not found"):
        load_checkpoint(tmp_path / "none")
    ch = build_policy("rgb", CFG)
    save_checkpoint(tmp_path / "ck", ch)
    w = tmp_path / "ck" / WEIGHTS
    w.write_bytes(w.read_bytes()[:-10])
    with pytest.raises(CheckpointError, match="checksum"):
        load_checkpoint(tmp_path / "ck")
    h = tmp_path / "ck" / HEADER
    data = json.loads(h.read_text())
    data["format_version"] = 99
    h.write_text(json.dumps(data))
    with pytest.raises(CheckpointError, match="format_version 99"):
        load_checkpoint(tmp_path / "ck")


def test_cache_trained_checkpoint_loads_into_image_policy(tmp_path):
    ch = build_policy("rgb", CFG, from_cache=True)
    save_checkpoint(tmp_path / "ck", ch)
    ch2 = load_checkpoint(tmp_path / "ck", from_cache=False)
    assert "vit" in ch2.modules
    torch.testing.assert_close(ch2.modules["head"].lstm.weight_ih_l0, ch.modules["head"].lstm.weight_ih_l0)
