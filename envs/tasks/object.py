"""``object``: ten different target objects in clutter, each to be put in the basket."""

from __future__ import annotations

from di2_trl.envs.tasks.common import basket, bowl, can, cube, default_sampler, make_task, phrase
from di2_trl.envs.tasks.spec import Place, TaskSpec

POOL = (can("red"), can("green"), can("blue"), can("yellow"), can("white"), cube("orange"), cube("purple"),
        cube("blue"), cube("green"), bowl("black"))


def tasks() -> list[TaskSpec]:
    out = []
    for i, target in enumerate(POOL):
        clutter = [POOL[(i + k) % len(POOL)] for k in (1, 3, 5, 7)]
        objects = (target, *clutter, basket("brown"))
        out.append(make_task("object", f"{target.name}_in_basket", objects, [Place(target.name, "basket", "in")],
                             default_sampler(objects), instruction=f"put the {phrase(target.name)} in the basket"))
    return out
