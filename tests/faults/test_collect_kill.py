"""kill -9 of a collection at several points (after the first episode, after the third, and while the
dataset is being assembled), each time resumed by the same command: the stored arrays equal an
uninterrupted collection's."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

from di2_trl.data.collect import CollectConfig, collect

REPO = Path(__file__).resolve().parents[2]
CFG = CollectConfig(suite="goal", tasks=["open_drawer", "close_drawer"], demos=2, seed=9, size=16)
ARGV = ["collect", "--suite", "goal", "--task", "open_drawer", "close_drawer", "--demos", "2", "--seed", "9",
        "--size", "16", "--workers", "2", "--envs-per-worker", "2", "--no-progress"]


def _arrays(root: Path) -> dict[str, str]:
    return {k: v["sha256"] for k, v in json.loads((root / "manifest.json").read_text())["arrays"].items()}


def _chunks(out: Path) -> int:
    return len(list((out / "chunks").glob("*/episode.json")))


def test_kill_9_at_several_points_then_resume_gives_identical_arrays(tmp_path: Path) -> None:
    ref = collect(CFG, tmp_path / "ref", workers=1, envs_per_worker=1, progress=False)
    out = tmp_path / "killed"
    cmd = [sys.executable, "-m", "di2_trl.cli", *ARGV, "--out", str(out)]
    points = [lambda: _chunks(out) >= 1, lambda: _chunks(out) >= 3,
              lambda: any(out.glob(".data.*.tmp")) or (out / "data").is_dir()]
    killed = 0
    for reached in points:
        proc = subprocess.Popen(cmd, cwd=REPO, start_new_session=True, stdout=subprocess.DEVNULL,
                                stderr=subprocess.DEVNULL)
        deadline = time.monotonic() + 240
        while proc.poll() is None and time.monotonic() < deadline:
            if reached():
                os.killpg(proc.pid, signal.SIGKILL)  # the CLI and its env workers
                killed += 1
                break
            time.sleep(0.005)
        proc.wait()
        if (out / "manifest.json").is_file():
            break
    assert killed >= 2, "the collection finished before it could be killed twice"
    subprocess.run(cmd, cwd=REPO, check=True, capture_output=True, timeout=300)
    assert _arrays(out) == _arrays(ref)
    assert not (out / "chunks").exists() and not list(out.glob(".*.tmp"))
