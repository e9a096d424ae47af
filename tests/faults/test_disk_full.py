"""A full disk is an error with the numbers, never SIGBUS; what a killed or failed run left behind is
cleaned by the next run, which then finishes with the same bytes as an uninterrupted one."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
from pathlib import Path

import pytest

from di2_trl.data.collect import CollectConfig, collect
from di2_trl.resources import InsufficientResources

REPO = Path(__file__).resolve().parents[2]
CFG = CollectConfig(suite="goal", tasks=["open_drawer"], demos=2, seed=5, size=16)


def _python(code: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True, timeout=300)


def test_memmap_on_a_full_disk_raises_enospc_not_sigbus(small_disk) -> None:
    disk = small_disk(256)
    r = _python(f"""
import torch
from tensordict import TensorDict
from di2_trl.resources import memmap_allocated
td = TensorDict({{"a": torch.ones(1000, 1000, dtype=torch.uint8)}}, [1000])
try:
    memmap_allocated(td, {str(disk / 'x')!r})
except OSError as err:
    print("ENOSPC" if err.errno == 28 else err, err)
""")
    assert r.returncode == 0, (r.returncode, -signal.SIGBUS, r.stderr[-2000:])
    assert r.stdout.startswith("ENOSPC") and "MiB free" in r.stdout


def test_collection_that_cannot_fit_is_refused_with_the_numbers(small_disk) -> None:
    disk = small_disk(128)
    with pytest.raises(InsufficientResources, match=r"needs about [\d.]+ MiB of disk .* only [\d.]+ MiB are free"):
        collect(CFG, disk / "ds", workers=1, progress=False)


def test_disk_full_mid_collection_then_resume_gives_identical_bytes(small_disk, tmp_path: Path) -> None:
    ref = collect(CFG, tmp_path / "ref", workers=1, progress=False)
    disk = small_disk(240)  # room for the first chunk(s), not for the dataset
    out = disk / "ds"
    argv = ["collect", "--suite", "goal", "--task", "open_drawer", "--demos", "2", "--seed", "5", "--size", "16",
            "--workers", "1", "--no-progress", "--out", str(out)]
    # the plan check would refuse this disk up front: switch it off to reach the write that fails
    r = _python("import sys; import di2_trl.data.collect as c; c.check_disk = lambda *a, **k: None; "
                f"from di2_trl.cli import main; sys.exit(main({argv!r}))")
    assert r.returncode == 2, (r.returncode, r.stderr[-3000:])
    assert "No space left" in r.stderr or "no space left" in r.stderr
    assert "Traceback" not in r.stderr
    assert not (out / "manifest.json").exists()
    small_disk(8192)  # the disk grows: the same command resumes
    from di2_trl.cli import main

    assert main(argv) == 0
    assert not list(out.rglob(".*.tmp")) and not (out / "chunks").exists()
    arrays = {k: v["sha256"] for k, v in json.loads((out / "manifest.json").read_text())["arrays"].items()}
    assert arrays == {k: v["sha256"] for k, v in json.loads((ref / "manifest.json").read_text())["arrays"].items()}


def test_stale_temporaries_of_a_killed_run_are_removed(tmp_path: Path) -> None:
    from di2_trl.data.collect import prepare_output

    out = tmp_path / "ds"
    cfg = CFG.replace(demos=1)
    prepare_output(out, cfg)  # as a killed run leaves it
    (out / "chunks").mkdir()
    (out / "chunks" / ".t000_a000000.q1.tmp").mkdir()
    (out / ".data.abc123.tmp").mkdir()
    (out / ".data.abc123.tmp" / "junk.memmap").write_bytes(b"x" * 100)
    (out / ".manifest.json.xyz.tmp").write_text("{")
    collect(cfg, out, workers=1, progress=False)
    assert not list(out.rglob(".*.tmp"))


def test_disk_plan_counts_a_compressed_dataset_at_its_fraction(monkeypatch, tmp_path: Path) -> None:
    """The plan is the raw chunks plus the dataset: raw, or at COMPRESSED_FRACTION for compressed frames."""
    from types import SimpleNamespace

    import di2_trl.data.collect as c

    needs: dict[str, int] = {}
    monkeypatch.setattr(c, "check_memory", lambda *a, **k: None)
    env_cfg = SimpleNamespace(height=16, width=12, cameras=["front", "wrist"])
    specs = [SimpleNamespace(max_steps=100), SimpleNamespace(max_steps=40)]
    for layout in ("raw", "zstd", "zlib"):
        monkeypatch.setattr(c, "check_disk", lambda path, need, what, layout=layout: needs.__setitem__(layout, need))
        c._check_plan(tmp_path / layout, CFG.replace(layout=layout), specs, env_cfg, 1)
    steps = CFG.demos * (100 + 40)  # nothing collected yet: every chunk is still to be written
    stored = 16 * 12 * 2 * (3 + 2) + 256
    assert needs["raw"] == int(stored * c.EXPECTED_LENGTH_FRACTION * (steps + steps))
    for layout in ("zstd", "zlib"):
        assert needs[layout] == int(stored * c.EXPECTED_LENGTH_FRACTION * (steps + c.COMPRESSED_FRACTION * steps))
