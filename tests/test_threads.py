"""The torch thread rule (di2_trl.resources.torch_threads): an explicit count wins; 0 is one thread per core of
the process's affinity left after the run's other heavy processes, at least 1, capped by OMP_NUM_THREADS."""

from __future__ import annotations

import pytest
import torch

from di2_trl import resources
from di2_trl.resources import BUSY_ENV, available_cores, set_torch_threads, torch_threads, torch_threads_for


@pytest.fixture
def cores(monkeypatch):
    """Pretend the process may run on ``n`` cores; no OMP/busy variables from the caller's shell."""
    monkeypatch.delenv("OMP_NUM_THREADS", raising=False)
    monkeypatch.delenv(BUSY_ENV, raising=False)

    def set_cores(n: int) -> None:
        monkeypatch.setattr(resources.os, "sched_getaffinity", lambda pid: set(range(n)))
    return set_cores


@pytest.fixture
def keep_threads():
    before = torch.get_num_threads()
    yield
    torch.set_num_threads(before)


def test_affinity_not_cpu_count(cores, monkeypatch):
    cores(3)
    monkeypatch.setattr(resources.os, "cpu_count", lambda: 64)
    assert available_cores() == 3


@pytest.mark.parametrize(("n", "busy", "want"), [(2, 0, 2), (2, 1, 1), (2, 2, 1), (2, 5, 1), (8, 3, 5), (16, 0, 16)])
def test_auto_is_cores_left_after_busy(cores, n, busy, want):
    cores(n)
    assert torch_threads(0, busy_processes=busy) == want


def test_explicit_wins(cores):
    cores(2)
    assert torch_threads(4, busy_processes=1) == 4
    assert torch_threads(1) == 1


def test_environment_neighbours_and_cap(cores, monkeypatch):
    cores(8)
    monkeypatch.setenv(BUSY_ENV, "2")
    assert torch_threads(0, busy_processes=1) == 5
    monkeypatch.setenv("OMP_NUM_THREADS", "3")
    assert torch_threads(0) == 3
    assert torch_threads(7) == 7  # explicit beats the environment too
    monkeypatch.setenv(BUSY_ENV, "many")
    with pytest.raises(ValueError, match=f"{BUSY_ENV}='many'"):
        torch_threads(0)


def test_negative_refused(cores):
    cores(2)
    with pytest.raises(ValueError, match="busy_processes"):
        torch_threads(0, busy_processes=-1)


def test_set_and_restore(cores, keep_threads):
    cores(2)
    torch.set_num_threads(1)
    with torch_threads_for(0) as n:
        assert n == 2 and torch.get_num_threads() == 2
    assert torch.get_num_threads() == 1
    assert set_torch_threads(0, busy_processes=1) == 1 and torch.get_num_threads() == 1


def test_train_loop_uses_rule(cores, keep_threads, monkeypatch):
    """train.num_threads=0 goes through the rule (one per core), an explicit value is set as given."""
    from di2_trl.recipes import train_stage

    class Stop(Exception):
        pass

    def stop(_):
        raise Stop

    seen = []
    monkeypatch.setattr(train_stage, "set_torch_threads", lambda n, busy_processes: seen.append((n, busy_processes)))
    monkeypatch.setattr(train_stage, "deterministic_algorithms", stop)

    class Cfg:
        num_threads = 0
        steps = 1
        deterministic = False

    class Run:
        optimizer = scheduler = average = None

    for requested, local_world in ((0, "1"), (3, "1"), (0, "2")):
        Cfg.num_threads = requested
        monkeypatch.setenv("LOCAL_WORLD_SIZE", local_world)  # torchrun's ranks on this machine
        with pytest.raises(Stop):
            train_stage.train_loop(Run(), None, [], lambda: None, lambda: [], Cfg(), "t", None)
    assert seen == [(0, 0), (3, 0), (0, 1)]


@pytest.mark.parametrize(("overlap", "requested", "want"), [(False, 0, 2), (True, 0, 1), (True, 2, 2)])
def test_cache_build_threads(cores, keep_threads, tmp_path, monkeypatch, overlap, requested, want):
    """The feature-cache build runs at the rule's count (its read-ahead thread counted busy) and restores the
    caller's count after."""
    from di2_trl.data import cache
    from di2_trl.data.storage import open_dataset
    from di2_trl.data.synthetic import make_synthetic_dataset
    from tests.test_data_cache import make_encoder

    cores(2)
    seen = []
    build = cache._build
    monkeypatch.setattr(cache, "_build", lambda *a, **kw: seen.append(torch.get_num_threads()) or build(*a, **kw))
    torch.set_num_threads(1 if want == 2 else 2)
    before = torch.get_num_threads()
    ds = open_dataset(make_synthetic_dataset(tmp_path / "d", episodes_per_task=1, tasks=1, lengths=(5,), size=16))
    cache.build_feature_cache(ds, make_encoder(), progress=False, overlap=overlap, num_threads=requested)
    assert seen == [want] and torch.get_num_threads() == before


@pytest.mark.parametrize(("workers", "requested", "want"), [(2, None, 2), (3, None, 1), (1 + 1, 1, 1)])
def test_eval_driver_counts_its_workers(cores, monkeypatch, workers, requested, want):
    """The evaluation driver runs the batched policy beside ``workers`` env processes: its threads are the
    cores they leave (at least 1), an explicit count wins."""
    from di2_trl.evaluation import driver

    cores(4)
    seen = {}

    class Stop(Exception):
        pass

    def fake_env(n, fns, **kw):
        seen.update(kw, n=n)
        raise Stop

    monkeypatch.setattr(driver, "SleepyParallelEnv", fake_env)
    items = [(f"t{i}", i) for i in range(workers)]
    with pytest.raises(Stop):
        next(driver.run_episodes(items, lambda s: None, None, workers=workers, num_threads=requested))
    assert seen["n"] == workers and seen["num_threads"] == want
