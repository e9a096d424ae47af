"""``goal``: one layout, ten different goals (place, stack, push, open/close the drawer)."""

from __future__ import annotations

from di2_trl.envs.tasks.common import (
    CAB_DRAWER_OPEN,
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

OBJECTS = (cube("red"), cube("blue"), can("green"), plate("white"), bowl("black"), zone("yellow"), cabinet("white"))


def tasks() -> list[TaskSpec]:
    closed = default_sampler(OBJECTS, push=("green_can", "yellow_zone"))
    opened = default_sampler(OBJECTS, push=("green_can", "yellow_zone"), drawer=CAB_DRAWER_OPEN)
    goals = [
        ("red_cube_on_plate", [Place("red_cube", "white_plate")], closed),
        ("blue_cube_on_plate", [Place("blue_cube", "white_plate")], closed),
        ("stack_red_on_blue", [Place("red_cube", "blue_cube")], closed),
        ("stack_blue_on_red", [Place("blue_cube", "red_cube")], closed),
        ("red_cube_in_bowl", [Place("red_cube", "black_bowl", "in")], closed),
        ("can_on_plate", [Place("green_can", "white_plate")], closed),
        ("push_can_to_mark", [Push("green_can", "yellow_zone")], closed),
        ("open_drawer", [Drawer("cabinet", True)], closed),
        ("close_drawer", [Drawer("cabinet", False)], opened),
        ("blue_cube_in_drawer", [Place("blue_cube", "cabinet", "in")], opened),
    ]
    return [make_task("goal", n, OBJECTS, st, smp, layout_key="goal") for n, st, smp in goals]
