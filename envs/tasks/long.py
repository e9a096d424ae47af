"""``long``: two-stage tasks chaining place, stack, push and drawer skills."""

from __future__ import annotations

from di2_trl.envs.tasks.common import (
    CAB_DRAWER_OPEN,
    basket,
    bowl,
    cabinet,
    can,
    cube,
    default_sampler,
    make_task,
    plate,
    zone,
)
from di2_trl.envs.tasks.spec import Drawer, Place, Push, TaskSpec


def tasks() -> list[TaskSpec]:
    red, blue, green_can, pl, bw = cube("red"), cube("blue"), can("green"), plate("white"), bowl("black")
    cab, bk, yz = cabinet("white"), basket("brown"), zone("yellow")
    specs = [
        ("open_drawer_and_put_red_cube_in", (red, blue, pl, cab), 0.0, None,
         [Drawer("cabinet", True), Place("red_cube", "cabinet", "in")]),
        ("red_cube_on_plate_blue_cube_in_bowl", (red, blue, pl, bw, green_can), 0.0, None,
         [Place("red_cube", "white_plate"), Place("blue_cube", "black_bowl", "in")]),
        ("stack_red_on_blue_can_on_plate", (red, blue, green_can, pl), 0.0, None,
         [Place("red_cube", "blue_cube"), Place("green_can", "white_plate")]),
        ("red_cube_in_basket_close_drawer", (red, can("blue"), bk, cab), CAB_DRAWER_OPEN, None,
         [Place("red_cube", "basket", "in"), Drawer("cabinet", False)]),
        ("push_can_blue_cube_on_plate", (green_can, yz, blue, pl), 0.0, ("green_can", "yellow_zone"),
         [Push("green_can", "yellow_zone"), Place("blue_cube", "white_plate")]),
        ("both_cubes_in_basket", (red, blue, bk, can("yellow")), 0.0, None,
         [Place("red_cube", "basket", "in"), Place("blue_cube", "basket", "in")]),
        ("can_on_plate_close_drawer", (green_can, pl, cab, red), CAB_DRAWER_OPEN, None,
         [Place("green_can", "white_plate"), Drawer("cabinet", False)]),
        ("bowl_on_plate_then_cube_in_bowl", (bw, pl, red, green_can), 0.0, None,
         [Place("black_bowl", "white_plate"), Place("red_cube", "black_bowl", "in")]),
        ("open_drawer_push_can", (cab, green_can, yz, red), 0.0, ("green_can", "yellow_zone"),
         [Drawer("cabinet", True), Push("green_can", "yellow_zone")]),
        ("close_drawer_stack_blue_on_red", (cab, red, blue, pl), CAB_DRAWER_OPEN, None,
         [Drawer("cabinet", False), Place("blue_cube", "red_cube")]),
    ]
    out = []
    for name, objects, drawer, push, stages in specs:
        basket_region = ((0.5, -0.22), (0.58, -0.12)) if any(o.kind == "cabinet" for o in objects) else None
        smp = default_sampler(objects, drawer=drawer, push=push, basket_region=basket_region)
        out.append(make_task("long", name, objects, stages, smp))
    return out
