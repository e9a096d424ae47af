"""The TorchRL env: one tabletop task, RGB + metric depth from two cameras, 20 Hz delta-pose control."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import ClassVar

import mujoco
import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Bounded, Categorical, Composite, NonTensor, Unbounded
from torchrl.envs import EnvBase

from di2_trl import keys
from di2_trl.config import Config
from di2_trl.envs.cameras import CAMERA_NAMES, DEFAULT_FRONT_VIEW, extrinsics, front_view, intrinsics
from di2_trl.envs.controller import DiffIKController, mat_to_quat
from di2_trl.envs.experts import TaskExpert
from di2_trl.envs.render import CameraRenderer
from di2_trl.envs.state import SceneState
from di2_trl.envs.tasks import get_task
from di2_trl.envs.tasks.spec import EVAL_SEED_BASE, PlacementError, TaskSpec, jittered_layout, task_success
from di2_trl.envs.world import build_world

PROPRIO_DIM = 15  # ee pos (3), ee quat wxyz (4), gripper opening (1), joint positions (7)
MAX_QVEL = 1e3  # |qvel| above this (rad/s, m/s) is a blow-up of the simulation, not motion of the scene

_W = mujoco.mjtWarning
# MuJoCo warnings after which a step's result is not the simulated continuation of the state it started from
# (MuJoCo 4.0.1; counted in ``data.warning[w].number``, which accumulates until ``mj_resetData``):
# - BADQPOS / BADQVEL / BADQACC: a NaN or huge (> 1e10) position, velocity or acceleration; MuJoCo then *resets
#   the data to the model's default pose* in the middle of the step and carries on, so the scene looks sane
#   (finite, slow) while it is another scene;
# - BADCTRL: a NaN or huge control; MuJoCo zeroes every control for that step: the arm is driven to the
#   actuators' zero targets instead of the commanded ones;
# - CONTACTFULL / CNSTRFULL: the arena memory is full; contacts, or every constraint row, are dropped for that
#   step, so objects pass through each other and the table.
# Left out: mjWARN_INERTIA (a near-singular mass matrix whose pivot MuJoCo clamps) says that the *model* is
# degenerate (a body without mass), nothing is reset and the state stays finite; these worlds never raise it
# (tests/test_env.py checks that a long rollout raises no warning at all), and the huge accelerations a clamped
# pivot could cause are caught by BADQACC and MAX_QVEL.
DIVERGENCE_WARNINGS: tuple[int, ...] = tuple(int(w) for w in (
    _W.mjWARN_BADQPOS, _W.mjWARN_BADQVEL, _W.mjWARN_BADQACC, _W.mjWARN_BADCTRL, _W.mjWARN_CONTACTFULL,
    _W.mjWARN_CNSTRFULL,
))
_DIVERGENCE_INDEX = np.array(DIVERGENCE_WARNINGS, np.intp)
NONFINITE_ACTION_MODES = ("raise", "fail")


@dataclass
class EnvConfig(Config):
    BOUNDS: ClassVar[dict[str, str]] = {
        "height": "[8, 2048]",
        "width": "[8, 2048]",
        "control_hz": "(0, 1000]",
        "substeps": "[1, 1000]",
        "pos_scale": "(0, 1]",
        "rot_scale": "(0, 10]",
        "max_steps": "[0, 100000]",
    }
    # the shipped pre-trained policy's and the study's datasets' size (a policy fed other sizes sees resized frames)
    height: int = 64
    width: int = 64
    cameras: tuple[str, ...] = CAMERA_NAMES
    render: bool = True  # False: physics only (expert evaluation); images are zeros
    use_meshes: bool = False  # draw the real Panda meshes (slow on the CPU rasteriser)
    control_hz: float = 20.0
    substeps: int = 10
    pos_scale: float = 0.05
    rot_scale: float = 0.5
    depth_near: float = 0.01
    depth_far: float = 3.0
    max_steps: int = 0  # 0: the task's own step limit
    # "layout": LIBERO-style, each task's fixed nominal layout jittered per episode (see
    # envs.tasks.spec.jittered_layout); "scatter": every object anywhere on the table
    placement: str = "layout"
    layout_jitter: float = 0.03  # metres, per axis
    layout_yaw_jitter: float = 0.25  # radians
    # the front camera's framing, versioned (envs.cameras.FRONT_VIEWS): "v1" (every dataset and checkpoint made
    # before it existed) or "agentview" (LIBERO-like, the objects several pixels wide at 64 px)
    front_view: str = DEFAULT_FRONT_VIEW

    def __post_init__(self) -> None:
        super().__post_init__()
        self.cameras = tuple(self.cameras)
        bad = [c for c in self.cameras if c not in CAMERA_NAMES]
        if bad or not self.cameras:
            raise ValueError(f"cameras must be a non-empty subset of {CAMERA_NAMES}, got {self.cameras}")
        if self.height < 8 or self.width < 8:
            raise ValueError(f"height/width must be >= 8, got {self.height}x{self.width}")
        if self.substeps < 1 or self.control_hz <= 0:
            raise ValueError(f"substeps must be >= 1 and control_hz > 0, got {self.substeps}, {self.control_hz}")
        front_view(self.front_view)  # an unknown framing is refused here, naming the valid ones
        if self.placement not in ("layout", "scatter"):
            raise ValueError(f"placement must be 'layout' or 'scatter', got {self.placement!r}")
        if self.layout_jitter < 0 or self.layout_yaw_jitter < 0:
            raise ValueError(f"layout jitter must be >= 0, got {self.layout_jitter}, {self.layout_yaw_jitter}")
        if not 0 < self.depth_near < self.depth_far:
            raise ValueError(f"need 0 < depth_near < depth_far, got {self.depth_near}, {self.depth_far}")


class TabletopEnv(EnvBase):
    """A Panda-like arm on a table solving one task; batch size ``[]``.

    An episode ends (``terminated``) on success, on a divergence of the physics (``diverged``: a MuJoCo
    warning of :data:`DIVERGENCE_WARNINGS` during the step or at the reset, a non-finite or runaway state),
    or, with ``nonfinite_action="fail"``, on a NaN/inf action (``nonfinite_action``: the physics is not
    stepped). With ``"raise"`` (the default, and what data collection uses: the scripted expert never emits
    one, so one is a bug to report) a NaN/inf action raises ``ValueError``; evaluation uses ``"fail"``, so
    that a policy's NaN fails its episode instead of the whole evaluation. ``success`` is never set in an
    episode that diverged or received a non-finite action.

    ``depth=False``: no depth at all, neither in the observation spec nor in the observations, and the z-buffer is
    not read back: the env of a policy that reads RGB only (evaluation with modality ``"rgb"``); a dataset needs
    depth, so data collection keeps the default.

    ``init_seeds``: the initial states of the coming resets, in order; once they are used up a reset raises,
    unless ``repeat_init_seeds``, with which they start again from the first (an evaluation env that a stock
    ``rollout``, ``check_env_specs`` or collector resets any number of times; each step carries its
    ``init_seed``)."""

    def __init__(
        self,
        task: str | TaskSpec,
        config: EnvConfig | None = None,
        *,
        seed: int | None = None,
        init_seeds: Sequence[int] | None = None,
        expert: bool = False,
        strings: bool = True,
        nonfinite_action: str = "raise",
        repeat_init_seeds: bool = False,
        depth: bool = True,
    ) -> None:
        super().__init__(device="cpu", batch_size=torch.Size([]))
        if nonfinite_action not in NONFINITE_ACTION_MODES:
            raise ValueError(f"nonfinite_action must be one of {NONFINITE_ACTION_MODES}, got {nonfinite_action!r}")
        self.nonfinite_action = nonfinite_action
        self.task = get_task(task) if isinstance(task, str) else task
        self.config = config or EnvConfig()
        cfg = self.config
        self.expert_enabled = expert
        # False: no instruction / task-name entries. A string makes ParallelEnv pickle it through a pipe
        # every step; a worker whose task the parent knows (data collection) need not send it.
        self.strings = strings
        self.depth = depth
        self.max_steps = cfg.max_steps or self.task.max_steps
        self.world = build_world(self.task.objects, height=cfg.height, width=cfg.width,
                                 timestep=1.0 / cfg.control_hz / cfg.substeps, use_meshes=cfg.use_meshes,
                                 depth_near=cfg.depth_near, depth_far=cfg.depth_far, front=cfg.front_view)
        self.model = self.world.model
        self.data = mujoco.MjData(self.model)
        self.state = SceneState(self.world, self.data)
        self.controller = DiffIKController(self.model, self.world.arm, pos_scale=cfg.pos_scale,
                                           rot_scale=cfg.rot_scale)
        self._finger_q = [self.model.jnt_qposadr[mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_JOINT, j)]
                          for j in self.world.arm.finger_joints]
        self._renderer: CameraRenderer | None = None
        self._init_queue = [int(s) for s in init_seeds] if init_seeds is not None else None
        for s in self._init_queue or ():
            if s < 0:
                raise ValueError(f"init seeds must be >= 0, got {s}")
        if repeat_init_seeds and not self._init_queue:
            raise ValueError("repeat_init_seeds needs a non-empty list of init_seeds")
        self._init_cycle = list(self._init_queue) if repeat_init_seeds and self._init_queue else None
        self._rng = np.random.default_rng(seed)
        self._expert = TaskExpert(self.task) if expert else None
        self._expert_act = np.zeros(keys.ACTION_DIM, np.float32)
        self._steps = 0
        self._init_seed = -1
        self._diverged = False
        self._nonfinite = False  # the episode ended on a NaN/inf action (nonfinite_action="fail")
        self._succeeded = False
        self._make_specs()
        if seed is not None:
            self.set_seed(seed)

    # --- specs ----------------------------------------------------------------------------
    def _make_specs(self) -> None:
        cfg = self.config
        h, w = cfg.height, cfg.width
        near, far = self._near_far()
        obs = {
            keys.RGB: Composite({c: Bounded(0, 255, (3, h, w), dtype=torch.uint8) for c in cfg.cameras}),
            **({keys.DEPTH: Composite({c: Bounded(near, far, (1, h, w), dtype=torch.float32) for c in cfg.cameras})}
               if self.depth else {}),
            keys.PROPRIO: Unbounded((PROPRIO_DIM,), dtype=torch.float32),
            **({keys.INSTRUCTION: NonTensor(shape=(), example_data=self.task.instruction),
                keys.TASK_NAME: NonTensor(shape=(), example_data=self.task.name)} if self.strings else {}),
            keys.INIT_SEED: Unbounded((), dtype=torch.int64),
            keys.SUCCESS: Categorical(2, (1,), dtype=torch.bool),
            keys.DIVERGED: Categorical(2, (1,), dtype=torch.bool),
            keys.NONFINITE_ACTION: Categorical(2, (1,), dtype=torch.bool),
        }
        if self.expert_enabled:
            obs[keys.EXPERT_ACTION] = Bounded(-1.0, 1.0, (keys.ACTION_DIM,), dtype=torch.float32)
            obs[keys.EXPERT_CONTACT] = Categorical(2, (1,), dtype=torch.bool)
        self.observation_spec = Composite(obs)
        self.action_spec = Bounded(-1.0, 1.0, (keys.ACTION_DIM,), dtype=torch.float32)
        self.reward_spec = Unbounded((1,), dtype=torch.float32)
        self.done_spec = Composite(
            {k: Categorical(2, (1,), dtype=torch.bool) for k in (keys.DONE, keys.TERMINATED, keys.TRUNCATED)}
        )

    def _near_far(self) -> tuple[float, float]:
        ext = self.model.stat.extent
        return float(self.model.vis.map.znear * ext), float(self.model.vis.map.zfar * ext)

    # --- public helpers -------------------------------------------------------------------
    def camera_info(self) -> dict[str, dict]:
        near, far = self._near_far()
        mujoco.mj_kinematics(self.model, self.data)
        mujoco.mj_camlight(self.model, self.data)
        out = {}
        for c in self.config.cameras:
            cid = mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_CAMERA, c)
            out[c] = {
                "intrinsics": intrinsics(float(self.model.cam_fovy[cid]), self.config.height, self.config.width),
                "extrinsics": extrinsics(self.model, self.data, c),
                "near": near,
                "far": far,
                "height": self.config.height,
                "width": self.config.width,
                "depth_units": "m",
                "convention": "camera looks along -z, +y up; image row 0 is the top",
            }
        return out

    @property
    def scene(self) -> SceneState:
        """Privileged physics state (for experts, tests and debugging; not an observation)."""
        return self.state

    # --- EnvBase --------------------------------------------------------------------------
    def _set_seed(self, seed: int | None) -> None:
        self._rng = np.random.default_rng(seed)

    def _next_init_seed(self) -> int:
        if self._init_queue is not None:
            if not self._init_queue and self._init_cycle is not None:
                self._init_queue = list(self._init_cycle)
            if not self._init_queue:
                raise ValueError(f"{self.task.name}: the queue of init_seeds is exhausted")
            return self._init_queue.pop(0)
        # demonstration seeds: below EVAL_SEED_BASE, so never an evaluation initial state
        return int(self._rng.integers(0, EVAL_SEED_BASE))

    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        init_seed = self._next_init_seed()
        self._init_seed = init_seed
        rng = np.random.default_rng(init_seed)
        cfg = self.config
        if cfg.placement == "layout":
            layout, drawers = jittered_layout(self.task, rng, cfg.layout_jitter, cfg.layout_yaw_jitter)
        else:
            for _ in range(20):
                try:
                    layout, drawers = self.task.sampler(rng)
                    break
                except PlacementError:
                    continue
            else:  # pragma: no cover - samplers are tested on every task
                raise RuntimeError(f"{self.task.name}: no collision-free layout for init seed {init_seed}")
        mujoco.mj_resetData(self.model, self.data)
        self.controller.reset(self.data)
        for a in self._finger_q:
            self.data.qpos[a] = 0.04
        for name, (x, y, yaw) in layout.items():
            self.state.place(name, x, y, yaw)
        for cab, q in drawers.items():
            self.state.set_drawer(cab, q)
        mujoco.mj_forward(self.model, self.data)
        # let objects settle on the table before the first frame; mj_resetData above zeroed the warning
        # counters, so any count now arose while settling: an initial state that blew up (and that MuJoCo may
        # have reset to the default pose) is an episode that diverged from the start (its first step ends it)
        self._diverged = False
        try:
            for _ in range(10):
                mujoco.mj_step(self.model, self.data)
        except mujoco.FatalError:  # MuJoCo raises on some divergences; end the episode instead
            self._diverged = True
        self._diverged = self._diverged or self._state_is_bad(np.zeros(len(DIVERGENCE_WARNINGS), np.int64))
        self._steps = 0
        self._nonfinite = False
        self._succeeded = (not self._diverged) and task_success(self.state, self.task)
        if self._expert is not None:
            self._expert.reset()
        obs = self._observation()
        if self._renderer is not None:  # episodes may be stepped in another thread than the reset (Ray actors)
            self._renderer.release()
        return obs

    def _check_action(self, action: torch.Tensor) -> np.ndarray | None:
        """The clipped action, or None for a NaN/inf one with ``nonfinite_action="fail"``."""
        if action.shape != (keys.ACTION_DIM,):
            raise ValueError(f"action must have shape ({keys.ACTION_DIM},), got {tuple(action.shape)}")
        a = action.detach().to(torch.float64).cpu().numpy()
        if not np.all(np.isfinite(a)):
            if self.nonfinite_action == "fail":
                return None
            raise ValueError(f"{self.task.name}: action contains NaN/inf: {a.tolist()}")
        return np.clip(a, -1.0, 1.0)

    def _warning_counts(self) -> np.ndarray:
        # one fancy index of MuJoCo's count array (a copy): a sixth of the time of reading the counts one by one
        return self.data.warning.number[_DIVERGENCE_INDEX]

    def _state_is_bad(self, before: np.ndarray) -> bool:
        """A divergence warning was raised since the counts ``before``, or the state is not finite / runs away."""
        d = self.data
        return bool(
            np.any(self._warning_counts() > before)
            or not np.all(np.isfinite(d.qpos))
            or not np.all(np.isfinite(d.qvel))
            or float(np.abs(d.qvel).max(initial=0.0)) > MAX_QVEL
        )

    def _advance(self, a: np.ndarray) -> None:
        """One control step of the physics from a checked action; updates the episode flags."""
        if not self._diverged:
            # the counters accumulate over the episode (mj_resetData zeroes them): a *new* warning is a divergence
            before = self._warning_counts()
            self.controller.apply(self.data, a)
            try:
                mujoco.mj_step(self.model, self.data, nstep=self.config.substeps)
            except mujoco.FatalError:  # MuJoCo raises on some divergences; end the episode instead
                self._diverged = True
            self._diverged = self._diverged or self._state_is_bad(before)
        self._steps += 1
        self._succeeded = (not self._diverged) and task_success(self.state, self.task)

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        a = self._check_action(tensordict.get(keys.ACTION))
        was = self._succeeded
        if a is None:  # a NaN/inf action (nonfinite_action="fail"): the episode fails, the physics stays
            self._nonfinite = True
            self._succeeded = False
            self._steps += 1
        else:
            self._advance(a)
        out = self._observation()
        terminated = self._succeeded or self._diverged or self._nonfinite
        truncated = self._steps >= self.max_steps and not terminated
        # one update: each set() would validate and re-check the key on its own
        out.update({
            keys.REWARD: torch.tensor([1.0 if (self._succeeded and not was) else 0.0]),
            keys.TERMINATED: torch.tensor([terminated]),
            keys.TRUNCATED: torch.tensor([truncated]),
            keys.DONE: torch.tensor([terminated or truncated]),
        })
        return out

    def expert_episode(self) -> tuple[bool, int, bool]:
        """Run the noise-free expert from the current reset to the episode's end, without building
        observations: the fast path for expert evaluation (same physics, expert and predicates as
        ``step``). Returns (success, steps, diverged)."""
        if self._expert is None:
            raise ValueError("expert_episode needs an env made with expert=True")
        # the expert is stateful: continue from the action the last observation carried, rounded to
        # float32 as it would be through a tensordict, so that this equals the step() path exactly
        act = self._expert_act
        while not (self._succeeded or self._diverged) and self._steps < self.max_steps:
            self._advance(np.clip(act, -1.0, 1.0).astype(np.float32).astype(np.float64))
            act = self._expert.act(self.state)
        self._expert_act = act
        return self._succeeded, self._steps, self._diverged

    def _observation(self) -> TensorDict:
        cfg = self.config
        d = self.data
        if self._diverged:
            # recover a finite state so that rendering and the next reset work
            mujoco.mj_resetData(self.model, self.data)
            self.controller.reset(self.data)
            mujoco.mj_forward(self.model, self.data)
        pos, mat = self.controller.ee_pose(d)
        proprio = np.concatenate([pos, mat_to_quat(mat), [self.state.gripper_opening()], d.qpos[self.controller.qadr]])
        rgb, depth = {}, {}
        if cfg.render:
            if self._renderer is None:
                self._renderer = CameraRenderer(self.model, cfg.cameras, cfg.height, cfg.width, depth=self.depth)
            for c, (im, dp) in self._renderer.render(d).items():
                rgb[c] = torch.from_numpy(im)
                if dp is not None:
                    depth[c] = torch.from_numpy(dp)
        else:
            near, far = self._near_far()
            for c in cfg.cameras:
                rgb[c] = torch.zeros(3, cfg.height, cfg.width, dtype=torch.uint8)
                if self.depth:
                    depth[c] = torch.full((1, cfg.height, cfg.width), far, dtype=torch.float32)
        # made on the env's device: TorchRL's step() would otherwise rebuild a device-less one, entry by entry, on it
        dev = self.device
        out = TensorDict(
            {
                keys.RGB: TensorDict(rgb, batch_size=(), device=dev),
                **({keys.DEPTH: TensorDict(depth, batch_size=(), device=dev)} if self.depth else {}),
                keys.PROPRIO: torch.as_tensor(proprio, dtype=torch.float32),
                keys.INIT_SEED: torch.tensor(self._init_seed, dtype=torch.int64),
                keys.SUCCESS: torch.tensor([self._succeeded]),
                keys.DIVERGED: torch.tensor([self._diverged]),
                keys.NONFINITE_ACTION: torch.tensor([self._nonfinite]),
            },
            batch_size=(),
            device=dev,
        )
        if self.strings:
            out.set_non_tensor(keys.INSTRUCTION, self.task.instruction)
            out.set_non_tensor(keys.TASK_NAME, self.task.name)
        if self._expert is not None:
            act = self._expert.act(self.state) if not self._diverged else np.zeros(7, np.float32)
            self._expert_act = act
            out.set(keys.EXPERT_ACTION, torch.as_tensor(np.clip(act, -1, 1), dtype=torch.float32))
            out.set(keys.EXPERT_CONTACT, torch.tensor([self._expert.in_contact and not self._diverged]))
        return out

    def close(self, *, raise_if_closed: bool = True) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None
        super().close(raise_if_closed=raise_if_closed)


def make_env(
    task: str,
    config: EnvConfig | None = None,
    *,
    seed: int | None = None,
    init_seeds: Sequence[int] | None = None,
    expert: bool = False,
    strings: bool = True,
    nonfinite_action: str = "raise",
    repeat_init_seeds: bool = False,
    depth: bool = True,
) -> TabletopEnv:
    """Build the env of task ``"suite/task"`` (see :func:`envs.list_tasks`); ``init_seeds``,
    ``repeat_init_seeds``, ``nonfinite_action``, ``depth``: see :class:`TabletopEnv`."""
    return TabletopEnv(task, config, seed=seed, init_seeds=init_seeds, expert=expert, strings=strings,
                       nonfinite_action=nonfinite_action, repeat_init_seeds=repeat_init_seeds, depth=depth)


