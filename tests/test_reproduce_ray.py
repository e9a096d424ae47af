"""`di2 reproduce --backend ray` at a tiny size on a local Ray instance: every phase runs as a Ray task, a
phase that keeps failing stops the run naming it after its retries, and the rerun skips what was recorded."""

from __future__ import annotations

import json

import pytest

from di2_trl.data.synthetic import make_synthetic_dataset
from di2_trl.recipes.train_stage import run_stage
from di2_trl.study.config import load_config
from tests.test_recipes import tiny_run
from tests.test_reproduce import TASKS

ray = pytest.importorskip("ray")

from di2_trl.study.ray_backend import PhaseFailedError, is_done, record_path, run_ray  # noqa: E402

TINY = ["demos=2", "size=32", "trials=1", "workers=1", "batch_size=2", "warmup_steps=2", "align_steps=2",
        "codebook_steps=1", "finetune_steps=2", "max_steps=3", "videos=0", "analysis_episodes=1", "noise_tasks=1",
        "noise_trials=1", "noise_severities=[0.0]"]


@pytest.fixture
def local_ray():
    last: Exception | None = None
    for _ in range(2):  # Ray gives its raylet 30 s to register: an overloaded machine can miss that once
        try:
            ray.init(address="local", num_cpus=2, include_dashboard=False, log_to_driver=False)
            break
        except Exception as err:
            ray.shutdown()
            last = err
    else:
        pytest.skip(f"a local Ray instance did not start on this machine: {last}")
    yield ray
    ray.shutdown()


def test_ray_study_stops_naming_the_failed_phase_and_resumes(tmp_path, local_ray):
    data = make_synthetic_dataset(tmp_path / "syn", episodes_per_task=3, tasks=1, size=16)
    pre = run_stage(tiny_run(data, tmp_path / "pre", train={"steps": 2}))
    out = tmp_path / "study"
    cfg = load_config("small", [f"out_dir={out}", f"init_from={pre}", f"tasks={json.dumps(TASKS)}", *TINY])
    # an injected failure: a file where DI²'s align stage writes its run, on every attempt
    blocker = out / "train" / "di2" / "align"
    blocker.parent.mkdir(parents=True)
    blocker.write_text("in the way")
    with pytest.raises(PhaseFailedError, match=r"phase 'train/di2/align' failed after 2 attempt\(s\)") as err:
        run_ray(cfg, max_retries=1)
    assert "rerun the same command" in str(err.value)
    assert is_done(out, "train/di2/warmup") and is_done(out, "data/combine")
    assert not is_done(out, "train/di2/align") and not is_done(out, "report")
    recorded = {p: p.stat().st_mtime_ns for p in (out / "phases").rglob("*.json") if "attempts" not in p.name}
    warm = out / "train" / "di2" / "warmup" / "model" / "weights.safetensors"
    warm_mtime = warm.stat().st_mtime_ns

    blocker.unlink()
    results = run_ray(cfg, max_retries=1, train_cpus=1)  # each training on 1 CPU and 1 torch thread
    assert results.is_file() and "Table II" in results.read_text()
    # the phases done before were skipped: their records and the warm-up's weights are untouched
    assert all(p.stat().st_mtime_ns == t for p, t in recorded.items())
    assert warm.stat().st_mtime_ns == warm_mtime
    runs = sorted(p.parent.relative_to(out / "eval").as_posix() for p in (out / "eval").glob("*/*/results.json"))
    assert len(runs) == 14  # eval_plan: 10 methods RGB-only, 4 RGB-D
    record = json.loads(record_path(out, "train/di2/align").read_text())
    assert record["attempts"] == 1 and record["seconds"] > 0
    assert record["cpus"] == 1 and record["torch_threads"] == 1
    timing = json.loads((out / "timing.json").read_text())
    assert timing["backend"] == "ray" and timing["runs"] == 1 and set(timing["phases"]) >= {"data", "train", "eval"}


def test_an_unreachable_address_is_refused_naming_it():
    import socket

    from di2_trl.study.ray_backend import connect

    with socket.socket() as s:  # a port that nothing listens on
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    with pytest.raises(ConnectionError, match=rf"cannot reach the Ray cluster at '127.0.0.1:{port}'"):
        connect(ray, f"127.0.0.1:{port}")
    assert not ray.is_initialized()
