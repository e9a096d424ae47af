"""Scripted experts: waypoint state machines on privileged state, one skill per task stage.

Every skill is closed-loop: each control step it reads the physics state and returns the action
that moves the TCP towards the current waypoint. Grasps are real finger grasps (friction on the
pads); a grasp that slips is detected (the fingers no longer touch the object) and retried.
"""

from __future__ import annotations

import math

import numpy as np
import torch
from tensordict.nn import TensorDictModule

from di2_trl.envs.controller import mat_to_axis_angle
from di2_trl.envs.objects import CAB_HALF
from di2_trl.envs.state import SceneState
from di2_trl.envs.tasks.spec import Drawer, Place, Push, Stage, TaskSpec

POS_SCALE = 0.05
ROT_SCALE = 0.5
_DOWN = np.diag([1.0, -1.0, -1.0])  # TCP orientation with the fingers pointing down, yaw 0


def _rz(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _wrap(a: float, period: float) -> float:
    """``a`` modulo ``period`` into [-period/2, period/2)."""
    return (a + period / 2) % period - period / 2


def move_action(s: SceneState, target: np.ndarray, yaw: float, grip: float, speed: float = 1.0) -> np.ndarray:
    """Action towards (target position, gripper yaw); ``speed`` caps the step as a fraction of 5 cm."""
    a = np.zeros(7, np.float32)
    d = (np.asarray(target) - s.ee_pos()) / POS_SCALE
    n = float(np.linalg.norm(d))
    if n > speed:
        d *= speed / n
    a[:3] = d
    err = mat_to_axis_angle(_rz(yaw) @ _DOWN @ s.ee_mat().T) / ROT_SCALE
    a[3:6] = np.clip(err, -1.0, 1.0)
    a[6] = grip
    return a


OPEN, CLOSE = -1.0, 1.0

# the palm box spans +-9 cm along the finger axis, just above the fingertips (envs/arm.py)
_PALM_HALF = 0.09
_CLEAR = 0.02  # below this the hand would touch a neighbour while descending


def _footprint_distance(s: SceneState, name: str, pts: np.ndarray) -> float:
    """Smallest horizontal distance from ``pts`` [N, 2] to the footprint of object ``name``."""
    o = s.objects[name]
    q = s.pos(name)[:2]
    if o.kind in ("cabinet", "basket"):
        c, sn = math.cos(s.yaw(name)), math.sin(s.yaw(name))
        local = (pts - q) @ np.array([[c, -sn], [sn, c]])  # world -> body frame
        if o.kind == "cabinet":
            # an open drawer sticks out of the front (-x) by its opening
            open_q = s.drawer(name)
            half = np.array([CAB_HALF[0] + open_q / 2, CAB_HALF[1]])
            local = local + np.array([open_q / 2, 0.0])
        else:
            half = np.full(2, o.extra["inner_half"] + 0.005)
        out = np.maximum(np.abs(local) - half, 0.0)
        inside = np.all(np.abs(local) < half, axis=1)
        d = np.where(inside, -np.min(half - np.abs(local), axis=1), np.linalg.norm(out, axis=1))
        return float(d.min())
    return float((np.linalg.norm(pts - q, axis=1) - o.radius).min())


def _grasp_yaw(s: SceneState, obj: str, yaw: float, alts: tuple[float, ...]) -> float:
    """``yaw``, or when the hand would hit a neighbour (a basket wall, the cabinet) on the way down
    there, whichever of ``yaw + alts`` (other grasp axes that close on the object) has most room."""

    def clearance(a: float) -> float:
        # hand y axis in the world for the fingers-down orientation at yaw a
        axis = (_rz(a) @ _DOWN)[:2, 1]
        pts = s.pos(obj)[:2] + np.linspace(-_PALM_HALF, _PALM_HALF, 9)[:, None] * axis
        others = [n for n, o in s.objects.items() if n != obj and o.kind not in ("zone", "plate")]
        return min((_footprint_distance(s, n, pts) for n in others), default=math.inf)

    if clearance(yaw) >= _CLEAR:
        return yaw
    return max([yaw] + [_wrap(yaw + a, 2 * math.pi) for a in alts], key=clearance)


class Skill:
    done = False
    phase = ""
    # the phases whose actions touch the object: closing on it, pushing or pulling it, letting go
    CONTACT: frozenset[str] = frozenset()

    def act(self, s: SceneState) -> np.ndarray:  # pragma: no cover - interface
        raise NotImplementedError


class PlaceSkill(Skill):
    """Pick ``obj`` and release it on/in ``target`` (plate, cube, bowl, basket, open drawer)."""

    CONTACT = frozenset({"close", "release"})

    def __init__(self, st: Place) -> None:
        self.st = st
        self.phase = "above"
        self.timer = 0
        self.yaw = 0.0
        self.tries = 0
        self._grip_off = 0.0
        self._no_touch = 0

    def _grasp_z(self, s: SceneState) -> float:
        o = s.objects[self.st.obj]
        p = s.pos(self.st.obj)
        if o.kind == "bowl":
            return p[2] + o.top - 0.012
        if o.kind == "can":
            return p[2] + 0.01
        return p[2] + 0.002

    def _place_point(self, s: SceneState) -> tuple[np.ndarray, float]:
        """TCP position to release at, and the carry height."""
        o = s.objects[self.st.obj]
        t = s.objects[self.st.target]
        q = s.pos(self.st.target)
        # offset between the TCP and the object's origin while grasped
        grip_off = self._grip_off
        if t.kind == "cabinet":
            dq = s.drawer(self.st.target)
            x = q[0] - CAB_HALF[0] - dq + 0.075
            bottom = t.extra["drawer_floor"]
            return np.array([x, q[1], bottom + o.half_height + grip_off + 0.015]), 2 * CAB_HALF[2] + 0.08
        if t.kind == "basket":
            z = t.top + o.half_height + grip_off + 0.01
        elif t.kind == "bowl":
            z = q[2] + t.top + o.half_height + grip_off
        else:
            z = q[2] + t.top + o.half_height + grip_off + 0.008
        return np.array([q[0], q[1], z]), max(z + 0.06, 0.14)

    def act(self, s: SceneState) -> np.ndarray:
        o = s.objects[self.st.obj]
        p = s.pos(self.st.obj)
        ee = s.ee_pos()
        self.timer += 1
        if self.phase == "above":
            # close the fingers on flat faces: cube faces repeat every 90 deg, the bowl's octagon every 45
            if o.kind == "cube":
                self.yaw = _grasp_yaw(s, self.st.obj, _wrap(s.yaw(self.st.obj), math.pi / 2), (math.pi / 2,))
            elif o.kind == "bowl":
                self.yaw = _grasp_yaw(s, self.st.obj, _wrap(s.yaw(self.st.obj), math.pi / 4), (math.pi / 2,))
            elif o.kind == "can":
                self.yaw = _grasp_yaw(s, self.st.obj, 0.0, (math.pi / 2, math.pi / 4, -math.pi / 4))
            target = np.array([p[0], p[1], self._grasp_z(s) + 0.1])
            a = move_action(s, target, self.yaw, OPEN)
            if np.linalg.norm(target - ee) < 0.012 or self.timer > 60:
                self.phase, self.timer = "descend", 0
            return a
        if self.phase == "descend":
            target = np.array([p[0], p[1], self._grasp_z(s)])
            a = move_action(s, target, self.yaw, OPEN, speed=0.5)
            if np.linalg.norm(target - ee) < 0.006 or self.timer > 40:
                self.phase, self.timer = "close", 0
            return a
        if self.phase == "close":
            target = np.array([p[0], p[1], self._grasp_z(s)])
            a = move_action(s, target, self.yaw, CLOSE, speed=0.2)
            if self.timer >= 8:
                self.phase, self.timer = "lift", 0
                self._grip_off = ee[2] - p[2]
            return a
        if self.phase == "lift":
            _, carry = self._place_point(s)
            target = np.array([ee[0], ee[1], carry])
            a = move_action(s, target, self.yaw, CLOSE, speed=0.6)
            if self.timer > 3 and self._lost(s):
                return self._retry(s)
            if abs(target[2] - ee[2]) < 0.015 or self.timer > 40:
                self.phase, self.timer = "carry", 0
            return a
        if self.phase == "carry":
            rel, carry = self._place_point(s)
            target = np.array([rel[0], rel[1], carry])
            a = move_action(s, target, self.yaw, CLOSE, speed=0.7)
            if self._lost(s):
                return self._retry(s)
            if np.linalg.norm(target[:2] - ee[:2]) < 0.008 or self.timer > 80:
                self.phase, self.timer = "lower", 0
            return a
        if self.phase == "lower":
            rel, _ = self._place_point(s)
            a = move_action(s, rel, self.yaw, CLOSE, speed=0.4)
            if np.linalg.norm(rel - ee) < 0.006 or self.timer > 40:
                self.phase, self.timer = "release", 0
            return a
        if self.phase == "release":
            a = move_action(s, ee, self.yaw, OPEN, speed=0.1)
            if self.timer >= 6:
                self.phase, self.timer = "retreat", 0
            return a
        # retreat: straight up, then done
        target = np.array([ee[0], ee[1], max(ee[2], 0.2)])
        a = move_action(s, target + np.array([0, 0, 0.05]), self.yaw, OPEN, speed=0.6)
        if ee[2] > 0.17 or self.timer > 20:
            self.done = True
        return a

    def _lost(self, s: SceneState) -> bool:
        """The grasp is lost when the pads stop touching for 3 steps running (a contact can flicker
        off for one step while the object is held) or the object is clearly away from the TCP."""
        self._no_touch = 0 if s.grasped(self.st.obj) else self._no_touch + 1
        off = s.pos(self.st.obj) - s.ee_pos()
        off[2] += self._grip_off
        return self._no_touch >= 3 or float(np.linalg.norm(off)) > 0.04

    def _retry(self, s: SceneState) -> np.ndarray:
        self.tries += 1
        self.phase, self.timer = "above", 0
        ee = s.ee_pos()
        return move_action(s, ee + np.array([0, 0, 0.05]), self.yaw, OPEN)


class PushSkill(Skill):
    """Push ``obj`` with the closed fingers until it lies on ``zone``."""

    CONTACT = frozenset({"push"})

    def __init__(self, st: Push) -> None:
        self.st = st
        self.phase = "above"
        self.timer = 0
        self.yaw = 0.0

    def act(self, s: SceneState) -> np.ndarray:
        o = s.objects[self.st.obj]
        p, z = s.pos(self.st.obj), s.pos(self.st.zone)
        d = z[:2] - p[:2]
        dist = float(np.linalg.norm(d))
        d = d / max(dist, 1e-6)
        if self.phase != "retreat":
            self._d = d
        if self.phase == "above":
            self.yaw = _wrap(math.atan2(d[1], d[0]), math.pi)
        # the yaw is frozen once the fingers are low: turning the wrist there knocks objects over
        yaw = self.yaw
        ee = s.ee_pos()
        low = 0.02
        back = o.radius + 0.03
        self.timer += 1
        pre = np.array([p[0] - d[0] * back, p[1] - d[1] * back])
        if self.phase == "above":
            target = np.array([*pre, 0.12])
            a = move_action(s, target, yaw, CLOSE)
            if np.linalg.norm(target - ee) < 0.012 or self.timer > 60:
                self.phase, self.timer = "descend", 0
            return a
        if self.phase == "descend":
            target = np.array([*pre, low])
            a = move_action(s, target, yaw, CLOSE, speed=0.5)
            if np.linalg.norm(target - ee) < 0.01 or self.timer > 25:
                self.phase, self.timer = "push", 0
            return a
        if self.phase == "push":
            rel = ee[:2] - p[:2]
            along = float(rel @ d)
            lateral = float(rel[0] * -d[1] + rel[1] * d[0])
            if dist < 0.012 or (dist < 0.02 and abs(lateral) > 0.012):
                # close enough (success needs < 3 cm): re-approaching from here only risks knocking it off
                self.phase, self.timer = "retreat", 0
            elif abs(lateral) > 0.018 or along > -o.radius * 0.8 or self.timer > 60:
                self.phase, self.timer = "lift", 0
            # aim at the contact point behind the object, a little past it, and steer laterally
            contact = p[:2] - d * (o.radius + 0.012)
            goal = contact + d * min(0.02, dist + 0.003) - np.array([-d[1], d[0]]) * lateral * 0.5
            return move_action(s, np.array([*goal, low]), yaw, CLOSE, speed=0.3)
        if self.phase == "lift":
            # back off horizontally first: lifting while the pads touch drags the object up
            if self.timer <= 4:
                target = np.array([ee[0] - d[0] * 0.03, ee[1] - d[1] * 0.03, low])
            else:
                target = np.array([ee[0], ee[1], 0.12])
            a = move_action(s, target, yaw, CLOSE, speed=0.6)
            if ee[2] > 0.1:
                self.phase, self.timer = "above", 0
            return a
        if self.timer <= 4:
            target = np.array([ee[0] - self._d[0] * 0.03, ee[1] - self._d[1] * 0.03, low])
        else:
            target = np.array([ee[0], ee[1], 0.2])
        a = move_action(s, target, yaw, CLOSE, speed=0.5)
        if ee[2] > 0.15 or self.timer > 24:
            self.done = True
        return a


class DrawerSkill(Skill):
    """Open (hook behind the handle and pull) or close (push the handle) a drawer."""

    CONTACT = frozenset({"move"})

    def __init__(self, st: Drawer) -> None:
        self.st = st
        self.phase = "above"
        self.timer = 0

    def act(self, s: SceneState) -> np.ndarray:
        cab = s.objects[self.st.cabinet]
        c = s.pos(self.st.cabinet)
        q = s.drawer(self.st.cabinet)
        hx = c[0] + cab.extra["handle_x"] - q  # handle bar x (world)
        hz = cab.extra["handle_z"]
        ee = s.ee_pos()
        self.timer += 1
        # open: fingertips in the gap between bar and front panel; close: in front of the bar
        x_hook = hx + 0.0225 if self.st.open else hx - 0.03
        if self.phase == "above":
            target = np.array([x_hook, c[1], hz + 0.09])
            a = move_action(s, target, 0.0, CLOSE)
            if np.linalg.norm(target - ee) < 0.01 or self.timer > 60:
                self.phase, self.timer = "descend", 0
            return a
        if self.phase == "descend":
            target = np.array([x_hook, c[1], hz])
            a = move_action(s, target, 0.0, CLOSE, speed=0.4)
            if np.linalg.norm(target - ee) < 0.006 or self.timer > 40:
                self.phase, self.timer = "move", 0
            return a
        if self.phase == "move":
            if self.st.open:
                goal_q = cab.extra["travel"]
                target = np.array([hx + 0.0225 - 0.03, c[1], hz])
                finished = q > goal_q - 0.006
            else:
                target = np.array([hx - 0.01 + 0.03, c[1], hz])
                finished = q < 0.003
            if finished or self.timer > 80:
                self.phase, self.timer = "retreat", 0
            return move_action(s, target, 0.0, CLOSE, speed=0.35)
        back = -0.02 if self.st.open else -0.04
        target = np.array([ee[0] + back, c[1], 0.25])
        a = move_action(s, target, 0.0, CLOSE, speed=0.5)
        if ee[2] > hz + 0.08 or self.timer > 25:
            self.done = True
        return a


def make_skill(st: Stage) -> Skill:
    if isinstance(st, Place):
        return PlaceSkill(st)
    if isinstance(st, Push):
        return PushSkill(st)
    if isinstance(st, Drawer):
        return DrawerSkill(st)
    raise ValueError(f"no expert skill for stage {st!r}")


class TaskExpert:
    """Runs a task's stages in order; after the last one it holds still with the gripper open.
    ``in_contact``: the last action was made in one of its skill's contact phases (``Skill.CONTACT``)."""

    def __init__(self, task: TaskSpec) -> None:
        self.task = task
        self.reset()

    def reset(self) -> None:
        self.skills = [make_skill(st) for st in self.task.stages]
        self.k = 0
        self.in_contact = False

    def act(self, s: SceneState) -> np.ndarray:
        while self.k < len(self.skills) and self.skills[self.k].done:
            self.k += 1
        if self.k >= len(self.skills):
            self.in_contact = False
            a = np.zeros(7, np.float32)
            a[6] = OPEN
            return a
        skill = self.skills[self.k]
        # the phase the action is made in: act() may move on to the next phase after computing it
        self.in_contact = skill.phase in skill.CONTACT
        return skill.act(s)


class _NoisyCopy(torch.nn.Module):
    def __init__(self, noise_std: float, seed: int | None) -> None:
        super().__init__()
        if noise_std < 0 or not math.isfinite(noise_std):
            raise ValueError(f"noise_std must be a finite number >= 0, got {noise_std}")
        self.noise_std = float(noise_std)
        self.gen = torch.Generator().manual_seed(seed) if seed is not None else None

    def forward(self, expert_action: torch.Tensor) -> torch.Tensor:
        if self.noise_std == 0:
            return expert_action.clone()
        noise = torch.randn(expert_action.shape, generator=self.gen, dtype=expert_action.dtype) * self.noise_std
        out = expert_action + noise.to(expert_action.device)
        # the gripper command stays the expert's: noise there only flips grasps
        out[..., 6] = expert_action[..., 6]
        return out.clamp(-1.0, 1.0)


class ExpertPolicy(TensorDictModule):
    """Writes ``"action"`` from the env's ``"expert_action"`` (env made with ``expert=True``),
    plus clipped Gaussian noise on the 6 pose dimensions."""

    def __init__(self, noise_std: float = 0.0, seed: int | None = None) -> None:
        super().__init__(_NoisyCopy(noise_std, seed), in_keys=["expert_action"], out_keys=["action"])
