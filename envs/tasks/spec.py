"""Task specification: name, instruction, object set, initial-state sampler, stages, success."""

from __future__ import annotations

import math
import zlib
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np

from di2_trl.envs.objects import CAB_HALF, CUBE_SIZES
from di2_trl.envs.state import SceneState
from di2_trl.envs.world import ObjSpec

N_EVAL_SEEDS = 50
EVAL_SEED_BASE = 1_000_000_000  # evaluation seeds live at and above this; demonstration seeds below
EVAL_SEED_STRIDE = 1_000

# where movable objects may be placed (reachable, in both cameras' view)
REGION_LOW = (0.34, -0.27)
REGION_HIGH = (0.66, 0.27)


# --- stages: one skill each; a task's success is all its stages' predicates at once ---------------
@dataclass(frozen=True)
class Place:
    obj: str
    target: str  # plate, cube (stack), bowl, basket or cabinet (into the open drawer)
    relation: str = "on"  # "on" or "in"


@dataclass(frozen=True)
class Push:
    obj: str
    zone: str


@dataclass(frozen=True)
class Drawer:
    cabinet: str
    open: bool


Stage = Place | Push | Drawer

# Sampler: fills in a layout, returns {name: (x, y, yaw)} and a drawer opening per cabinet
Layout = dict[str, tuple[float, float, float]]
Sampler = Callable[[np.random.Generator], tuple[Layout, dict[str, float]]]


@dataclass
class TaskSpec:
    name: str  # "suite/task"
    instruction: str
    objects: tuple[ObjSpec, ...]
    sampler: Sampler
    stages: tuple[Stage, ...]
    max_steps: int
    index: int = 0  # global index, fixes the evaluation seeds
    eval_seeds: tuple[int, ...] = field(default=())
    # tasks with the same key share one nominal layout (``goal``: one layout, ten goals); "" = own
    layout_key: str = ""

    @property
    def suite(self) -> str:
        return self.name.split("/", 1)[0]

    def object_names(self) -> list[str]:
        return [o.name for o in self.objects]


def eval_seeds_for(index: int) -> tuple[int, ...]:
    start = EVAL_SEED_BASE + index * EVAL_SEED_STRIDE
    return tuple(range(start, start + N_EVAL_SEEDS))


# --- predicates ------------------------------------------------------------------------------
def _released(s: SceneState, obj: str) -> bool:
    return not s.any_pad_touch(obj) and s.speed(obj) < 0.05


def stage_done(s: SceneState, st: Stage) -> bool:
    if isinstance(st, Drawer):
        q = s.drawer(st.cabinet)
        return q > 0.10 if st.open else q < 0.01
    if isinstance(st, Push):
        d = s.pos(st.obj)[:2] - s.pos(st.zone)[:2]
        return bool(np.linalg.norm(d) < s.objects[st.zone].extra["zone_radius"] * 0.75) and _released(s, st.obj)
    o = s.objects[st.obj]
    t = s.objects[st.target]
    p, q = s.pos(st.obj), s.pos(st.target)
    dxy = p[:2] - q[:2]
    if not _released(s, st.obj):
        return False
    if t.kind == "plate":
        ok_xy = np.linalg.norm(dxy) < t.extra["plate_radius"] - 0.015
        return bool(ok_xy and abs(p[2] - (q[2] + t.top + o.half_height)) < 0.02)
    if t.kind == "cube":
        ok_xy = np.linalg.norm(dxy) < t.grasp_half_width
        return bool(ok_xy and abs(p[2] - (q[2] + t.top + o.half_height)) < 0.012)
    if t.kind == "bowl":
        ok_xy = np.linalg.norm(dxy) < t.extra["inner_radius"]
        return bool(ok_xy and p[2] < q[2] + t.top + o.half_height - 0.005)
    if t.kind == "basket":
        c, sn = math.cos(s.yaw(st.target)), math.sin(s.yaw(st.target))
        lx, ly = c * dxy[0] + sn * dxy[1], -sn * dxy[0] + c * dxy[1]
        inner = t.extra["inner_half"]
        return bool(abs(lx) < inner and abs(ly) < inner and p[2] < t.top)
    if t.kind == "cabinet":
        # inside the drawer box, which moves with the drawer
        dq = s.drawer(st.target)
        lx = dxy[0] + dq
        return bool(abs(lx) < t.extra["drawer_half_x"] and abs(dxy[1]) < CAB_HALF[1] - 0.015
                    and p[2] < 2 * CAB_HALF[2] and dq > 0.05)
    raise ValueError(f"no 'place {st.relation}' predicate for a {t.kind}")


def task_success(s: SceneState, task: TaskSpec) -> bool:
    return all(stage_done(s, st) for st in task.stages)


# --- samplers --------------------------------------------------------------------------------
def footprint(spec: ObjSpec) -> float:
    return {
        "cube": CUBE_SIZES.get(spec.size, 0.021) * 1.45,
        "can": 0.03,
        "bowl": 0.042,
        "plate": 0.07,
        "basket": 0.115,
        "zone": 0.04,
        "cabinet": 0.16,
    }[spec.kind]


