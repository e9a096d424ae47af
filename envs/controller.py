"""Differential-IK controller: 7-D normalised action -> joint position targets.

The action is a delta end-effector pose relative to the current pose (position scaled to
``pos_scale`` metres, axis-angle rotation scaled to ``rot_scale`` rad) and a gripper command.
One damped-least-squares step on the TCP Jacobian gives the joint targets for the position
servos; a null-space pull towards the home posture keeps the redundant joint from drifting.
"""

from __future__ import annotations

import mujoco
import numpy as np

from di2_trl.envs.arm import HOME_QPOS, JOINT_LIMITS, ArmHandles


def quat_to_mat(q: np.ndarray) -> np.ndarray:
    m = np.empty(9)
    mujoco.mju_quat2Mat(m, np.asarray(q, float))
    return m.reshape(3, 3)


def mat_to_quat(m: np.ndarray) -> np.ndarray:
    q = np.empty(4)
    mujoco.mju_mat2Quat(q, np.asarray(m, float).reshape(9))
    return q


def axis_angle_to_mat(v: np.ndarray) -> np.ndarray:
    angle = float(np.linalg.norm(v))
    if angle < 1e-9:
        return np.eye(3)
    q = np.empty(4)
    mujoco.mju_axisAngle2Quat(q, np.asarray(v, float) / angle, angle)
    return quat_to_mat(q)


def mat_to_axis_angle(m: np.ndarray) -> np.ndarray:
    q = mat_to_quat(m)
    v = np.empty(3)
    mujoco.mju_quat2Vel(v, q, 1.0)
    return v


class DiffIKController:
    def __init__(
        self,
        model: mujoco.MjModel,
        arm: ArmHandles,
        *,
        pos_scale: float = 0.05,
        rot_scale: float = 0.5,
        workspace_low=(0.2, -0.4, 0.005),
        workspace_high=(0.85, 0.4, 0.6),
        damping: float = 0.05,
        nullspace_gain: float = 0.2,
    ) -> None:
        self.model = model
        self.pos_scale, self.rot_scale = pos_scale, rot_scale
        self.low = np.asarray(workspace_low, float)
        self.high = np.asarray(workspace_high, float)
        self.damping = damping
        self.null_gain = nullspace_gain
        self.site = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SITE, arm.tcp_site)
        self.qadr = np.array([model.jnt_qposadr[mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, j)]
                              for j in arm.joints])
        self.dadr = np.array([model.jnt_dofadr[mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, j)]
                              for j in arm.joints])
        self.act = np.array([mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_ACTUATOR, a) for a in arm.actuators])
        self.grip_act = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_ACTUATOR, arm.gripper_actuator)
        self._jp = np.zeros((3, model.nv))
        self._jr = np.zeros((3, model.nv))

    def ee_pose(self, data: mujoco.MjData) -> tuple[np.ndarray, np.ndarray]:
        return data.site_xpos[self.site].copy(), data.site_xmat[self.site].reshape(3, 3).copy()

    def apply(self, data: mujoco.MjData, action: np.ndarray) -> None:
        """Write joint and gripper targets for a normalised action into ``data.ctrl``."""
        pos, rot = self.ee_pose(data)
        target = np.clip(pos + action[:3] * self.pos_scale, self.low, self.high)
        r_target = axis_angle_to_mat(action[3:6] * self.rot_scale) @ rot
        err = np.concatenate([target - pos, mat_to_axis_angle(r_target @ rot.T)])
        mujoco.mj_jacSite(self.model, data, self._jp, self._jr, self.site)
        jac = np.concatenate([self._jp[:, self.dadr], self._jr[:, self.dadr]])
        jjt = jac @ jac.T + (self.damping**2) * np.eye(6)
        pinv = jac.T @ np.linalg.solve(jjt, np.eye(6))
        q = data.qpos[self.qadr]
        dq = pinv @ err
        dq += (np.eye(7) - pinv @ jac) @ (self.null_gain * (HOME_QPOS - q))
        data.ctrl[self.act] = np.clip(q + dq, JOINT_LIMITS[:, 0], JOINT_LIMITS[:, 1])
        # action -1 = open (ctrl 1), +1 = closed (ctrl 0)
        data.ctrl[self.grip_act] = float(np.clip((1.0 - action[6]) / 2.0, 0.0, 1.0))

    def reset(self, data: mujoco.MjData) -> None:
        data.qpos[self.qadr] = HOME_QPOS
        data.ctrl[self.act] = HOME_QPOS
        data.ctrl[self.grip_act] = 1.0
