"""Tabletop objects made of primitive geoms: cubes, cans, bowls, plates, a basket, a drawer cabinet.

Every builder adds one body to the world and returns an :class:`ObjectInfo` that the world, the
task predicates and the experts share. Movable objects have a free joint; the basket and the
cabinet are fixed bodies that the initial-state sampler moves by editing ``model.body_pos``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

from dm_control import mjcf

COLORS: dict[str, tuple[float, float, float, float]] = {
    "red": (0.85, 0.12, 0.12, 1),
    "green": (0.15, 0.7, 0.2, 1),
    "blue": (0.15, 0.3, 0.85, 1),
    "yellow": (0.95, 0.85, 0.15, 1),
    "black": (0.08, 0.08, 0.08, 1),
    "white": (0.95, 0.95, 0.95, 1),
    "orange": (0.95, 0.5, 0.1, 1),
    "purple": (0.55, 0.2, 0.7, 1),
    "brown": (0.5, 0.33, 0.18, 1),
    "grey": (0.5, 0.5, 0.5, 1),
}
CUBE_SIZES = {"small": 0.018, "medium": 0.021, "large": 0.024}  # half edge, m

# low object friction: pads (2.0) dominate grasps (MuJoCo takes the max), while pushed objects slide
# instead of tipping over
_GRIP_FRICTION = (0.6, 0.01, 0.0005)


@dataclass
class ObjectInfo:
    """What tasks and experts know about an object (privileged, never in the observation)."""

    name: str
    kind: str  # cube | can | bowl | plate | basket | cabinet | zone
    body: str
    free: bool
    radius: float  # footprint radius for collision-free placement
    half_height: float  # body origin height above the table when resting
    color: str
    grasp_half_width: float = 0.0  # half the width the fingers close on
    top: float = 0.0  # height of the object's top (place-on surface) above its origin
    extra: dict[str, float] = field(default_factory=dict)


def _color(color: str) -> tuple[float, float, float, float]:
    if color not in COLORS:
        raise ValueError(f"unknown colour {color!r}; valid: {', '.join(COLORS)}")
    return COLORS[color]


def add_cube(root: mjcf.RootElement, name: str, color: str, size: str = "medium") -> ObjectInfo:
    if size not in CUBE_SIZES:
        raise ValueError(f"unknown cube size {size!r}; valid: {', '.join(CUBE_SIZES)}")
    h = CUBE_SIZES[size]
    body = root.worldbody.add("body", name=name, pos=(0.5, 0, h))
    body.add("freejoint", name=f"{name}_joint")
    body.add("geom", name=f"{name}_geom", type="box", size=(h, h, h), rgba=_color(color), mass=0.05,
             friction=_GRIP_FRICTION, condim=4)
    return ObjectInfo(name, "cube", name, True, h * 1.45, h, color, grasp_half_width=h, top=h)


def add_can(root: mjcf.RootElement, name: str, color: str) -> ObjectInfo:
    r, hh = 0.024, 0.04
    body = root.worldbody.add("body", name=name, pos=(0.5, 0, hh))
    body.add("freejoint", name=f"{name}_joint")
    # condim 6 adds rolling friction: without it a pushed can that tips onto its rim precesses there
    # for ever, too fast for any "released" predicate
    body.add("geom", name=f"{name}_geom", type="cylinder", size=(r, hh), rgba=_color(color), mass=0.06,
             friction=_GRIP_FRICTION, condim=6)
    body.add("geom", type="cylinder", pos=(0, 0, hh), size=(r * 0.8, 0.002), rgba=COLORS["grey"], mass=0.001,
             contype=0, conaffinity=0)
    return ObjectInfo(name, "can", name, True, r + 0.006, hh, color, grasp_half_width=r, top=hh)


def add_bowl(root: mjcf.RootElement, name: str, color: str) -> ObjectInfo:
    """A small bowl: a disc and an octagon of wall slabs; narrow enough to grasp across."""
    r_in, wall, hh = 0.03, 0.004, 0.018
    body = root.worldbody.add("body", name=name, pos=(0.5, 0, 0.0))
    body.add("freejoint", name=f"{name}_joint")
    rgba = _color(color)
    body.add("geom", name=f"{name}_base", type="cylinder", pos=(0, 0, 0.003), size=(r_in + wall, 0.003), rgba=rgba,
             mass=0.03, friction=_GRIP_FRICTION, condim=4)
    n = 8
    half_t = (r_in + wall) * math.tan(math.pi / n) + 0.001
    for k in range(n):
        a = 2 * math.pi * k / n
        body.add("geom", name=f"{name}_wall{k}", type="box",
                 pos=(math.cos(a) * (r_in + wall / 2), math.sin(a) * (r_in + wall / 2), hh),
                 euler=(0, 0, a), size=(wall / 2, half_t, hh), rgba=rgba, mass=0.005, friction=_GRIP_FRICTION,
                 condim=4)
    return ObjectInfo(name, "bowl", name, True, r_in + wall + 0.008, 0.0, color,
                      grasp_half_width=r_in + wall, top=2 * hh, extra={"inner_radius": r_in})


def add_plate(root: mjcf.RootElement, name: str, color: str) -> ObjectInfo:
    r, hh = 0.065, 0.005
    body = root.worldbody.add("body", name=name, pos=(0.5, 0, hh))
    body.add("freejoint", name=f"{name}_joint")
    body.add("geom", name=f"{name}_geom", type="cylinder", size=(r, hh), rgba=_color(color), mass=0.3,
             friction=(1.0, 0.005, 0.0001))
    body.add("geom", type="cylinder", pos=(0, 0, hh), size=(r * 0.75, 0.0005), rgba=COLORS["grey"],
             mass=0.001, contype=0, conaffinity=0)
    return ObjectInfo(name, "plate", name, True, r + 0.005, hh, color, top=hh, extra={"plate_radius": r})


def add_basket(root: mjcf.RootElement, name: str, color: str) -> ObjectInfo:
    half, wall, hh = 0.075, 0.005, 0.035
    body = root.worldbody.add("body", name=name, pos=(0.5, 0, 0))
    rgba = _color(color)
    body.add("geom", name=f"{name}_floor", type="box", pos=(0, 0, 0.003), size=(half, half, 0.003), rgba=rgba)
    for k, (x, y, sx, sy) in enumerate(
        [(half, 0, wall, half), (-half, 0, wall, half), (0, half, half, wall), (0, -half, half, wall)]
    ):
        body.add("geom", name=f"{name}_wall{k}", type="box", pos=(x, y, hh), size=(sx, sy, hh), rgba=rgba)
    return ObjectInfo(name, "basket", name, False, half * 1.42 + 0.01, 0.0, color, top=2 * hh,
                      extra={"inner_half": half - wall})


def add_zone(root: mjcf.RootElement, name: str, color: str) -> ObjectInfo:
    """A flat coloured target patch (visual only) for push tasks."""
    r = 0.04
    body = root.worldbody.add("body", name=name, pos=(0.5, 0, 0))
    body.add("geom", name=f"{name}_geom", type="cylinder", pos=(0, 0, 0.0006), size=(r, 0.0005),
             rgba=_color(color), contype=0, conaffinity=0)
    return ObjectInfo(name, "zone", name, False, r, 0.0, color, extra={"zone_radius": r})


# cabinet: opening faces -x (the robot); the drawer slides along -x out of the carcass
CAB_HALF = (0.1, 0.12, 0.075)  # x, y, z half extents of the carcass
DRAWER_TRAVEL = 0.14


def add_cabinet(root: mjcf.RootElement, name: str, color: str) -> ObjectInfo:
    hx, hy, hz = CAB_HALF
    t = 0.006
    rgba = _color(color)
    body = root.worldbody.add("body", name=name, pos=(0.68, 0, 0))
    walls = [
        ((0, 0, 2 * hz - t), (hx, hy, t)),  # top
        ((0, 0, t), (hx, hy, t)),  # bottom
        ((0, hy - t, hz), (hx, t, hz)),  # side
        ((0, -hy + t, hz), (hx, t, hz)),  # side
        ((hx - t, 0, hz), (t, hy, hz)),  # back
    ]
    for k, (p, s) in enumerate(walls):
        # collision bits: carcass (2) and drawer (4) both touch objects (1) but not each other
        body.add("geom", name=f"{name}_wall{k}", type="box", pos=p, size=s, rgba=rgba, contype=2, conaffinity=1)
    drawer = body.add("body", name=f"{name}_drawer", pos=(0, 0, 0))
    drawer.add("joint", name=f"{name}_slide", type="slide", axis=(-1, 0, 0), range=(0, DRAWER_TRAVEL),
               limited=True, damping=8.0, armature=0.05, frictionloss=0.5)
    dx, dy = hx - 2 * t, hy - 2 * t - 0.002
    dz0, dz1 = 2 * t + 0.002, 2 * hz - 2 * t - 0.004  # drawer bottom / top heights
    dh = (dz1 - dz0) / 2
    drgba = (rgba[0] * 0.8, rgba[1] * 0.8, rgba[2] * 0.8, 1)
    parts = [
        ((0, 0, dz0 + 0.003), (dx, dy, 0.003)),  # floor
        ((-hx + t, 0, dz0 + dh), (t, hy - 0.002, dh)),  # front panel, flush with the carcass
        ((dx - t, 0, dz0 + dh * 0.6), (t, dy, dh * 0.6)),  # back
        ((0, dy - t, dz0 + dh * 0.6), (dx, t, dh * 0.6)),
        ((0, -dy + t, dz0 + dh * 0.6), (dx, t, dh * 0.6)),
    ]
    for k, (p, s) in enumerate(parts):
        drawer.add("geom", name=f"{name}_drawer{k}", type="box", pos=p, size=s, rgba=drgba, mass=0.2,
                   contype=4, conaffinity=1)
    # handle: a bar standing 45 mm proud of the front, so that closed fingers can hook behind it
    hxh = -hx - 0.045
    hzh = dz0 + dh
    drawer.add("geom", name=f"{name}_handle", type="capsule", fromto=(hxh, -0.045, hzh, hxh, 0.045, hzh),
               size=(0.007,), rgba=COLORS["grey"], mass=0.02, contype=4, conaffinity=1)
    for s in (-0.045, 0.045):
        drawer.add("geom", type="box", pos=(-hx - 0.0225, s, hzh), size=(0.0225, 0.005, 0.006),
                   rgba=COLORS["grey"], mass=0.01, contype=4, conaffinity=1)
    return ObjectInfo(name, "cabinet", name, False, max(hx, hy) * 1.42 + 0.03, 0.0, color, top=2 * hz,
                      extra={"handle_x": hxh, "handle_z": hzh, "front_x": -hx, "drawer_floor": dz0 + 0.006,
                             "drawer_half_x": dx, "travel": DRAWER_TRAVEL})


BUILDERS = {
    "cube": add_cube,
    "can": add_can,
    "bowl": add_bowl,
    "plate": add_plate,
    "basket": add_basket,
    "cabinet": add_cabinet,
    "zone": add_zone,
}
