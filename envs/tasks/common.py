"""Helpers to compose tasks: object sets, samplers and instructions."""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence

import numpy as np

from di2_trl.envs.tasks.spec import (
    REGION_HIGH,
    REGION_LOW,
    Drawer,
    Layout,
    Place,
    PlacementError,
    Push,
    Sampler,
    Stage,
    TaskSpec,
    footprint,
    scatter,
)
from di2_trl.envs.world import ObjSpec

CAB_DRAWER_OPEN = 0.13


def cube(color: str, size: str = "medium") -> ObjSpec:
    return ObjSpec("cube", f"{color}_cube" if size == "medium" else f"{size}_{color}_cube", color, size)


def can(color: str) -> ObjSpec:
    return ObjSpec("can", f"{color}_can", color)


def bowl(color: str, name: str | None = None) -> ObjSpec:
    return ObjSpec("bowl", name or f"{color}_bowl", color)


def plate(color: str = "white") -> ObjSpec:
    return ObjSpec("plate", f"{color}_plate", color)


def basket(color: str = "brown") -> ObjSpec:
    return ObjSpec("basket", "basket", color)


def zone(color: str) -> ObjSpec:
    return ObjSpec("zone", f"{color}_zone", color)


def cabinet(color: str = "white") -> ObjSpec:
    return ObjSpec("cabinet", "cabinet", color)


def pushed_pair(rng: np.random.Generator, obj: ObjSpec, zn: ObjSpec, fixed: Layout,
                specs: Sequence[ObjSpec]) -> Layout:
    """Place ``obj`` and its target ``zn`` 11-16 cm apart with room behind ``obj`` to push from."""
    for _ in range(500):
        out = scatter(rng, [obj], fixed, margin=0.02)
        x, y, _ = out[obj.name]
        a = rng.uniform(-math.pi, math.pi)
        dist = rng.uniform(0.11, 0.16)
        zx, zy = x + math.cos(a) * dist, y + math.sin(a) * dist
        bx, by = x - math.cos(a) * 0.08, y - math.sin(a) * 0.08
        if not (REGION_LOW[0] <= zx <= REGION_HIGH[0] and REGION_LOW[1] <= zy <= REGION_HIGH[1]):
            continue
        if not (0.3 <= bx and abs(by) < 0.32):
            continue
        # nothing already placed on the push path or behind the object
        by_name = {s.name: s for s in specs}
        clear = True
        for n, (ox, oy, _) in fixed.items():
            r = footprint(by_name[n]) if n in by_name else 0.05
            if by_name.get(n) is not None and by_name[n].kind == "cabinet":
                ox, r = ox - 0.14, 0.2  # the open drawer and the hand around it
            for t in np.linspace(-0.6, 1.0, 9):
                px, py = x + (zx - x) * t, y + (zy - y) * t
                if math.hypot(px - ox, py - oy) < r + 0.045:
                    clear = False
        if clear:
            out[zn.name] = (zx, zy, 0.0)
            return out
    raise PlacementError("no room for a push path")


def default_sampler(
    specs: Sequence[ObjSpec],
    *,
    cabinet_at: tuple[float, float] | None = None,
    drawer: float = 0.0,
    basket_region: tuple[tuple[float, float], tuple[float, float]] | None = None,
    push: tuple[str, str] | None = None,
    regions: dict[str, tuple[tuple[float, float], tuple[float, float]]] | None = None,
    check: Callable[[Layout], bool] | None = None,
) -> Sampler:
    """Random collision-free layout: cabinet first (jittered), basket, push pair, then the rest."""
    specs = tuple(specs)
    by_name = {s.name: s for s in specs}

    def sample(rng: np.random.Generator) -> tuple[Layout, dict[str, float]]:
        for _ in range(50):
            try:
                fixed: Layout = {}
                drawers: dict[str, float] = {}
                for s in specs:
                    if s.kind == "cabinet":
                        cx, cy = cabinet_at or (0.74, 0.17)
                        fixed[s.name] = (cx + rng.uniform(-0.015, 0.015), cy + rng.uniform(-0.02, 0.02), 0.0)
                        drawers[s.name] = drawer
                for s in specs:
                    if s.kind == "basket":
                        lo, hi = basket_region or ((0.5, -0.2), (0.58, 0.2))
                        fixed.update(scatter(rng, [s], fixed, region=(lo, hi)))
                if push is not None:
                    fixed.update(pushed_pair(rng, by_name[push[0]], by_name[push[1]], fixed, specs))
                out = scatter(rng, specs, fixed, regions=regions, check=check, tries=200)
                return out, drawers
            except PlacementError:
                continue
        raise PlacementError(f"no layout for {[s.name for s in specs]}")

    return sample


def phrase(name: str) -> str:
    """'red_cube' -> 'red cube', 'small_red_cube' -> 'small red cube'."""
    return name.replace("_", " ")


def place_instruction(st: Place) -> str:
    t = phrase(st.target)
    if st.target == "cabinet":
        return f"put the {phrase(st.obj)} in the drawer"
    if st.target.endswith("_cube"):
        return f"stack the {phrase(st.obj)} on the {t}"
    if st.relation == "in":
        return f"put the {phrase(st.obj)} in the {t}"
    return f"put the {phrase(st.obj)} on the {t}"


def stage_instruction(st: Stage) -> str:
    if isinstance(st, Place):
        return place_instruction(st)
    if isinstance(st, Push):
        return f"push the {phrase(st.obj)} onto the {phrase(st.zone).replace(' zone', ' mark')}"
    return "open the drawer" if st.open else "close the drawer"


def max_steps_for(stages: Sequence[Stage]) -> int:
    per = {Place: 200, Push: 180, Drawer: 140}
    return int(sum(per[type(s)] for s in stages))


def make_task(suite: str, name: str, objects: Sequence[ObjSpec], stages: Sequence[Stage], sampler: Sampler,
              instruction: str | None = None, layout_key: str = "") -> TaskSpec:
    instr = instruction or " and ".join(stage_instruction(s) for s in stages)
    return TaskSpec(f"{suite}/{name}", instr, tuple(objects), sampler, tuple(stages), max_steps_for(stages),
                    layout_key=layout_key)
