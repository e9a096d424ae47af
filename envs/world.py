"""The tabletop scene: table, arm, cameras, lights and a task's objects, compiled to a MuJoCo model."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import mujoco
import numpy as np
from dm_control import mjcf

from di2_trl.envs.arm import ArmHandles, build_arm
from di2_trl.envs.cameras import DEFAULT_FRONT_VIEW, WRIST_FOVY, front_view, look_at_xyaxes
from di2_trl.envs.objects import BUILDERS, ObjectInfo

TABLE_HALF = (0.75, 0.6)
TABLE_CENTER_X = 0.45


@dataclass(frozen=True)
class ObjSpec:
    """One object of a task's object set."""

    kind: str
    name: str
    color: str
    size: str = "medium"  # cubes only


@dataclass
class World:
    model: mujoco.MjModel
    arm: ArmHandles
    objects: dict[str, ObjectInfo]
    xml: str


def build_world(
    objects: Sequence[ObjSpec],
    *,
    height: int = 128,
    width: int = 128,
    timestep: float = 0.005,
    use_meshes: bool = False,
    depth_near: float = 0.01,
    depth_far: float = 3.0,
    front: str = DEFAULT_FRONT_VIEW,
) -> World:
    """``front``: the front camera's framing (:data:`di2_trl.envs.cameras.FRONT_VIEWS`)."""
    front_pos, front_target, front_fovy = front_view(front)
    root = mjcf.RootElement(model="di2_tabletop")
    root.compiler.angle = "radian"
    root.option.timestep = timestep
    root.option.integrator = "implicitfast"
    root.option.cone = "elliptic"
    root.option.impratio = 5  # elliptic cones + impratio reduce slip of grasped objects
    # statistic.extent fixes the GL near/far planes (znear/zfar are fractions of it)
    root.statistic.extent = 1.0
    root.statistic.center = (0.4, 0, 0.2)
    root.visual.map.znear = depth_near
    root.visual.map.zfar = depth_far
    root.visual.quality.shadowsize = 0  # shadows dominate CPU rendering cost (NOTES.md)
    root.visual.quality.offsamples = 0
    # tessellation of capsules/cylinders and the floor is what the software rasteriser pays for:
    # 12x6 segments look the same at 128 px and render both cameras ~3x faster than 28x16
    root.visual.quality.numslices = 12
    root.visual.quality.numstacks = 6
    root.visual.quality.numquads = 1
    getattr(root.visual, "global").offwidth = max(width, 64)
    getattr(root.visual, "global").offheight = max(height, 64)
    root.visual.headlight.ambient = (0.35, 0.35, 0.35)
    root.visual.headlight.diffuse = (0.4, 0.4, 0.4)
    root.worldbody.add("light", pos=(0.6, 0.3, 1.5), dir=(0, -0.2, -1), directional=True,
                       diffuse=(0.6, 0.6, 0.6), castshadow=False)
    # a plane is drawn as a grid of size[2]-spaced quads: one coarse cell keeps it cheap to rasterise
    root.worldbody.add("geom", name="floor", type="plane", pos=(0, 0, -0.76), size=(3, 3, 3),
                       rgba=(0.35, 0.33, 0.3, 1), contype=0, conaffinity=0)
    root.worldbody.add("geom", name="table", type="box", pos=(TABLE_CENTER_X - 0.25, 0, -0.025),
                       size=(TABLE_HALF[0], TABLE_HALF[1], 0.025), rgba=(0.72, 0.6, 0.45, 1),
                       friction=(0.6, 0.005, 0.0001))
    for sx in (-1, 1):
        for sy in (-1, 1):
            root.worldbody.add("geom", type="box", size=(0.03, 0.03, 0.37), contype=0, conaffinity=0,
                               pos=(TABLE_CENTER_X - 0.25 + sx * 0.7, sy * 0.55, -0.42), rgba=(0.4, 0.3, 0.2, 1))
    root.worldbody.add("camera", name="front", pos=front_pos, xyaxes=look_at_xyaxes(front_pos, front_target),
                       fovy=front_fovy)
    arm = build_arm(root, use_meshes=use_meshes)
    hand = root.find("body", arm.hand_body)
    # wrist camera: behind the palm, looking down the fingers (hand +z) with a slight tilt to them
    wpos = np.array([0.07, 0.0, 0.07])
    wtarget = np.array([0.0, 0.0, 0.22])
    zc = wpos - wtarget
    zc /= np.linalg.norm(zc)
    xc = np.array([0.0, 1.0, 0.0])
    yc = np.cross(zc, xc)
    hand.add("camera", name="wrist", pos=tuple(wpos), xyaxes=(*xc, *yc), fovy=WRIST_FOVY)
    infos: dict[str, ObjectInfo] = {}
    for spec in objects:
        if spec.kind not in BUILDERS:
            raise ValueError(f"unknown object kind {spec.kind!r}; valid: {', '.join(BUILDERS)}")
        if spec.name in infos:
            raise ValueError(f"duplicate object name {spec.name!r}")
        if spec.kind == "cube":
            infos[spec.name] = BUILDERS["cube"](root, spec.name, spec.color, spec.size)
        else:
            infos[spec.name] = BUILDERS[spec.kind](root, spec.name, spec.color)
    xml = root.to_xml_string()
    model = mujoco.MjModel.from_xml_string(xml, root.get_assets())
    return World(model, arm, infos, xml)
