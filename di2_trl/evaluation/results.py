"""The on-disk format of evaluation results (``results.json`` in an eval run directory) and of one
finished episode (``episodes/<suite>__<task>__NN.json``), and their strict reading: a record that is
not what ``evaluate`` writes raises :class:`EvalRecordError` naming the file and the field, never
counts (a ``"success": "no"`` would be a truthy success, a record of another task would inflate its
trials)."""

from __future__ import annotations

import math
from collections import Counter, defaultdict
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from di2_trl.evaluation.stats import Rate, rate_of
from di2_trl.io import atomic_write_json, read_json

FORMAT = "di2-eval/1"
RESULTS_FILE = "results.json"
MODALITIES = ("rgb", "rgbd")

# why an episode failed (Episode.failure; "" for a success)
TIMEOUT = "timeout"  # the step limit came first
DIVERGED = "diverged"  # the physics diverged (envs.env.DIVERGENCE_WARNINGS, a non-finite state)
NONFINITE_ACTION = "non-finite action"  # the policy emitted a NaN/inf action
FAILURES = (TIMEOUT, DIVERGED, NONFINITE_ACTION)


class EvalRecordError(ValueError):
    """An evaluation record (an episode file or ``results.json``) that is not what ``evaluate`` writes."""


def _derived_failure(success: bool, diverged: bool) -> str:
    """The failure reason of a record written before ``failure`` existed (it then had no non-finite actions:
    those raised and stopped the evaluation)."""
    return "" if success else (DIVERGED if diverged else TIMEOUT)


@dataclass(frozen=True)
class Episode:
    task: str  # "suite/task"
    init_index: int  # index into the task's fixed evaluation initial states
    init_seed: int
    success: bool
    steps: int
    ret: float
    diverged: bool = False
    # "" for a success, else one of FAILURES; None: derived from success / diverged (records of before it)
    failure: str | None = None

    def __post_init__(self) -> None:
        if self.failure is None:
            object.__setattr__(self, "failure", _derived_failure(self.success, self.diverged))
        problem = _failure_problem(self.success, self.diverged, self.failure)
        if problem:
            raise ValueError(f"episode {self.task} #{self.init_index}: {problem}")

    @property
    def suite(self) -> str:
        return self.task.split("/", 1)[0]

    @property
    def trial(self) -> tuple[str, int]:
        return (self.task, self.init_index)


def _failure_problem(success: bool, diverged: bool, failure: Any) -> str:
    if failure not in ("", *FAILURES):
        return f"field 'failure' must be one of {['', *FAILURES]}, got {failure!r}"
    if success and failure:
        return f"fields 'success' and 'failure' disagree: a success has failure '', got {failure!r}"
    if not success and not failure:
        return f"fields 'success' and 'failure' disagree: a failed episode names its reason, one of {list(FAILURES)}"
    if diverged != (failure == DIVERGED):
        return f"fields 'diverged' ({diverged}) and 'failure' ({failure!r}) disagree"
    return ""


_REQUIRED = ("task", "init_index", "init_seed", "success", "steps", "ret")
_OPTIONAL = ("diverged", "failure")


def _is_int(v: Any) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


