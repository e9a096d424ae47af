"""The Ray backend (di2_trl.evaluation.ray_backend) on a local instance (127.0.0.1, 2 CPUs): the same episodes
and the same stored data as the local backends, a worker killed mid-episode has its episodes rerun
(nothing lost, nothing twice), a worker that keeps dying ends the run naming it, and the bad inputs
(no Ray, an address where no cluster answers) are refused before anything is written."""

from __future__ import annotations

import os
import signal
import socket
import sys
import threading
import time
from pathlib import Path

import pytest
import torch
from torchrl.envs import Transform, TransformedEnv

from di2_trl import envs, keys
from di2_trl.checkpoint import save_checkpoint
from di2_trl.data.collect import CollectConfig, collect, episode_seed
from di2_trl.data.storage import chunk_name, open_dataset
from di2_trl.evaluation.runner import EvalConfig, evaluate
from di2_trl.modules.config import tiny_config
from di2_trl.policies import build_policy

ray = pytest.importorskip("ray")

from di2_trl.evaluation import ray_backend  # noqa: E402
from di2_trl.evaluation.ray_backend import WorkerDiedError, ray_session  # noqa: E402

TASKS = ["spatial/bowl_behind_plate", "goal/open_drawer", "object/red_can_in_basket"]
COLLECT = CollectConfig(suite="goal", tasks=["red_cube_on_plate", "open_drawer"], demos=1, seed=3, size=16)


@pytest.fixture(scope="module")
def local_ray():
    # the library's own local instance; every run below reuses this connection
    with ray_session(num_cpus=2) as cpus:
        yield cpus


@pytest.fixture(scope="module")
def ckpt(tmp_path_factory):
    torch.manual_seed(0)
    root = tmp_path_factory.mktemp("ckpt")
    return save_checkpoint(root / "di2", build_policy("di2", tiny_config()), extra={"env": {"height": 32, "width": 32}})


def test_local_instance_has_the_cpus_asked_for(local_ray):
    assert local_ray == 2 and ray.is_initialized()
    # one node, this machine (Ray reports it by the address other machines would reach it at, not 127.0.0.1)
    assert len(ray.nodes()) == 1 and ray.nodes()[0]["NodeManagerHostname"] == socket.gethostname()


def test_eval_on_ray_gives_the_same_episodes_as_in_process(local_ray, ckpt, tmp_path):
    # 3 tasks over 2 actors: one of them switches task envs
    serial = evaluate(ckpt, TASKS, tmp_path / "serial", EvalConfig(trials=1, max_steps=3, progress=False))
    res = evaluate(ckpt, TASKS, tmp_path / "ray", EvalConfig(trials=1, max_steps=3, backend="ray", ray_workers=2,
                                                             progress=False))
    assert res.meta["complete"] and res.episodes == serial.episodes
    assert sorted(p.name for p in (tmp_path / "ray" / "episodes").iterdir()) == \
        sorted(p.name for p in (tmp_path / "serial" / "episodes").iterdir())


class _DieAt(Transform):
    """Kills its own process (SIGKILL, or ``os._exit``) at step ``step`` of the episode from ``seed``;
    with ``once``, only while ``marker`` does not exist (it is written just before)."""

    def __init__(self, seed: int, step: int, marker: str, once: bool, how: str) -> None:
        super().__init__()
        self.seed, self.step, self.marker, self.once, self.how = seed, step, marker, once, how
        self._current, self._steps = -1, 0

    def _reset(self, tensordict, tensordict_reset):
        self._current, self._steps = int(tensordict_reset.get(keys.INIT_SEED)), 0
        return tensordict_reset

    def _step(self, tensordict, next_tensordict):
        self._steps += 1
        if self._current == self.seed and self._steps == self.step and not (self.once and os.path.exists(self.marker)):
            Path(self.marker).write_text(str(os.getpid()))
            if self.how == "kill":
                os.kill(os.getpid(), signal.SIGKILL)
            os._exit(3)
        return next_tensordict


def _dying_env(seed, marker, once, how, task, env_cfg, **kw):
    return TransformedEnv(envs.make_env(task, env_cfg, **kw), _DieAt(seed, 5, marker, once, how))


def _attempt_seed(task_index: int, attempt: int) -> int:
    task = f"goal/{COLLECT.tasks[task_index]}"
    return episode_seed(COLLECT.seed, task, attempt, envs.get_task(task).eval_seeds)


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    out = tmp_path_factory.mktemp("collect") / "local"
    return open_dataset(collect(COLLECT, out, workers=2, envs_per_worker=1, progress=False), verify="full")


