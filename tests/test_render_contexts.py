"""Several envs in one process each own a GL context: closing one (a task switch) must not damage the
others' renders. Until session 5 ``CameraRenderer.close`` freed its MuJoCo render context in whichever
GL context was current, which deleted another env's offscreen buffers: its front image then equalled
its wrist image and its depth became constant (reliability issue, item 1)."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch
from tensordict.nn import TensorDictModuleBase

from di2_trl import envs, keys
from di2_trl.data.collect import CollectConfig, collect
from di2_trl.data.storage import open_dataset
from di2_trl.evaluation.rollout import collect_episodes, traj_task
from di2_trl.modules.config import tiny_config
from di2_trl.policies import build_policy

SIZE = 16
# three tasks over two envs of one process: each env switches tasks (closes a task env) while the
# other one was the last to render
TASKS = ["goal/open_drawer", "goal/close_drawer", "goal/red_cube_on_plate"]


def _frames(td) -> dict[str, torch.Tensor]:
    return {f"{kind}/{c}": td.get((kind, c)) for kind in (keys.RGB, keys.DEPTH) for c in envs.EnvConfig().cameras}


def test_closing_one_env_leaves_the_others_renders_intact() -> None:
    cfg = envs.EnvConfig(height=SIZE, width=SIZE)
    alone = envs.make_env(TASKS[0], cfg, init_seeds=[5])
    want = _frames(alone.reset())
    alone.close()
    es = [envs.make_env(TASKS[0], cfg, init_seeds=[5, 5]) for _ in range(3)]
    for e in es:
        e.reset()  # es[2] renders last: its GL context is the current one
    es[1].close()
    got = _frames(es[2].reset())
    for k, v in want.items():
        assert torch.equal(got[k], v), f"{k} changed after closing another env"
    assert not torch.equal(got[f"{keys.RGB}/front"], got[f"{keys.RGB}/wrist"])
    for e in (es[0], es[2]):
        e.close()


def test_collection_with_several_envs_per_worker_stores_the_same_frames(tmp_path: Path) -> None:
    cfg = CollectConfig(suite="goal", tasks=[t.split("/")[1] for t in TASKS], demos=2, seed=11, size=SIZE)
    one = open_dataset(collect(cfg, tmp_path / "one", workers=1, envs_per_worker=1, progress=False), verify="full")
    two = open_dataset(collect(cfg, tmp_path / "two", workers=1, envs_per_worker=2, progress=False), verify="full")
    assert one.manifest["episodes"] == two.manifest["episodes"]
    for k in one.data.keys(True, True):
        assert torch.equal(one.data.get(k), two.data.get(k)), f"stored {k} differs with 2 envs per worker"
    for k in one.final.keys(True, True):
        assert torch.equal(one.final.get(k), two.final.get(k)), f"final {k} differs with 2 envs per worker"
    rgb = two.data.get(keys.rgb("front"))
    assert not (rgb == two.data.get(keys.rgb("wrist"))).flatten(1).all(1).any(), "a front frame equals its wrist"


class _MovingArm(TensorDictModuleBase):
    """The same action in every env: a batched policy's float rounding cannot make episodes differ."""

    in_keys: list = []
    out_keys = [keys.ACTION]

    def forward(self, td):
        return td.set(keys.ACTION, torch.tensor([0.4, -0.3, -0.5, 0.0, 0.0, 0.2, -1.0]).expand(*td.batch_size, 7))


@pytest.mark.parametrize("envs_per_worker", [2, 3])
def test_evaluation_with_several_envs_per_worker_sees_the_same_frames(envs_per_worker: int) -> None:
    chains = build_policy("rgb", tiny_config())  # only its history primer is used
    items = [(t, s) for t in TASKS for s in envs.get_task(t).eval_seeds[:2]]
    env_cfg = {"height": SIZE, "width": SIZE, "max_steps": 3}

    def run(k: int) -> dict[tuple[str, int], dict[str, torch.Tensor]]:
        out = {}
        for traj in collect_episodes(items, chains.make_tensordict_primer(), _MovingArm(),
                                     env_cfg=env_cfg, max_steps=3, modality="rgbd", depth_noise=0.0, noise_seed=0,
                                     workers=1, backend="parallel_env", envs_per_worker=k):
            out[traj_task(traj), int(traj.get(keys.INIT_SEED)[0])] = _frames(traj)
        return out

    ref, got = run(1), run(envs_per_worker)
    assert set(got) == set(ref) == set(items)
    for ep, frames in ref.items():
        for k, v in frames.items():
            assert torch.equal(got[ep][k], v), f"{ep} {k} differs with {envs_per_worker} envs per worker"


def test_an_env_reset_in_one_thread_renders_in_another() -> None:
    """A Ray actor builds and resets its env in one thread and steps it in another; an EGL context is
    current to one thread at a time, so the step's render failed (EGL_BAD_ACCESS) until the env
    released its context at the end of each reset."""
    import threading

    cfg = envs.EnvConfig(height=SIZE, width=SIZE)
    ref = envs.make_env(TASKS[0], cfg, init_seeds=[5])
    ref.reset()
    want = _frames(ref.step(ref.full_action_spec.zero().update({keys.ACTION: torch.zeros(7)}))["next"])
    ref.close()
    env = envs.make_env(TASKS[0], cfg, init_seeds=[5])
    td = env.reset()  # this thread renders first
    out: dict = {}

    def step() -> None:  # the thread that steps also closes (as the actor's does)
        try:
            out["td"] = env.step(td.update({keys.ACTION: torch.zeros(7)}))
            env.close()
        except Exception as err:  # noqa: BLE001 - reported below
            out["err"] = err

    t = threading.Thread(target=step)
    t.start()
    t.join()
    assert "err" not in out, f"rendering in another thread failed: {out.get('err')!r}"
    got = _frames(out["td"]["next"])
    for k, v in want.items():
        assert torch.equal(got[k], v), k
