"""Collector-based evaluation, statistics, reports and analyses.

``make_eval_env`` (a task's env with every transform a checkpoint's policy needs) and ``load_for_eval`` (its
deployment chain) are imported from their modules on first use, so that importing a submodule stays light.
"""

from __future__ import annotations

from typing import Any

__all__ = ["load_for_eval", "make_eval_env"]


def __getattr__(name: str) -> Any:
    if name == "make_eval_env":
        from di2_trl.evaluation.eval_env import make_eval_env

        return make_eval_env
    if name == "load_for_eval":
        from di2_trl.evaluation.loading import load_for_eval

        return load_for_eval
    raise AttributeError(f"module 'di2_trl.evaluation' has no attribute {name!r}")