def _assert_same_dataset(got, ref) -> None:
    assert got.manifest["episodes"] == ref.manifest["episodes"]  # each kept attempt once, in order
    for k in ref.data.keys(True, True):
        assert torch.equal(got.data.get(k), ref.data.get(k)), k
    for k in ref.final.keys(True, True):
        assert torch.equal(got.final.get(k), ref.final.get(k)), k


def test_collect_on_ray_with_a_worker_killed_mid_episode_stores_the_same_dataset(local_ray, reference, tmp_path):
    import functools

    marker = tmp_path / "killed"
    # attempt 1 of the first task: an episode inside an actor's share, not its first
    env_fn = functools.partial(_dying_env, _attempt_seed(0, 1), str(marker), True, "kill")
    got = open_dataset(collect(COLLECT, tmp_path / "ray", backend="ray", ray_workers=2, env_fn=env_fn,
                               progress=False), verify="full")
    assert marker.is_file(), "the worker was not killed: the test tested nothing"
    _assert_same_dataset(got, reference)


def test_a_worker_that_keeps_dying_ends_the_run_naming_it_and_nothing_is_finalised(local_ray, tmp_path,
                                                                                   monkeypatch):
    import functools

    monkeypatch.setattr(ray_backend, "RETRIES", 1)
    seed = _attempt_seed(1, 0)  # the first attempt of the second task (the queue is dealt: the actor is not fixed)
    env_fn = functools.partial(_dying_env, seed, str(tmp_path / "died"), False, "exit")
    out = tmp_path / "ray"
    with pytest.raises(WorkerDiedError, match=rf"Ray worker [01] died 2 times.*goal/open_drawer init seed {seed}"):
        collect(COLLECT, out, backend="ray", ray_workers=2, env_fn=env_fn, progress=False)
    assert not (out / "manifest.json").exists()  # never reported as a finished dataset
    assert not (out / "chunks" / chunk_name(1, 0)).exists(), "the episode that kept failing was stored"
    # what finished is kept for the rerun to resume from (as after any interruption: test_data_collect.py)
    assert (out / "collect.json").is_file()


def test_unreachable_address_is_refused_fast_naming_it(ckpt, tmp_path):
    with socket.socket() as s:  # a port where nothing listens
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    t = time.monotonic()
    with pytest.raises(ConnectionError, match=f"127.0.0.1:{port}"):
        evaluate(ckpt, TASKS[:1], tmp_path / "x", EvalConfig(trials=1, backend="ray", ray_address=f"127.0.0.1:{port}",
                                                             progress=False))
    assert time.monotonic() - t < 60 and not (tmp_path / "x").exists()


def test_an_address_that_is_not_a_ray_cluster_is_refused_within_the_timeout():
    srv = socket.socket()
    srv.bind(("127.0.0.1", 0))
    srv.listen(8)
    threading.Thread(target=lambda: [srv.accept() for _ in range(8)], daemon=True).start()
    addr = f"127.0.0.1:{srv.getsockname()[1]}"
    with pytest.raises(ConnectionError, match=f"{addr} answers but no Ray cluster replied"):
        with ray_session(addr, timeout_s=3):
            pass
    srv.close()


def test_ray_not_installed_is_a_clear_error_before_anything_is_written(ckpt, tmp_path, monkeypatch):
    monkeypatch.setitem(sys.modules, "ray", None)  # `import ray` now raises ImportError
    with pytest.raises(ValueError, match=r"pip install 'di2-trl\[ray\]'"):
        evaluate(ckpt, TASKS[:1], tmp_path / "x", EvalConfig(trials=1, backend="ray", progress=False))
    with pytest.raises(ValueError, match=r"pip install 'di2-trl\[ray\]'"):
        collect(COLLECT, tmp_path / "y", backend="ray", progress=False)
    assert not (tmp_path / "x").exists() and not (tmp_path / "y").exists()


def test_cli_refuses_an_unreachable_address(ckpt, tmp_path, capsys):
    from di2_trl.cli import main

    assert main(["eval", str(ckpt), "--suite", "goal", "--task", "open_drawer", "--trials", "1", "--backend", "ray",
                 "--address", "127.0.0.1:1", "--out", str(tmp_path / "x"), "--no-progress"]) == 2
    assert "cannot reach a Ray cluster at 127.0.0.1:1" in capsys.readouterr().err
    assert main(["collect", "--suite", "goal", "--demos", "1", "--backend", "ray", "--workers", "2",
                 "--out", str(tmp_path / "y")]) == 2
    assert "use --ray-workers" in capsys.readouterr().err


def test_eval_config_ray_fields():
    with pytest.raises(ValueError, match="set ray_workers"):
        EvalConfig(backend="ray", workers=2)
    with pytest.raises(ValueError, match="need backend 'ray'"):
        EvalConfig(ray_workers=2)
    with pytest.raises(ValueError, match="ray_workers"):
        EvalConfig(backend="ray", ray_workers=0)
