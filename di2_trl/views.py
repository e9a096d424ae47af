"""The front camera's framing as recorded by datasets (manifest ``env``) and checkpoints (``extra["env"]``),
and the refusal to mix them. The framings themselves are in :data:`di2_trl.envs.cameras.FRONT_VIEWS`; this
module imports nothing heavy, so the data and evaluation code can check a record without MuJoCo."""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

FRONT_VIEW_NAMES: tuple[str, ...] = ("v1", "agentview")
DEFAULT_FRONT_VIEW = "v1"  # what every dataset and checkpoint made before the setting existed was rendered with


class FrontViewMismatch(ValueError):
    """Data or a policy of one front-camera framing used with another; the message names both."""


def recorded_front_view(env: Mapping[str, Any] | None) -> str:
    """The framing an env-config record was made with (no record, or no ``front_view`` key: ``"v1"``)."""
    view = (env or {}).get("front_view") or DEFAULT_FRONT_VIEW
    return str(view)


def check_same_front_view(records: Mapping[str, Mapping[str, Any] | None], what: str) -> str:
    """The one framing of ``records`` (source name -> env-config record); several refused, naming each."""
    views = {name: recorded_front_view(env) for name, env in records.items()}
    distinct = sorted(set(views.values()))
    if len(distinct) > 1:
        listed = "; ".join(f"{name}: front_view={view!r}" for name, view in views.items())
        raise FrontViewMismatch(f"{what} mixes front-camera framings ({listed}); use data of one framing "
                                "(re-collect with `di2 collect --front-view ...`)")
    return distinct[0] if distinct else DEFAULT_FRONT_VIEW


def eval_front_view(recorded: Mapping[str, Any] | None, requested: str | None, *, allow_change: bool,
                    source: str) -> str:
    """The framing to evaluate a checkpoint in: its training data's, or ``requested``; a different one only
    with ``allow_change`` (the policy never saw that view)."""
    trained = recorded_front_view(recorded)
    if requested is None or requested == trained:
        return trained
    if requested not in FRONT_VIEW_NAMES:
        raise ValueError(f"front_view must be one of {list(FRONT_VIEW_NAMES)}, got {requested!r}")
    if not allow_change:
        raise FrontViewMismatch(f"{source}: the policy was trained on front_view={trained!r} images, the evaluation "
                                f"asks for front_view={requested!r}; pass --allow-front-view-change (EvalConfig."
                                "allow_front_view_change) to evaluate it in a view it never saw")
    return requested
