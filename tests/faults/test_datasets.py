"""Datasets read back: every manifest field a reader relies on is checked, corrupted renders are
refused, and a dataset is fully verified once (remembered in verified.json) before training uses it."""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

import pytest
import torch

from di2_trl import keys
from di2_trl.cli import main
from di2_trl.data import storage
from di2_trl.data.manifest import VERIFIED, DatasetError
from di2_trl.data.storage import open_dataset, write_dataset
from di2_trl.data.synthetic import make_synthetic_dataset, synthetic_rollout


@pytest.fixture(scope="module")
def clean(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return make_synthetic_dataset(tmp_path_factory.mktemp("ds") / "d", episodes_per_task=2, tasks=2, size=8)


def _edited(clean: Path, tmp_path: Path, edit) -> Path:
    root = tmp_path / "edited"
    shutil.copytree(clean, root)
    man = json.loads((root / "manifest.json").read_text())
    edit(man)
    (root / "manifest.json").write_text(json.dumps(man))
    return root


@pytest.mark.parametrize(("edit", "message"), [
    (lambda m: m["episodes"][1].update(start=m["episodes"][1]["start"] + 1), r"episodes\[1\].start"),
    (lambda m: m["episodes"][0].update(start=-4), r"episodes\[0\].start"),
    (lambda m: m["episodes"][0].update(length=0), r"episodes\[0\].length"),
    (lambda m: m["episodes"][0].update(length="12"), r"episodes\[0\].length"),
    (lambda m: m["episodes"][2].update(task_index=7), r"episodes\[2\].task_index"),
    (lambda m: m["episodes"][0].update(success="no"), r"episodes\[0\].success"),
    (lambda m: m.update(arrays=[]), "'arrays'"),
    (lambda m: m.update(arrays={"data:x": "file.memmap"}), r"arrays.data:x"),
    (lambda m: next(iter(m["arrays"].values())).update(file="../../etc/passwd"), r"\.file"),
    (lambda m: next(iter(m["arrays"].values())).update(bytes=-1), r"\.bytes"),
    (lambda m: m.update(tasks="goal"), "'tasks'"),
    (lambda m: m["tasks"][0].update(instruction=3), r"tasks\[0\].instruction"),
    (lambda m: m.update(num_steps=m["num_steps"] + 1), "'num_steps'"),
    (lambda m: m.update(episodes={}), "'episodes'"),
])
def test_bad_manifest_fields_name_the_file_and_field(clean: Path, tmp_path: Path, capsys, edit, message) -> None:
    root = _edited(clean, tmp_path, edit)
    with pytest.raises(DatasetError, match=message) as err:
        open_dataset(root, verify="size")
    assert "manifest.json" in str(err.value)
    for argv in (["info", str(root)], ["view", str(root), "--episode", "0", "--out", str(tmp_path / "v.mp4")]):
        assert main(argv) == 2
        out = capsys.readouterr().err
        assert "manifest.json" in out and "Traceback" not in out


def _bad_render_dataset(root: Path, *, same_rgb: bool) -> Path:
    eps = []
    for e in range(2):
        ro = synthetic_rollout(5, size=8, seed=e)
        if e == 1 and same_rgb:
            ro.set(keys.rgb("front"), ro.get(keys.rgb("wrist")).clone())
        elif e == 1:
            ro.set(keys.depth("wrist"), torch.full_like(ro.get(keys.depth("wrist")), 0.0101))
        steps, final = storage.episode_to_steps(ro, keys.CAMERAS, task_index=0)
        eps.append((steps, final, {"task_index": 0, "success": True, "init_seed": e}))
    cams = {c: {"height": 8, "width": 8, "near": 0.0101, "far": 3.0} for c in keys.CAMERAS}
    write_dataset(root, eps, tasks=[{"index": 0, "name": "goal/x", "instruction": "do x"}], cameras=cams, extra={})
    return root


@pytest.mark.parametrize("same_rgb", [True, False])
def test_corrupted_renders_are_refused(tmp_path: Path, same_rgb: bool) -> None:
    root = _bad_render_dataset(tmp_path / "bad", same_rgb=same_rgb)
    what = "'front' and 'wrist' RGB identical" if same_rgb else "'wrist' depth at the near plane everywhere"
    with pytest.raises(DatasetError, match=rf"corrupted renders \({what}: 5 frames in episodes \[1\]\)"):
        open_dataset(root)  # "auto": the first open is a full verification
    assert not (root / VERIFIED).exists()


def test_full_verification_happens_once_and_again_after_a_change(clean: Path, tmp_path: Path, monkeypatch) -> None:
    root = tmp_path / "copy"
    shutil.copytree(clean, root)
    (root / VERIFIED).unlink(missing_ok=True)
    calls = []
    real = storage.check_frames
    monkeypatch.setattr(storage, "check_frames", lambda ds: (calls.append(1), real(ds)))
    open_dataset(root)
    assert (root / VERIFIED).is_file() and len(calls) == 1
    open_dataset(root)
    assert len(calls) == 1  # remembered: sizes only
    # same size, other bytes, newer mtime: verified again, and the checksum catches it
    f = root / json.loads((root / "manifest.json").read_text())["arrays"]["data:action"]["file"]
    raw = bytearray(f.read_bytes())
    raw[3] ^= 0xFF
    f.write_bytes(bytes(raw))
    os.utime(f, ns=(f.stat().st_atime_ns, f.stat().st_mtime_ns + 10**9))
    with pytest.raises(DatasetError, match="sha256"):
        open_dataset(root)
