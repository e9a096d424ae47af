"""What the front camera shows of the base tasks in each framing (EnvConfig.front_view): every object's width
in pixels and the background fraction (floor, table legs, nothing beyond the table) at 64 px, from a
segmentation render of each task's reset scene; writes the RGB renders as PNGs to look at.

    python bench/front_view.py                        # 4 base tasks, 64 px, PNGs in /tmp/front_view
    python bench/front_view.py --tasks 24 --size 128 --out runs/front_view

Measures, never asserts (tests/test_front_view.py asserts the framing's numbers on one task).
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
from PIL import Image

from di2_trl.envs.cameras import FRONT_VIEWS
from di2_trl.envs.framing import measure_front_view
from di2_trl.envs.tasks import get_task, list_tasks


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--tasks", type=int, default=4, help="the first N base tasks")
    ap.add_argument("--size", type=int, default=64)
    ap.add_argument("--out", default="/tmp/front_view", help="where the PNGs go")
    args = ap.parse_args()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    cubes: dict[str, list[int]] = {v: [] for v in FRONT_VIEWS}
    background: dict[str, list[float]] = {v: [] for v in FRONT_VIEWS}
    print(f"| task | framing | cube widths, px at {args.size} | other objects, px | background |")
    print("|---|---|---|---|---|")
    for task in list_tasks("base")[: args.tasks]:
        kinds = {o.name: o.kind for o in get_task(task).objects}
        for view in FRONT_VIEWS:
            f = measure_front_view(task, view, size=args.size)
            cube = {n: w for n, w in f.object_px.items() if kinds.get(n) == "cube"}
            other = {n: w for n, w in f.object_px.items() if kinds.get(n) != "cube"}
            cubes[view] += cube.values()
            background[view].append(f.background)
            print(f"| {task} | {view} | {cube} | {other} | {100 * f.background:.1f} % |")
            Image.fromarray(f.rgb).save(out / f"{task.replace('/', '_')}_{view}.png")
    print()
    for view in FRONT_VIEWS:
        w = np.array(cubes[view] or [0])
        print(f"{view}: cube width median {np.median(w):.1f} px (min {w.min()}, max {w.max()}), "
              f"background mean {100 * np.mean(background[view]):.1f} %")
    print(f"PNGs in {out}")


if __name__ == "__main__":
    main()
