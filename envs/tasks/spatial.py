"""``spatial``: the same objects in ten layouts; the instruction names the bowl by a spatial relation."""

from __future__ import annotations

import math

import numpy as np

from di2_trl.envs.tasks.common import bowl, can, cube, make_task, plate
from di2_trl.envs.tasks.spec import REGION_HIGH, REGION_LOW, Layout, Place, PlacementError, TaskSpec, scatter

TARGET, OTHER = "black_bowl_1", "black_bowl_2"
OBJECTS = (bowl("black", TARGET), bowl("black", OTHER), plate("white"), cube("yellow"), can("red"))
_BY_NAME = {o.name: o for o in OBJECTS}
_ANCHOR_DIST = {"white_plate": (0.135, 0.15), "yellow_cube": (0.095, 0.11), "red_can": (0.095, 0.11)}


def _inside(x: float, y: float, pad: float = 0.0) -> bool:
    return REGION_LOW[0] + pad <= x <= REGION_HIGH[0] - pad and REGION_LOW[1] + pad <= y <= REGION_HIGH[1] - pad


def relative_sampler(anchor: str, angle: float | None):
    """Target bowl at ``angle`` (robot frame: 0 = behind/farther, pi/2 = left) of ``anchor``, or
    anywhere next to it when ``angle`` is None; the other bowl stays clearly away from the anchor."""

    def sample(rng: np.random.Generator) -> tuple[Layout, dict[str, float]]:
        for _ in range(200):
            fixed = scatter(rng, [_BY_NAME[anchor]], {})
            ax, ay, _ = fixed[anchor]
            a = (rng.uniform(-math.pi, math.pi) if angle is None else angle + rng.uniform(-0.2, 0.2))
            d = rng.uniform(*_ANCHOR_DIST[anchor])
            tx, ty = ax + math.cos(a) * d, ay + math.sin(a) * d
            if not _inside(tx, ty):
                continue
            fixed[TARGET] = (tx, ty, float(rng.uniform(-math.pi, math.pi)))

            def far_enough(lay: Layout, ax: float = ax, ay: float = ay) -> bool:
                ox, oy, _ = lay[OTHER]
                return math.hypot(ox - ax, oy - ay) > 0.22

            try:
                return scatter(rng, OBJECTS, fixed, check=far_enough, tries=100), {}
            except PlacementError:
                continue
        raise PlacementError(f"no layout for the bowl relative to {anchor}")

    return sample


def depth_sampler(closest: bool):
    """Target bowl clearly nearer to (or farther from) the robot than the other bowl."""
    near = ((REGION_LOW[0], REGION_LOW[1]), (0.42, REGION_HIGH[1]))
    far = ((0.57, REGION_LOW[1]), (REGION_HIGH[0], REGION_HIGH[1]))
    regions = {TARGET: near if closest else far, OTHER: far if closest else near}

    def sample(rng: np.random.Generator) -> tuple[Layout, dict[str, float]]:
        return scatter(rng, OBJECTS, {}, regions=regions), {}

    return sample


def tasks() -> list[TaskSpec]:
    hp = math.pi / 2
    layouts = [
        ("bowl_behind_plate", "the black bowl behind the plate", relative_sampler("white_plate", 0.0)),
        ("bowl_in_front_of_plate", "the black bowl in front of the plate", relative_sampler("white_plate", math.pi)),
        ("bowl_left_of_plate", "the black bowl to the left of the plate", relative_sampler("white_plate", hp)),
        ("bowl_right_of_plate", "the black bowl to the right of the plate", relative_sampler("white_plate", -hp)),
        ("bowl_next_to_cube", "the black bowl next to the yellow cube", relative_sampler("yellow_cube", None)),
        ("bowl_next_to_can", "the black bowl next to the red can", relative_sampler("red_can", None)),
        ("bowl_behind_cube", "the black bowl behind the yellow cube", relative_sampler("yellow_cube", 0.0)),
        ("bowl_left_of_can", "the black bowl to the left of the red can", relative_sampler("red_can", hp)),
        ("bowl_closest_to_robot", "the black bowl closest to the robot", depth_sampler(True)),
        ("bowl_farthest_from_robot", "the black bowl farthest from the robot", depth_sampler(False)),
    ]
    return [
        make_task("spatial", n, OBJECTS, [Place(TARGET, "white_plate")], smp,
                  instruction=f"pick up {what} and place it on the plate")
        for n, what, smp in layouts
    ]
