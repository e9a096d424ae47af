"""``base``: further tasks in other layouts, colours and object sets, for pre-training the RGB policy.

None repeats a target-suite task (a test checks names and instructions)."""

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

RIGHT_CABINET = (0.74, -0.17)  # the target suites keep the cabinet on the left


def tasks() -> list[TaskSpec]:
    oc, pc, yc, gc, gr = cube("orange"), cube("purple"), cube("yellow"), cube("green"), cube("grey")
    sr, lb = cube("red", "small"), cube("blue", "large")
    so, lp = cube("orange", "small"), cube("purple", "large")
    gp, wp = plate("green"), plate("white")
    wb, gb, rb = bowl("white"), bowl("green"), bowl("red")
    rcan, pcan, ocan, ycan = can("red"), can("purple"), can("orange"), can("yellow")
    bcab = cabinet("brown")
    bk = basket("grey")
    bz, gz, rz, yz = zone("blue"), zone("green"), zone("red"), zone("yellow")
    none = {}
    specs = [
        ("orange_cube_on_green_plate", (oc, gp, pc, rcan), [Place("orange_cube", "green_plate")], none),
        ("purple_cube_in_white_bowl", (pc, wb, yc, gp), [Place("purple_cube", "white_bowl", "in")], none),
        ("stack_yellow_on_green", (yc, gc, oc, wb), [Place("yellow_cube", "green_cube")], none),
        ("stack_green_on_orange", (gc, oc, pcan, gp), [Place("green_cube", "orange_cube")], none),
        ("push_red_can_to_blue_mark", (rcan, bz, yc, gp), [Push("red_can", "blue_zone")],
         {"push": ("red_can", "blue_zone")}),
        ("push_orange_cube_to_green_mark", (oc, gz, pcan, wb), [Push("orange_cube", "green_zone")],
         {"push": ("orange_cube", "green_zone")}),
        ("purple_can_in_basket", (pcan, oc, yc, bk), [Place("purple_can", "basket", "in")], none),
        ("small_red_cube_in_basket", (sr, lb, ocan, bk), [Place("small_red_cube", "basket", "in")], none),
        ("large_blue_cube_on_plate", (lb, sr, wp, ycan), [Place("large_blue_cube", "white_plate")], none),
        ("open_brown_drawer", (bcab, oc, ycan), [Drawer("cabinet", True)], {"cabinet_at": RIGHT_CABINET}),
        ("close_brown_drawer", (bcab, pc, rcan), [Drawer("cabinet", False)],
         {"cabinet_at": RIGHT_CABINET, "drawer": CAB_DRAWER_OPEN}),
        ("orange_cube_in_brown_drawer", (bcab, oc, gc), [Place("orange_cube", "cabinet", "in")],
         {"cabinet_at": RIGHT_CABINET, "drawer": CAB_DRAWER_OPEN}),
        ("yellow_can_on_green_plate", (ycan, gp, oc, pc), [Place("yellow_can", "green_plate")], none),
        ("green_bowl_on_white_plate", (gb, wp, oc, rcan), [Place("green_bowl", "white_plate")], none),
        ("red_bowl_in_basket", (rb, yc, pcan, bk), [Place("red_bowl", "basket", "in")], none),
        ("stack_small_orange_on_large_purple", (so, lp, gc, wb),
         [Place("small_orange_cube", "large_purple_cube")], none),
        ("push_purple_can_to_red_mark", (pcan, rz, gc, wp), [Push("purple_can", "red_zone")],
         {"push": ("purple_can", "red_zone")}),
        ("yellow_cube_on_plate_orange_can_in_basket", (yc, gp, ocan, bk),
         [Place("yellow_cube", "green_plate"), Place("orange_can", "basket", "in")], none),
        ("open_brown_drawer_put_green_cube_in", (bcab, gc, pc),
         [Drawer("cabinet", True), Place("green_cube", "cabinet", "in")], {"cabinet_at": RIGHT_CABINET}),
        ("push_grey_cube_to_yellow_mark", (gr, yz, ocan, gp), [Push("grey_cube", "yellow_zone")],
         {"push": ("grey_cube", "yellow_zone")}),
        ("white_bowl_on_green_plate", (wb, gp, yc, pcan), [Place("white_bowl", "green_plate")], none),
        ("grey_cube_in_green_bowl", (gr, gb, oc, ycan), [Place("grey_cube", "green_bowl", "in")], none),
        ("close_brown_drawer_orange_cube_on_plate", (bcab, oc, wp),
         [Drawer("cabinet", False), Place("orange_cube", "white_plate")],
         {"cabinet_at": RIGHT_CABINET, "drawer": CAB_DRAWER_OPEN}),
        ("stack_yellow_on_purple", (yc, pc, gb, rcan), [Place("yellow_cube", "purple_cube")], none),
    ]
    out = []
    for name, objects, stages, kw in specs:
        task = make_task("base", name, objects, stages, default_sampler(objects, **kw))
        if "cabinet_at" in kw:
            task.instruction = task.instruction.replace("drawer", "brown drawer")
        out.append(task)
    return out