def episode_from_record(rec: Any, where: str, *, task: str | None = None, init_index: int | None = None) -> Episode:
    """The :class:`Episode` of one record as read from JSON, checked strictly: JSON booleans for ``success``
    and ``diverged``, integers for ``init_index``, ``init_seed`` and ``steps`` (>= 0), a finite number for
    ``ret``, a known task, ``init_index`` within its evaluation initial states and ``init_seed`` the one at
    that index, a ``failure`` that agrees with ``success`` / ``diverged`` (derived when absent), no unknown
    field; ``task`` / ``init_index``: what the record's file name says. Raises :class:`EvalRecordError`
    naming ``where`` (the file, and the entry in it) and the field."""
    from di2_trl import envs
    def bad(msg: str) -> EvalRecordError:
        return EvalRecordError(f"{where}: {msg}")

    if not isinstance(rec, dict):
        raise bad(f"an episode record must be a JSON object, got {type(rec).__name__}")
    missing = [k for k in _REQUIRED if k not in rec]
    if missing:
        raise bad(f"missing field(s) {missing}")
    unknown = sorted(k for k in rec if k not in _REQUIRED + _OPTIONAL)
    if unknown:
        raise bad(f"unknown field(s) {unknown} (an episode record has {list(_REQUIRED + _OPTIONAL)})")
    name = rec["task"]
    if not isinstance(name, str):
        raise bad(f"field 'task' must be a string, got {name!r}")
    try:
        seeds = list(envs.get_task(name).eval_seeds)
    except (KeyError, ValueError) as err:
        raise bad(f"field 'task': {err.args[0] if err.args else err}") from None
    for k in ("success", "diverged"):
        if k in rec and not isinstance(rec[k], bool):
            raise bad(f"field '{k}' must be a JSON boolean (true/false), got {rec[k]!r}")
    for k in ("init_index", "init_seed", "steps"):
        if not _is_int(rec[k]):
            raise bad(f"field '{k}' must be an integer, got {rec[k]!r}")
    idx = rec["init_index"]
    if not 0 <= idx < len(seeds):
        raise bad(f"field 'init_index' {idx} is outside [0, {len(seeds)}) (the task's evaluation initial states)")
    if rec["init_seed"] != seeds[idx]:
        raise bad(f"field 'init_seed' {rec['init_seed']} is not {name}'s evaluation seed {seeds[idx]} at "
                  f"init_index {idx}")
    if rec["steps"] < 0:
        raise bad(f"field 'steps' must be >= 0, got {rec['steps']}")
    ret = rec["ret"]
    if isinstance(ret, bool) or not isinstance(ret, int | float) or not math.isfinite(ret):
        raise bad(f"field 'ret' must be a finite number, got {ret!r}")
    success, diverged = rec["success"], rec.get("diverged", False)
    failure = rec.get("failure", _derived_failure(success, diverged))
    if not isinstance(failure, str):
        raise bad(f"field 'failure' must be a string, got {failure!r}")
    problem = _failure_problem(success, diverged, failure)
    if problem:
        raise bad(problem)
    if task is not None and name != task:
        raise bad(f"field 'task' is {name!r}, but the file name says {task!r}")
    if init_index is not None and idx != init_index:
        raise bad(f"field 'init_index' is {idx}, but the file name says {init_index}")
    return Episode(task=name, init_index=idx, init_seed=rec["init_seed"], success=success, steps=rec["steps"],
                   ret=float(ret), diverged=diverged, failure=failure)


