"""Several datasets (suites) as one, for multi-task training: a new dataset whose task table is the
union (by task name, in order of first appearance) and whose episodes are renumbered."""

from __future__ import annotations

import dataclasses
import shutil
from collections.abc import Sequence
from pathlib import Path
from typing import Any, ClassVar, Literal

from di2_trl import keys
from di2_trl.config import Config, ConfigError, load_yaml, save_yaml
from di2_trl.data.frames import DEFAULT_CHUNK, FRAMES_DIR
from di2_trl.data.manifest import CONFIG, DATA_DIR, FINAL_DIR, MANIFEST, VERIFIED, DatasetError
from di2_trl.data.storage import Dataset, open_dataset, write_dataset
from di2_trl.views import check_same_front_view


@dataclasses.dataclass
class CombineConfig(Config):
    BOUNDS: ClassVar[dict[str, str]] = {"chunk": "[1, 4096]"}
    sources: list[str] = dataclasses.field(default_factory=list)
    layout: Literal["raw", "zstd", "zlib"] = "raw"  # how the new dataset stores its images (di2_trl.data.frames)
    chunk: int = DEFAULT_CHUNK  # frames per compressed blob (compressed layouts)


class _Episodes(Sequence):
    """The episodes to write, read from their source only when asked: a compressed source is
    decoded one episode at a time, not all at once."""

    def __init__(self, items: list[tuple[Dataset, dict[str, Any], dict[str, Any]]], label_all: bool = False) -> None:
        self.items = items
        self.label_all = label_all

    def __len__(self) -> int:
        return len(self.items)

    def __getitem__(self, i: int) -> Any:  # type: ignore[override]
        if isinstance(i, slice):
            return [self[j] for j in range(*i.indices(len(self)))]
        ds, ep, info = self.items[i]
        steps = ds.rows(slice(ep["start"], ep["start"] + ep["length"]))
        if self.label_all and keys.EXPERT_ACTION not in steps.keys():
            # a clean demonstration's label is the action it executed
            steps.set(keys.EXPERT_ACTION, steps.get(keys.ACTION).clone())
        return steps, ds.final[ep["index"] : ep["index"] + 1], info


def _prepare(out: Path) -> None:
    """A new/empty directory, or the leftovers of an interrupted combine (no manifest yet), which are
    removed. Anything else is refused."""
    if not out.exists():
        return
    names = {p.name for p in out.iterdir() if not p.name.startswith(".")}
    if not names:
        return
    if MANIFEST in names or not names <= {CONFIG, DATA_DIR, FINAL_DIR, FRAMES_DIR, VERIFIED}:
        raise FileExistsError(f"{out}: output directory is not empty; refusing to overwrite")
    try:
        load_yaml(CombineConfig, out / CONFIG)
    except (ConfigError, FileNotFoundError) as err:
        raise FileExistsError(f"{out}: output directory is not empty; refusing to overwrite") from err
    for sub in (DATA_DIR, FINAL_DIR, FRAMES_DIR):
        shutil.rmtree(out / sub, ignore_errors=True)
    (out / VERIFIED).unlink(missing_ok=True)


def combine_datasets(sources: Sequence[str | Path | Dataset], out: str | Path, *, layout: str | None = "raw",
                     chunk: int = DEFAULT_CHUNK) -> Dataset:
    """Concatenate datasets with the same cameras, image sizes and keys into ``out`` (new directory),
    stored in ``layout`` (None: the sources' layout when they share one, else raw); one source converts a
    dataset from one layout to the other (``di2 convert``)."""
    dss = [s if isinstance(s, Dataset) else open_dataset(s) for s in sources]
    if not dss:
        raise ValueError("combine_datasets: no source datasets")
    if layout is None:
        layouts = {d.layout for d in dss}
        layout = layouts.pop() if len(layouts) == 1 else "raw"
    cfg = CombineConfig(sources=[str(d.root) for d in dss], layout=layout, chunk=chunk)
    out = Path(out)
    _prepare(out)
    ref = dss[0]
    # one framing of the front camera (a record without one is "v1"), refused naming each source otherwise
    check_same_front_view({str(d.root): d.manifest.get("env") for d in dss}, "combining datasets")
    for ds in dss[1:]:
        for cam in set(ref.cameras) | set(ds.cameras):
            a, b = ref.manifest["cameras"].get(cam), ds.manifest["cameras"].get(cam)
            if a is None or b is None or (a.get("height"), a.get("width")) != (b.get("height"), b.get("width")):
                raise DatasetError(f"cannot combine {ref.root} and {ds.root}: camera '{cam}' differs ({a} vs {b})")
    tasks: list[dict[str, Any]] = []
    by_name: dict[str, int] = {}
    episodes = []
    for ds in dss:
        remap = {}
        for t in ds.manifest["tasks"]:
            if t["name"] not in by_name:
                by_name[t["name"]] = len(tasks)
                tasks.append({**t, "index": len(tasks), "source": str(ds.root)})
            elif tasks[by_name[t["name"]]]["instruction"] != t["instruction"]:
                raise DatasetError(f"{ds.root}: task '{t['name']}' has another instruction than in an earlier dataset")
            else:
                for count in ("discarded", "diverged"):
                    tasks[by_name[t["name"]]][count] = tasks[by_name[t["name"]]].get(count, 0) + t.get(count, 0)
            remap[t["index"]] = by_name[t["name"]]
        for ep in ds.manifest["episodes"]:
            info = {k: v for k, v in ep.items() if k not in ("index", "start", "length")}
            info |= {"task_index": remap[ep["task_index"]], "source": str(ds.root), "source_episode": ep["index"]}
            episodes.append((ds, ep, info))
    out.mkdir(parents=True, exist_ok=True)
    save_yaml(cfg, out / CONFIG)
    extra = {
        "suite": "+".join(str(d.manifest.get("suite")) for d in dss),
        "seed": [d.manifest.get("seed") for d in dss],
        "sources": [{"dir": str(d.root), "suite": d.manifest.get("suite"), "env": d.manifest.get("env")} for d in dss],
        "env": ref.manifest.get("env"),
    }
    # datasets collected with action noise (DART) keep the expert's clean action apart; mixed with clean
    # ones, every episode needs that label
    labelled = any(keys.EXPERT_ACTION in d.data.keys() for d in dss)
    write_dataset(out, _Episodes(episodes, label_all=labelled), tasks=tasks, cameras=ref.manifest["cameras"],
                  extra=extra, where=[f"{i[2]['source']} episode {i[2]['source_episode']}" for i in episodes],
                  layout=cfg.layout, chunk=cfg.chunk)
    return open_dataset(out)
