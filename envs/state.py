"""Privileged read/write access to the physics state, shared by samplers, predicates and experts."""

from __future__ import annotations

import math

import mujoco
import numpy as np

from di2_trl.envs.world import World


class SceneState:
    def __init__(self, world: World, data: mujoco.MjData) -> None:
        self.world = world
        self.model = world.model
        self.data = data
        m = self.model
        self.objects = world.objects
        self._body = {n: mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, o.body) for n, o in world.objects.items()}
        self._qadr: dict[str, int] = {}
        self._dadr: dict[str, int] = {}
        for n, o in world.objects.items():
            if o.free:
                j = m.body_jntadr[self._body[n]]
                self._qadr[n] = m.jnt_qposadr[j]
                self._dadr[n] = m.jnt_dofadr[j]
        self._drawer: dict[str, tuple[int, int]] = {}
        for n, o in world.objects.items():
            if o.kind == "cabinet":
                j = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, f"{n}_slide")
                self._drawer[n] = (m.jnt_qposadr[j], m.jnt_dofadr[j])
        self._pads = [mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, g) for g in world.arm.finger_geoms]
        self._fingers = [m.jnt_qposadr[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, j)]
                         for j in world.arm.finger_joints]
        self._tcp = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, world.arm.tcp_site)

    # --- reading ---------------------------------------------------------------------------
    def pos(self, name: str) -> np.ndarray:
        return self.data.xpos[self._body[name]].copy()

    def yaw(self, name: str) -> float:
        xm = self.data.xmat[self._body[name]].reshape(3, 3)
        return math.atan2(xm[1, 0], xm[0, 0])

    def upright(self, name: str) -> float:
        """z component of the object's z axis (1 = upright)."""
        return float(self.data.xmat[self._body[name]].reshape(3, 3)[2, 2])

    def speed(self, name: str) -> float:
        if name not in self._dadr:
            return 0.0
        a = self._dadr[name]
        return float(np.linalg.norm(self.data.qvel[a : a + 3]))

    def drawer(self, cabinet: str) -> float:
        return float(self.data.qpos[self._drawer[cabinet][0]])

    def ee_pos(self) -> np.ndarray:
        return self.data.site_xpos[self._tcp].copy()

    def ee_mat(self) -> np.ndarray:
        return self.data.site_xmat[self._tcp].reshape(3, 3).copy()

    def gripper_opening(self) -> float:
        return float(sum(self.data.qpos[a] for a in self._fingers))

    def touching(self, name: str) -> tuple[bool, bool]:
        """Whether the left/right finger pad touches any geom of ``name``'s body."""
        d = self.data
        if d.ncon == 0:
            return False, False
        body = self._body[name]
        g = d.contact.geom[: d.ncon]
        b = self.model.geom_bodyid[g]
        out = []
        for pad in self._pads:
            hit = ((g[:, 0] == pad) & (b[:, 1] == body)) | ((g[:, 1] == pad) & (b[:, 0] == body))
            out.append(bool(hit.any()))
        return out[0], out[1]

    def grasped(self, name: str) -> bool:
        return all(self.touching(name))

    def any_pad_touch(self, name: str) -> bool:
        return any(self.touching(name))

    # --- writing (initial states) ----------------------------------------------------------
    def place(self, name: str, x: float, y: float, yaw: float = 0.0) -> None:
        o = self.objects[name]
        if o.free:
            a = self._qadr[name]
            self.data.qpos[a : a + 3] = (x, y, o.half_height + 0.0005)
            self.data.qpos[a + 3 : a + 7] = (math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2))
        else:
            b = self._body[name]
            self.model.body_pos[b] = (x, y, 0.0)
            self.model.body_quat[b] = (math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2))

    def set_drawer(self, cabinet: str, q: float) -> None:
        self.data.qpos[self._drawer[cabinet][0]] = q
