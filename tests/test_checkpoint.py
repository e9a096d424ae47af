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
    encode_tensors,
    load_checkpoint,
    load_into,
    read_header,
    read_weights,
    save_checkpoint,
    tensors_sha256,
)
from di2_trl.modules import tiny_config
from di2_trl.policies import UntrustedCodeError, build_policy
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
    load_into(fresh.modules, read_weights(tmp_path / "ck"), source=tmp_path / "ck", what="the model")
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
        load_into(build_policy("rgbd", CFG).modules, read_weights(tmp_path / "ck"), source=tmp_path / "ck",
                  what="variant 'rgbd'")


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


def test_import_path_in_a_checkpoint_is_refused_unless_trusted(tmp_path, monkeypatch, capsys):
    from di2_trl import policies
    from tests.helpers.untrusted import MODULE, marker_module, with_components

    marker = marker_module(tmp_path / "code", monkeypatch)
    ck = save_checkpoint(tmp_path / "ck", build_policy("rgb", CFG))
    bad = with_components(ck, tmp_path / "bad", {"head": "builtins:print", "fusion": f"{MODULE}:fusion"})

    def no_import(path):
        raise AssertionError(f"imported {path} without trust_code")

    with monkeypatch.context() as m:
        m.setattr(policies, "_import", no_import)
        with pytest.raises(UntrustedCodeError) as err:
            load_checkpoint(bad)
    msg = str(err.value)
    assert str(bad / HEADER) in msg and "components.head = 'builtins:print'" in msg
    assert f"components.fusion = '{MODULE}:fusion'" in msg and "trust_code=True" in msg
    assert not marker.exists() and capsys.readouterr().out == ""  # nothing imported, print never called
    # trusted: the paths are imported (builtins:print is called with the config and builds no module)
    with pytest.raises(TypeError, match="components.head = 'builtins:print' built a NoneType"):
        load_checkpoint(bad, trust_code=True)
    assert marker.exists() and "ModelConfig(" in capsys.readouterr().out
    good = with_components(ck, tmp_path / "good", {"head": f"{MODULE}:head"})
    with pytest.raises(UntrustedCodeError, match=f"components.head = '{MODULE}:head'"):
        load_checkpoint(good)
    ch = load_checkpoint(good, trust_code=True)
    torch.testing.assert_close(ch.modules["head"].lstm.weight_hh_l0, read_weights(ck)["head.lstm.weight_hh_l0"])
    # the mapping form {target: path, ...}: its target is an import path like any other
    mapped = with_components(ck, tmp_path / "mapped", {"head": {"target": f"{MODULE}:head"}})
    with pytest.raises(UntrustedCodeError, match=f"components.head = '{MODULE}:head'") as err:
        load_checkpoint(mapped)
    assert str(mapped / HEADER) in str(err.value)  # refused by the header check, before anything is built
    ch = load_checkpoint(mapped, trust_code=True)
    torch.testing.assert_close(ch.modules["head"].lstm.weight_hh_l0, read_weights(ck)["head.lstm.weight_hh_l0"])


def test_read_weights_verifies_and_names_the_file(tmp_path):
    from di2_trl.io import sha256_bytes
    from tests.helpers.untrusted import flip_byte

    ck = save_checkpoint(tmp_path / "ck", build_policy("rgb", CFG))
    header = read_header(ck)
    state = read_weights(ck)
    assert header["tensors_sha256"] == tensors_sha256(state)
    assert header["weights_sha256"] == sha256_bytes((ck / WEIGHTS).read_bytes())
    good = (ck / WEIGHTS).read_bytes()
    flip_byte(ck / WEIGHTS)  # still a valid safetensors file: only the checksum tells
    with pytest.raises(CheckpointError, match=f"{ck / WEIGHTS}: checksum does not match"):
        read_weights(ck)
    with pytest.raises(CheckpointError, match="checksum does not match"):
        load_into(build_policy("rgb", CFG).modules, read_weights(ck), source=ck, what="the model")
    # not safetensors at all (checksum made to match): a CheckpointError naming the file, no SafetensorError
    (ck / WEIGHTS).write_bytes(b"this is not a safetensors file")
    h = json.loads((ck / HEADER).read_text())
    (ck / HEADER).write_text(json.dumps({**h, "weights_sha256": sha256_bytes((ck / WEIGHTS).read_bytes())}))
    with pytest.raises(CheckpointError, match=f"{ck / WEIGHTS}: not a readable safetensors file"):
        read_weights(ck)
    # other tensors behind a matching file checksum: tensors_sha256 tells
    other = {k: v + 1 if v.is_floating_point() else v for k, v in state.items()}
    blob = encode_tensors(other)
    (ck / WEIGHTS).write_bytes(blob)
    (ck / HEADER).write_text(json.dumps({**h, "weights_sha256": sha256_bytes(blob)}))
    with pytest.raises(CheckpointError, match="tensors do not match the tensors_sha256"):
        load_checkpoint(ck)
    (ck / WEIGHTS).write_bytes(good)
    (ck / HEADER).write_text(json.dumps({k: v for k, v in h.items() if not k.endswith("sha256")}))
    with pytest.raises(CheckpointError, match="records no checksum"):
        read_weights(ck)


def test_a_weights_file_given_for_its_directory(tmp_path):
    ck = save_checkpoint(tmp_path / "ck", build_policy("rgb", CFG))
    for f in (ck / WEIGHTS, ck / HEADER):
        with pytest.raises(CheckpointError, match=f"{f} is a file; .* pass its directory {ck}$"):
            load_checkpoint(f)
        with pytest.raises(CheckpointError, match="is a file"):
            read_weights(f)


def test_shipped_checkpoint_still_verifies(tmp_path):
    import shutil

    from di2_trl.recipes.weights import SHIPPED_DIR
    from tests.helpers.untrusted import flip_byte

    header = read_header(SHIPPED_DIR)
    assert "weights_sha256" in header  # written before tensors_sha256: the file checksum is verified
    assert set(read_weights(SHIPPED_DIR)) == set(header["tensors"])
    copy = tmp_path / "shipped"
    shutil.copytree(SHIPPED_DIR, copy)
    flip_byte(copy / WEIGHTS)
    with pytest.raises(CheckpointError, match="checksum does not match"):
        load_checkpoint(copy)


_SAVE_TWICE = """
import sys, torch
from di2_trl.checkpoint import read_header, save_checkpoint
from di2_trl.modules import tiny_config
from di2_trl.policies import build_policy
torch.manual_seed(0)
ch = build_policy("di2", tiny_config())
for i in range(3):
    d = save_checkpoint(f"{sys.argv[1]}/{i}", ch)
    h = read_header(d)
    print(h["weights_sha256"], h["tensors_sha256"])
"""


def test_checksums_are_identical_for_identical_weights_across_processes(tmp_path):
    import os
    import subprocess
    import sys
    from pathlib import Path

    root = Path(__file__).resolve().parents[1]
    lines = []
    for seed in ("1", "2"):
        env = {**os.environ, "PYTHONHASHSEED": seed, "PYTHONPATH": str(root), "OMP_NUM_THREADS": "1"}
        out = subprocess.run([sys.executable, "-c", _SAVE_TWICE, str(tmp_path / seed)], env=env, check=True,
                             capture_output=True, text=True, timeout=300).stdout
        lines += out.split("\n")[:-1]
    assert len(lines) == 6 and len(set(lines)) == 1, lines
    files = {(d / WEIGHTS).read_bytes() for d in tmp_path.glob("*/*")}
    assert len(files) == 1  # byte-identical files, whatever the process's hash seeds
