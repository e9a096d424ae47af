"""The ``slow`` marker: the test files that start processes or clusters or run whole studies (torchrun ranks, a
local Ray instance, the study, the quickstart). ``python -m pytest -q tests`` (the README's command) runs
everything; ``python -m pytest -q -m "not slow" tests`` is the fast subset for development (docs/TRAINING.md)."""

from __future__ import annotations

from pathlib import Path

import pytest

SLOW_FILES = {
    "test_ddp.py",  # torchrun ranks
    "test_ray_backend.py",  # a local Ray instance
    "test_reproduce.py",  # the study at a tiny scale
    "test_reproduce_ray.py",
    "test_reproduce_seeds.py",
    "test_quickstart.py",  # the quickstart end to end
}


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    for item in items:
        if Path(str(item.fspath)).name in SLOW_FILES:
            item.add_marker(pytest.mark.slow)


@pytest.fixture
def one_torch_thread():
    """Torch at one thread for the test (the 2-core CI machine runs env workers beside it), restored after."""
    import torch

    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)