@dataclass
class EvalResults:
    variant: str
    modality: str  # "rgb" | "rgbd"
    checkpoint: str
    depth_noise: float = 0.0
    label: str = ""  # how the method is named in reports; defaults to the variant's paper name
    episodes: list[Episode] = field(default_factory=list)
    meta: dict[str, Any] = field(default_factory=dict)
    # the file it was loaded from (not saved): how reports name a run
    source: str = field(default="", compare=False)

    @property
    def name(self) -> str:
        """The run as reports name it: the file it was read from, else its checkpoint."""
        return self.source or self.checkpoint

    def per_task(self) -> dict[str, Rate]:
        groups: dict[str, list[bool]] = defaultdict(list)
        for ep in self.episodes:
            groups[ep.task].append(ep.success)
        return {t: rate_of(v) for t, v in sorted(groups.items())}

    def per_suite(self) -> dict[str, Rate]:
        groups: dict[str, list[bool]] = defaultdict(list)
        for ep in self.episodes:
            groups[ep.suite].append(ep.success)
        return {s: rate_of(v) for s, v in sorted(groups.items())}

    def overall(self) -> Rate:
        return rate_of(ep.success for ep in self.episodes)

    def trials(self) -> dict[tuple[str, int], bool]:
        return {ep.trial: ep.success for ep in self.episodes}

    def failures(self) -> dict[str, int]:
        """Failed episodes per reason (every reason of :data:`FAILURES`, zeros included)."""
        counts = Counter(ep.failure for ep in self.episodes if not ep.success)
        return {r: counts.get(r, 0) for r in FAILURES}

    def failures_per_task(self) -> dict[str, dict[str, int]]:
        """Failed episodes per task and reason."""
        counts = Counter((ep.task, ep.failure) for ep in self.episodes if not ep.success)
        return {t: {r: counts.get((t, r), 0) for r in FAILURES} for t in sorted({ep.task for ep in self.episodes})}

    def to_dict(self) -> dict[str, Any]:
        return {
            "format": FORMAT,
            "variant": self.variant,
            "modality": self.modality,
            "checkpoint": self.checkpoint,
            "depth_noise": self.depth_noise,
            "label": self.label,
            "meta": self.meta,
            "tasks": {t: r.to_dict() for t, r in self.per_task().items()},
            "suites": {s: r.to_dict() for s, r in self.per_suite().items()},
            "overall": self.overall().to_dict(),
            "failures": self.failures(),
            "task_failures": self.failures_per_task(),
            "episodes": [asdict(ep) for ep in self.episodes],
        }

    def save(self, run_dir: str | Path) -> Path:
        path = Path(run_dir) / RESULTS_FILE
        atomic_write_json(path, self.to_dict())
        return path

    @classmethod
    def load(cls, path: str | Path) -> EvalResults:
        """Read ``results.json`` (or the one in a run directory), checked strictly: each episode as in
        :func:`episode_from_record`, no trial twice, and the stored summaries (``tasks``, ``suites``,
        ``overall``, ``failures``, where present) equal to what the episodes give. Raises
        :class:`EvalRecordError` naming the file and the field."""
        path = Path(path)
        if path.is_dir():
            path = path / RESULTS_FILE
        try:
            data = read_json(path, "evaluation results")
        except ValueError as err:  # not JSON (or NaN in it): a record evaluate never writes
            raise EvalRecordError(str(err)) from err
        if not isinstance(data, dict) or data.get("format") != FORMAT:
            found = data.get("format") if isinstance(data, dict) else type(data).__name__
            raise EvalRecordError(f"{path}: not an evaluation result of format {FORMAT!r} (found {found!r})")

        def bad(msg: str) -> EvalRecordError:
            return EvalRecordError(f"{path}: {msg}")

        missing = [k for k in ("variant", "modality", "checkpoint", "episodes") if k not in data]
        if missing:
            raise bad(f"malformed evaluation results: missing field(s) {missing}")
        for k in ("variant", "checkpoint", "label"):
            if not isinstance(data.get(k, ""), str):
                raise bad(f"field '{k}' must be a string, got {data[k]!r}")
        if data["modality"] not in MODALITIES:
            raise bad(f"field 'modality' must be one of {list(MODALITIES)}, got {data['modality']!r}")
        noise = data.get("depth_noise", 0.0)
        if isinstance(noise, bool) or not isinstance(noise, int | float) or not math.isfinite(noise) or noise < 0:
            raise bad(f"field 'depth_noise' must be a finite number >= 0, got {noise!r}")
        if not isinstance(data.get("meta", {}), dict):
            raise bad(f"field 'meta' must be a JSON object, got {data['meta']!r}")
        if not isinstance(data["episodes"], list):
            raise bad(f"field 'episodes' must be a list, got {type(data['episodes']).__name__}")
        episodes, seen = [], {}
        for i, rec in enumerate(data["episodes"]):
            ep = episode_from_record(rec, f"{path}: episodes[{i}]")
            if ep.trial in seen:
                raise bad(f"episodes[{i}] and episodes[{seen[ep.trial]}] are both {ep.task} init_index "
                          f"{ep.init_index}: a trial is counted once")
            seen[ep.trial] = i
            episodes.append(ep)
        res = cls(variant=data["variant"], modality=data["modality"], checkpoint=data["checkpoint"],
                  depth_noise=float(noise), label=data.get("label", ""), episodes=episodes,
                  meta=data.get("meta", {}), source=str(path.parent))
        # the summaries are derived data: one that disagrees with the episodes was edited or damaged
        counts = {"tasks": {t: (r.successes, r.trials) for t, r in res.per_task().items()},
                  "suites": {s: (r.successes, r.trials) for s, r in res.per_suite().items()}}
        for k, want in counts.items():
            if k in data:
                got = data[k]
                stored = ({n: (v.get("successes"), v.get("trials")) for n, v in got.items() if isinstance(v, dict)}
                          if isinstance(got, dict) else None)
                if stored != want:
                    raise bad(f"field '{k}' {_counts_text(stored)} disagrees with the episodes {_counts_text(want)}")
        if "overall" in data:
            o = data["overall"]
            stored_o = (o.get("successes"), o.get("trials")) if isinstance(o, dict) else o
            want_o = (res.overall().successes, res.overall().trials)
            if stored_o != want_o:
                raise bad(f"field 'overall' (successes, trials) {stored_o} disagrees with the episodes {want_o}")
        for k, want_f in (("failures", res.failures()), ("task_failures", res.failures_per_task())):
            if k in data and data[k] != want_f:
                raise bad(f"field '{k}' {data[k]!r} disagrees with the episodes {want_f!r}")
        return res


def nonfinite_episodes(res: EvalResults) -> list[str]:
    """``task #index`` of the episodes that ended on a NaN/inf action of the policy."""
    return [f"{ep.task} #{ep.init_index}" for ep in res.episodes if ep.failure == NONFINITE_ACTION]


def _counts_text(counts: dict[str, tuple[Any, Any]] | None) -> str:
    if counts is None:
        return "(not an object)"
    return "{" + ", ".join(f"{n}: {s}/{t}" for n, (s, t) in sorted(counts.items())) + "}"
