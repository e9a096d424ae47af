"""Task registry: suites ``spatial``, ``object``, ``goal``, ``long`` (targets) and ``base`` (pre-training)."""

from __future__ import annotations

import difflib
import importlib
from functools import cache

from di2_trl.envs.tasks.spec import TaskSpec, eval_seeds_for

SUITES: tuple[str, ...] = ("spatial", "object", "goal", "long", "base")


@cache
def _registry() -> dict[str, dict[str, TaskSpec]]:
    from di2_trl.envs.tasks import goal  # noqa: PLC0415 - suites import the registry's helpers

    modules = {"goal": goal}
    for name in ("spatial", "object", "long", "base"):
        modules[name] = importlib.import_module(f"di2_trl.envs.tasks.{name}")
    reg: dict[str, dict[str, TaskSpec]] = {}
    index = 0
    for suite in SUITES:
        reg[suite] = {}
        for t in modules[suite].tasks():
            if t.name in reg[suite]:
                raise RuntimeError(f"duplicate task name {t.name}")
            t.index = index
            t.eval_seeds = eval_seeds_for(index)
            index += 1
            reg[suite][t.name] = t
    return reg


def list_suites() -> list[str]:
    return list(_registry())


def list_tasks(suite: str | None = None) -> list[str]:
    """Full task names ``suite/task``; all suites when ``suite`` is None."""
    reg = _registry()
    if suite is None:
        return [n for s in reg.values() for n in s]
    if suite not in reg:
        raise ValueError(f"unknown suite {suite!r}; valid suites: {', '.join(reg)}")
    return list(reg[suite])


def get_task(name: str) -> TaskSpec:
    reg = _registry()
    if not isinstance(name, str) or "/" not in name:
        raise ValueError(f"task name must be 'suite/task', got {name!r}; valid suites: {', '.join(reg)}")
    suite = name.split("/", 1)[0]
    if suite not in reg:
        raise ValueError(f"unknown suite {suite!r} in task {name!r}; valid suites: {', '.join(reg)}")
    if name not in reg[suite]:
        close = difflib.get_close_matches(name, list(reg[suite]), n=1)
        hint = f" (did you mean {close[0]!r}?)" if close else ""
        raise ValueError(f"unknown task {name!r}{hint}; valid tasks of {suite!r}: {', '.join(reg[suite])}")
    return reg[suite][name]


__all__ = ["SUITES", "TaskSpec", "get_task", "list_suites", "list_tasks"]
