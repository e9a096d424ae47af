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
    monkeypatch.setattr(train_stage, "set_torch_threads", lambda n: seen.append(n) or 1)
    monkeypatch.setattr(train_stage, "deterministic_algorithms", stop)

    class Cfg:
        num_threads = 0
        steps = 1
        deterministic = False

    class Run:
        optimizer = scheduler = None

    for requested in (0, 3):
        Cfg.num_threads = requested
        with pytest.raises(Stop):
            train_stage.train_loop(Run(), None, [], lambda: None, lambda: [], Cfg(), "t", None)
    assert seen == [0, 3]
