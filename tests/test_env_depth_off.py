"""make_env(..., depth=False) (RGB-only evaluation): no depth in spec or output, everything else as with depth; the
renderer's outputs equal the former render path's; evaluation sets it from the modality; a depth-reading policy on
an env without depth and a collection without depth are refused by name."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule, TensorDictSequential
from torchrl.envs.utils import check_env_specs

from di2_trl import envs, keys
from di2_trl.data.collect import CollectConfig, _expert_env, _resolve
from di2_trl.envs.render import CameraRenderer
from di2_trl.evaluation.rollout import DeployedPolicy, make_task_env

TASK = "base/stack_green_on_orange"
SIZE = 32


pytestmark = pytest.mark.usefixtures("one_torch_thread")


def _former_render(r: CameraRenderer, data: mujoco.MjData) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """CameraRenderer.render as it was before depth became optional (kept here as the reference)."""
    r._ensure()
    r._gl.make_current()
    rgb_buf = np.empty((r.height, r.width, 3), np.uint8)
    z_buf = np.empty((r.height, r.width), np.float32)
    out = {}
    first = True
    for name, cid in r.cam_ids.items():
        r._cam.fixedcamid = cid
        if first:
            mujoco.mjv_updateScene(r.model, data, r._opt, None, r._cam, mujoco.mjtCatBit.mjCAT_ALL, r._scene)
            first = False
        else:
            mujoco.mjv_updateCamera(r.model, data, r._cam, r._scene)
            mujoco.mjv_makeLights(r.model, data, r._scene)
        mujoco.mjr_render(r._viewport, r._scene, r._ctx)
        mujoco.mjr_readPixels(rgb_buf, z_buf, r._viewport, r._ctx)
        rgb = np.ascontiguousarray(rgb_buf[::-1].transpose(2, 0, 1))
        z = z_buf[::-1]
        depth = r.near / (1.0 - z * (1.0 - r.near / r.far))
        depth = np.clip(depth, r.near, r.far).astype(np.float32)[None]
        out[name] = (rgb, np.ascontiguousarray(depth))
    return out


def _env(depth: bool = True, render: bool = True) -> envs.TabletopEnv:
    spec = envs.get_task(TASK)
    return envs.make_env(TASK, envs.EnvConfig(height=SIZE, width=SIZE, render=render),
                         init_seeds=spec.eval_seeds[:2], depth=depth)


def _actions(n: int) -> list[torch.Tensor]:
    g = torch.Generator().manual_seed(0)
    return [torch.rand(keys.ACTION_DIM, generator=g) * 2 - 1 for _ in range(n)]


def _rollout(env: envs.TabletopEnv, n: int = 4) -> list[TensorDict]:
    td = env.reset()
    out = [td.clone()]
    for a in _actions(n):
        td["action"] = a
        nxt = env.step(td)["next"]
        out.append(nxt.clone())
        td = nxt
    return out


def test_render_equals_the_former_render_path():
    env = _env()
    try:
        env.reset()
        for a in _actions(3):
            env.step(TensorDict({"action": a}, []))
        r = env._renderer
        got, ref = r.render(env.data), _former_render(r, env.data)
        assert list(got) == list(ref) == list(envs.EnvConfig().cameras)
        for c in ref:
            assert got[c][0].dtype == ref[c][0].dtype and np.array_equal(got[c][0], ref[c][0])
            assert got[c][1].dtype == ref[c][1].dtype and got[c][1].shape == ref[c][1].shape
            assert np.array_equal(got[c][1], ref[c][1])  # bit for bit, not approximately
            assert got[c][1].flags.c_contiguous and got[c][0].flags.c_contiguous
        # new arrays every call: an observation keeps its frames
        again = r.render(env.data)
        assert not np.shares_memory(again["front"][1], got["front"][1])
        no_depth = CameraRenderer(env.model, r.cam_ids, SIZE, SIZE, depth=False)
        try:
            plain = no_depth.render(env.data)
            for c in ref:
                assert plain[c][1] is None and np.array_equal(plain[c][0], ref[c][0])
        finally:
            no_depth.close()
    finally:
        env.close()


def test_depth_off_removes_depth_and_nothing_else():
    with_depth, without = _env(), _env(depth=False)
    try:
        assert keys.DEPTH not in without.observation_spec.keys()
        expected = with_depth.observation_spec.clone()
        del expected[keys.DEPTH]
        assert without.observation_spec == expected
        assert list(without.observation_spec.keys(True, True)) == list(expected.keys(True, True))
        a, b = _rollout(with_depth), _rollout(without)
        for x, y in zip(a, b, strict=True):
            assert keys.DEPTH in x.keys() and keys.DEPTH not in y.keys()
            want = [k for k in x.keys(True, True) if not (isinstance(k, tuple) and k[0] == keys.DEPTH)]
            assert list(y.keys(True, True)) == want  # same entries, same order
            for k in want:
                u, v = x.get(k), y.get(k)
                assert (u == v) if isinstance(u, str) else torch.equal(u, v), k
        check_env_specs(without)  # on the second initial state
    finally:
        with_depth.close()
        without.close()


def test_depth_off_without_rendering():
    env = _env(depth=False, render=False)
    try:
        td = env.reset()
        assert keys.DEPTH not in td.keys() and td.get(keys.rgb("front")).abs().sum() == 0
    finally:
        env.close()


def test_evaluation_sets_depth_from_the_modality():
    cfg = envs.EnvConfig(height=SIZE, width=SIZE, max_steps=3).to_dict()
    seeds = envs.get_task(TASK).eval_seeds[:1]
    rgb = make_task_env(TASK, cfg, seeds, "rgb", 0.0, 0)
    rgbd = make_task_env(TASK, cfg, seeds, "rgbd", 0.0, 0)
    try:
        assert isinstance(rgb, envs.TabletopEnv) and rgb.depth is False
        assert rgb.config.to_dict() == envs.EnvConfig.from_dict(cfg).to_dict()  # the recorded config, unchanged
        assert keys.DEPTH not in rgb.observation_spec.keys() and keys.DEPTH not in rgb.reset().keys()
        assert rgbd.depth is True and rgbd.reset().get(keys.depth("front")).shape == (1, SIZE, SIZE)
    finally:
        rgb.close()
        rgbd.close()


def test_a_depth_policy_on_an_env_without_depth_is_refused_by_name():
    key = keys.depth("front")
    mod = TensorDictModule(lambda d: d.reshape(-1)[: keys.ACTION_DIM].unsqueeze(0).expand(d.shape[0], -1),
                           in_keys=[key], out_keys=[keys.ACTION])
    policy = DeployedPolicy(TensorDictSequential(mod))
    td = TensorDict({keys.rgb("front"): torch.zeros(1, 3, SIZE, SIZE, dtype=torch.uint8)}, [1])
    with pytest.raises(ValueError, match=r"depth.*front.*make_env\(\.\.\., depth=False\).*'rgbd'"):
        policy(td)
    td.set(key, torch.ones(1, 1, SIZE, SIZE))
    assert policy(td).get(keys.ACTION).shape == (1, keys.ACTION_DIM)


def test_collection_keeps_depth():
    """Collection's task envs render depth (tests/test_data_collect.py checks it reaches the dataset)."""
    cfg = CollectConfig(suite="base", tasks=["stack_green_on_orange"], size=SIZE, demos=1)
    env = _expert_env(envs.make_env, _resolve(cfg)[2], TASK, envs.get_task(TASK).eval_seeds[:1])
    try:
        assert env.depth is True and keys.DEPTH in env.observation_spec.keys()
        assert env.reset().get(keys.depth("wrist")).shape == (1, SIZE, SIZE)
    finally:
        env.close()
    with pytest.raises(ValueError, match=r"env.depth = False.*records depth"):
        CollectConfig(suite="base", demos=1, env={"depth": False})
