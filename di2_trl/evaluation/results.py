"""The on-disk format of evaluation results (``results.json`` in an eval run directory)."""

from __future__ import annotations

from collections import defaultdict
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from di2_trl.evaluation.stats import Rate, rate_of
from di2_trl.io import atomic_write_json, read_json

FORMAT = "di2-eval/1"
RESULTS_FILE = "results.json"


@dataclass(frozen=True)
class Episode:
    task: str  # "suite/task"
    init_index: int  # index into the task's fixed evaluation initial states
    init_seed: int
    success: bool
    steps: int
    ret: float
    diverged: bool = False

    @property
    def suite(self) -> str:
        return self.task.split("/", 1)[0]

    @property
    def trial(self) -> tuple[str, int]:
        return (self.task, self.init_index)


@dataclass
class EvalResults:
    variant: str
    modality: str  # "rgb" | "rgbd"
    checkpoint: str
    depth_noise: float = 0.0
    label: str = ""  # how the method is named in reports; defaults to the variant's paper name
    episodes: list[Episode] = field(default_factory=list)
    meta: dict[str, Any] = field(default_factory=dict)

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
            "episodes": [asdict(ep) for ep in self.episodes],
        }

    def save(self, run_dir: str | Path) -> Path:
        path = Path(run_dir) / RESULTS_FILE
        atomic_write_json(path, self.to_dict())
        return path

    @classmethod
    def load(cls, path: str | Path) -> EvalResults:
        path = Path(path)
        if path.is_dir():
            path = path / RESULTS_FILE
        data = read_json(path, "evaluation results")
        if not isinstance(data, dict) or data.get("format") != FORMAT:
            found = data.get("format") if isinstance(data, dict) else type(data).__name__
            raise ValueError(f"{path}: not an evaluation result of format {FORMAT!r} (found {found!r})")
        try:
            episodes = [Episode(**ep) for ep in data["episodes"]]
            return cls(
                variant=data["variant"],
                modality=data["modality"],
                checkpoint=data["checkpoint"],
                depth_noise=float(data.get("depth_noise", 0.0)),
                label=data.get("label", ""),
                episodes=episodes,
                meta=data.get("meta", {}),
            )
        except (KeyError, TypeError) as err:
            raise ValueError(f"{path}: malformed evaluation results ({err})") from err
