"""Collection on the real env (small: 1 task, 2 demos, 32 px): dataset contents, determinism across
worker counts, kill -9 + resume, and refusal to overwrite."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch

from di2_trl import keys
from di2_trl.data.collect import CollectConfig, collect, episode_seed
from di2_trl.data.combine import combine_datasets
from di2_trl.data.manifest import DatasetError
from di2_trl.data.storage import open_dataset

TASK = "red_cube_on_plate"
CFG = CollectConfig(suite="goal", tasks=[TASK], demos=2, seed=7, size=32)
REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def reference(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return collect(CFG, tmp_path_factory.mktemp("collect") / "ref", workers=2, progress=False)


def _checksums(root: Path) -> dict[str, str]:
    man = json.loads((root / "manifest.json").read_text())
    return {k: v["sha256"] for k, v in man["arrays"].items()}


def test_collected_dataset_contents(reference: Path) -> None:
    ds = open_dataset(reference, verify="full")
    man = ds.manifest
    assert ds.num_episodes == 2 and man["tasks"][0]["name"] == f"goal/{TASK}"
    assert man["tasks"][0]["instruction"] and "discarded" in man["tasks"][0]
    assert all(e["success"] for e in man["episodes"])
    for e in man["episodes"]:  # seeds are the pure function of (seed, task, attempt)
        assert e["init_seed"] == episode_seed(7, f"goal/{TASK}", e["attempt"])
    assert man["cameras"]["front"]["height"] == 32 and len(man["cameras"]["wrist"]["intrinsics"]) == 3
    assert man["env"]["height"] == 32 and man["collect"]["demos"] == 2
    td = ds.data
    assert td.get(keys.rgb("front")).shape[1:] == (3, 32, 32)
    assert td.get(keys.depth("wrist")).dtype == torch.uint16
    assert td.get(keys.ACTION).shape[1:] == (7,) and td.get(keys.PROPRIO).shape[1:] == (15,)
    ends = td.get(("next", keys.DONE)).squeeze(-1).nonzero().flatten().tolist()
    assert ends == [e["start"] + e["length"] - 1 for e in man["episodes"]]
    assert bool(td.get(("next", keys.SUCCESS))[torch.tensor(ends)].all())
    assert (reference / "config.yaml").is_file()


def test_kill_resume_and_worker_count_give_identical_arrays(reference: Path, tmp_path: Path) -> None:
    out = tmp_path / "interrupted"
    cmd = [sys.executable, "-m", "di2_trl.cli", "collect", "--suite", "goal", "--task", TASK, "--demos", "2",
           "--seed", "7", "--size", "32", "--workers", "2", "--no-progress", "--out", str(out)]
    proc = subprocess.Popen(cmd, cwd=REPO, start_new_session=True, stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL)
    try:
        deadline = time.monotonic() + 240
        while time.monotonic() < deadline and proc.poll() is None:
            if list((out / "chunks").glob("*/episode.json")):
                break
            time.sleep(0.05)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)  # the whole group: the CLI and its env workers
        proc.wait()
    if not (out / "manifest.json").exists():
        with pytest.raises(DatasetError, match="incomplete dataset"):
            open_dataset(out)
    # resume with another worker count: same stored arrays
    collect(CFG, out, workers=1, progress=False)
    assert _checksums(out) == _checksums(reference)
    assert not (out / "chunks").exists()
    # rerunning a finished collection is a no-op
    before = (out / "manifest.json").read_bytes()
    collect(CFG, out, workers=2, progress=False)
    assert (out / "manifest.json").read_bytes() == before


def test_never_overwrites_another_dataset(reference: Path, tmp_path: Path) -> None:
    with pytest.raises(FileExistsError, match="holds another dataset"):
        collect(CFG.replace(demos=3), reference, progress=False)
    foreign = tmp_path / "foreign"
    foreign.mkdir()
    (foreign / "notes.txt").write_text("mine")
    with pytest.raises(FileExistsError, match="not a di2 collection"):
        collect(CFG, foreign, progress=False)
    assert (foreign / "notes.txt").read_text() == "mine"


def test_second_concurrent_collection_is_refused(tmp_path: Path) -> None:
    import fcntl

    from di2_trl.data.collect import prepare_output

    out = tmp_path / "busy"
    prepare_output(out, CFG)
    with open(out / ".lock", "w") as fh:
        fcntl.flock(fh, fcntl.LOCK_EX | fcntl.LOCK_NB)  # as a running collection holds it
        with pytest.raises(FileExistsError, match="another `di2 collect`"):
            collect(CFG, out, progress=False)


def test_noisy_demonstrations_keep_the_expert_action_as_label(tmp_path: Path) -> None:
    cfg = CFG.replace(demos=1, size=16, expert_noise=0.05, keep_failed=True)
    ds = open_dataset(collect(cfg, tmp_path / "noisy", workers=1, progress=False))
    executed, label = ds.data.get(keys.ACTION), ds.data.get(keys.EXPERT_ACTION)
    assert label.shape == executed.shape
    assert not torch.equal(label[:, :6], executed[:, :6])
    torch.testing.assert_close(label[:, 6], executed[:, 6])  # the gripper command is never perturbed
    # noise-free collection stores no duplicate of the action
    clean = open_dataset(collect(CFG.replace(demos=1, size=16), tmp_path / "clean", workers=1, progress=False))
    assert keys.EXPERT_ACTION not in clean.data.keys()
    # mixed with noisy data, a clean episode is labelled with the action it executed
    mixed = combine_datasets([clean, ds], tmp_path / "mixed")
    n = clean.num_steps
    torch.testing.assert_close(mixed.data.get(keys.EXPERT_ACTION)[:n], clean.data.get(keys.ACTION))
    torch.testing.assert_close(mixed.data.get(keys.EXPERT_ACTION)[n:], label)
    torch.testing.assert_close(mixed.data.get(keys.ACTION)[n:], executed)


def test_several_tasks_share_one_set_of_workers(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """All tasks of a round run in the same ParallelEnv (its envs switch task envs between episodes),
    and the stored arrays do not depend on how the episodes were spread over workers and envs."""
    from di2_trl.envs import parallel
    from di2_trl.evaluation import driver

    starts = []

    class Counting(parallel.SleepyParallelEnv):
        def __init__(self, *args, **kwargs):
            starts.append(args[0])
            super().__init__(*args, **kwargs)

    monkeypatch.setattr(driver, "SleepyParallelEnv", Counting)  # the rollout driver's workers
    cfg = CollectConfig(suite="goal", tasks=[TASK, "open_drawer", "close_drawer"], demos=1, seed=3, size=16)
    two = collect(cfg, tmp_path / "two", workers=2, envs_per_worker=3, progress=False)  # 2 x 3 envs
    assert starts == [2]
    ds = open_dataset(two, verify="full")
    assert [e["task_index"] for e in ds.manifest["episodes"]] == [0, 1, 2]
    assert ds.task_names == [f"goal/{t}" for t in cfg.tasks]
    one = collect(cfg, tmp_path / "one", workers=1, envs_per_worker=1, progress=False)
    assert _checksums(one) == _checksums(two)


def test_worker_counts_must_be_positive(tmp_path: Path) -> None:
    for kw in ({"workers": 0}, {"envs_per_worker": 0}):
        with pytest.raises(ValueError, match="must be >= 1"):
            collect(CFG, tmp_path / "x", progress=False, **kw)


def _diverging_env_fn(bad_seeds: set[int], at_step: int = 2):
    """``collect(env_fn=...)``: the real env, whose physics blows up (a NaN velocity just before ``mj_step``,
    which MuJoCo answers by resetting the scene to its default pose mid-step) at step ``at_step`` of the
    episodes starting from one of ``bad_seeds``."""
    from di2_trl import envs
    def make(task, env_cfg, **kwargs):
        env = envs.make_env(task, env_cfg, **kwargs)
        apply = env.controller.apply

        def bad_apply(data, action):
            apply(data, action)
            if env._init_seed in bad_seeds and env._steps == at_step:
                data.qvel[0] = float("nan")

        env.controller.apply = bad_apply
        return env

    return make


@pytest.mark.parametrize("keep_failed", [False, True])
def test_a_diverged_attempt_is_never_stored(tmp_path: Path, keep_failed: bool) -> None:
    """Attempt 0 diverges: without --keep-failed it is discarded, and with it too (its last transition jumps
    to the default pose); attempt 1, the expert's success, is the stored demonstration."""
    cfg = CFG.replace(demos=1, size=16, keep_failed=keep_failed)
    task = f"goal/{TASK}"
    bad = episode_seed(cfg.seed, task, 0)
    out = collect(cfg, tmp_path / "ds", workers=1, envs_per_worker=1, progress=False,
                  env_fn=_diverging_env_fn({bad}))
    ds = open_dataset(out, verify="full")
    assert [e["attempt"] for e in ds.manifest["episodes"]] == [1]
    assert ds.manifest["episodes"][0]["init_seed"] == episode_seed(cfg.seed, task, 1)
    assert ds.manifest["tasks"][0]["discarded"] == 1 and ds.manifest["tasks"][0]["diverged"] == 1
    assert not bool(ds.data.get(("next", keys.DIVERGED)).any())