class PlacementError(RuntimeError):
    pass


def scatter(
    rng: np.random.Generator,
    specs: Sequence[ObjSpec],
    fixed: Layout | None = None,
    *,
    region: tuple[tuple[float, float], tuple[float, float]] = (REGION_LOW, REGION_HIGH),
    regions: dict[str, tuple[tuple[float, float], tuple[float, float]]] | None = None,
    keepout: Sequence[tuple[float, float, float]] = (),
    check: Callable[[Layout], bool] | None = None,
    margin: float = 0.012,
    tries: int = 2000,
) -> Layout:
    """Collision-free random placement of ``specs`` around the already ``fixed`` ones.

    Footprints are circles; a cabinet's circle sits in front of it to keep the drawer's path free.
    Objects already in ``fixed`` keep their place.
    ``keepout`` are extra (x, y, r) circles; ``check`` can reject a finished layout.
    """
    by_name = {s.name: s for s in specs}
    fixed = dict(fixed or {})
    for _ in range(tries):
        out = dict(fixed)
        circles = [(*_centre(by_name.get(n), v), _radius(by_name.get(n))) for n, v in fixed.items()]
        circles += list(keepout)
        ok = True
        for spec in specs:
            if spec.name in out:
                continue
            lo, hi = (regions or {}).get(spec.name, region)
            r = footprint(spec)
            for _ in range(200):
                x, y = rng.uniform(lo[0], hi[0]), rng.uniform(lo[1], hi[1])
                if all(math.hypot(x - cx, y - cy) > r + cr + margin for cx, cy, cr in circles):
                    break
            else:
                ok = False
                break
            yaw = float(rng.uniform(-math.pi, math.pi)) if spec.kind in ("cube", "can", "bowl", "plate") else 0.0
            out[spec.name] = (float(x), float(y), yaw)
            circles.append((x, y, r))
        if ok and (check is None or check(out)):
            return out
    raise PlacementError(f"could not place {[s.name for s in specs]} without collisions after {tries} tries")


def _centre(spec: ObjSpec | None, v: tuple[float, float, float]) -> tuple[float, float]:
    if spec is not None and spec.kind == "cabinet":
        return (v[0] - 0.14, v[1])
    return (v[0], v[1])


def _radius(spec: ObjSpec | None) -> float:
    return footprint(spec) if spec is not None else 0.05


# --- LIBERO-style placement: a fixed nominal layout per task, jittered per episode ---------------
_NOMINAL: dict[str, tuple[Layout, dict[str, float]]] = {}


def nominal_layout(task: TaskSpec) -> tuple[Layout, dict[str, float]]:
    """The task's own sampler, drawn once from a seed fixed by its layout key (stable across runs)."""
    key = task.layout_key or task.name
    if task.name not in _NOMINAL:
        rng = np.random.default_rng(zlib.crc32(key.encode()))
        for _ in range(20):
            try:
                _NOMINAL[task.name] = task.sampler(rng)
                break
            except PlacementError:
                continue
        else:  # pragma: no cover - samplers are tested on every task
            raise PlacementError(f"{task.name}: no nominal layout")
    layout, drawers = _NOMINAL[task.name]
    return dict(layout), dict(drawers)


def jittered_layout(
    task: TaskSpec, rng: np.random.Generator, jitter: float, yaw_jitter: float, tries: int = 200
) -> tuple[Layout, dict[str, float]]:
    """The nominal layout with every object moved by U(±jitter) m and turned by U(±yaw_jitter) rad.

    LIBERO samples each object in a small region around a per-task layout; a layout scattered over
    the whole table needs far more demonstrations to learn than a CPU budget allows. Collisions are
    re-drawn; after ``tries`` failures the nominal layout (collision-free by construction) is used.
    A cabinet moves by a third of the jitter and keeps its yaw.
    """
    nominal, drawers = nominal_layout(task)
    by_name = {s.name: s for s in task.objects}
    for _ in range(tries):
        out: Layout = {}
        for name, (x, y, yaw) in nominal.items():
            spec = by_name.get(name)
            cab = spec is not None and spec.kind == "cabinet"
            j = jitter / 3 if cab else jitter
            dx, dy = rng.uniform(-j, j, size=2)
            dyaw = 0.0 if cab else rng.uniform(-yaw_jitter, yaw_jitter)
            out[name] = (float(x + dx), float(y + dy), float(yaw + dyaw))
        circles = [(*_centre(by_name.get(n), v), _radius(by_name.get(n))) for n, v in out.items()]
        if all(
            math.hypot(a[0] - b[0], a[1] - b[1]) > a[2] + b[2] + 0.004
            for i, a in enumerate(circles) for b in circles[i + 1:]
        ):
            return out, drawers
    return nominal, drawers
