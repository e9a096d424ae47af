"""make_eval_env: a checkpoint's evaluation env for stock TorchRL (the docs' example runs as written),
check_env_specs on the project's envs, the default image size, and `di2 eval` of `shipped` / a run directory."""

from __future__ import annotations

import json
import re
from pathlib import Path

import pytest
from torchrl.envs.utils import check_env_specs

from di2_trl import envs, keys
from di2_trl.checkpoint import HEADER, save_checkpoint
from di2_trl.evaluation import load_for_eval, make_eval_env
from di2_trl.modules.config import tiny_config
from di2_trl.policies import build_policy
from di2_trl.recipes.weights import SHIPPED_DIR

ROOT = Path(__file__).resolve().parents[1]
TASK = "goal/open_drawer"
ENV = {"height": 32, "width": 32}  # the tiny checkpoints' training env config (tiny_config's ViT is 32 px)


@pytest.fixture(scope="module")
def shipped():
    return load_for_eval("shipped", "rgb")


@pytest.fixture(scope="module")
def tiny_di2(tmp_path_factory):
    """A run directory as the recipes write it: its final checkpoint in <run>/model."""
    run = tmp_path_factory.mktemp("run")
    save_checkpoint(run / "model", build_policy("di2", tiny_config()), extra={"env": ENV})
    return run


def _docs_example() -> str:
    text = (ROOT / "docs" / "EVALUATION.md").read_text()
    m = re.search(r"<!-- make_eval_env example \(run by tests/test_eval_env.py\) -->\n```python\n(.*?)```", text, re.S)
    assert m, "docs/EVALUATION.md lost its make_eval_env example"
    return m.group(1)


def test_the_docs_example_runs_as_written():
    code = _docs_example()
    assert len(code.strip().splitlines()) <= 16
    ns: dict = {}
    exec(compile(code, "docs/EVALUATION.md", "exec"), ns)
    seeds = envs.get_task(TASK).eval_seeds
    episode, batches = ns["episode"], ns["batches"]
    # check_env_specs took the first initial state; the rollout ran the second, the stock deploy chain acting
    assert int(episode[keys.INIT_SEED][0]) == seeds[1] and 1 <= episode.shape[0] <= 10
    assert episode[keys.ACTION].abs().sum() > 0 and bool(episode[keys.IS_INIT][0])
    assert [b.shape[0] for b in batches] == [5, 5]
    assert set(int(s) for b in batches for s in b[keys.INIT_SEED]) <= set(seeds[:5])


def test_the_env_carries_what_the_checkpoint_needs(shipped):
    env = make_eval_env(shipped, TASK, max_steps=7)
    obs = env.observation_spec
    assert not any(k[0] == keys.DEPTH for k in obs.keys(True, True) if isinstance(k, tuple))  # RGB only
    assert keys.IS_INIT in obs.keys() and keys.HISTORY_FEATURES in obs.keys(True, True)
    base = env.base_env
    while hasattr(base, "base_env"):
        base = base.base_env
    # the env config of the checkpoint header, on a task it was not trained on (it was trained on `base`)
    assert TASK not in shipped.header["extra"]["tasks"]
    want = {**shipped.header["extra"]["env"], "max_steps": 7}
    assert base.config.to_dict() == envs.EnvConfig.from_dict(want).to_dict()
    assert base.config.height == 64 and base.max_steps == 7


def test_initial_states_cycle_instead_of_running_out(shipped):
    env = make_eval_env(shipped, TASK, trials=2)
    seeds = envs.get_task(TASK).eval_seeds
    assert [int(env.reset()[keys.INIT_SEED]) for _ in range(5)] == [seeds[0], seeds[1]] * 2 + [seeds[0]]


def test_another_image_size_is_refused(shipped):
    with pytest.raises(ValueError, match=r"takes 64x64 frames .*; 128x128 is refused"):
        make_eval_env(shipped, TASK, height=128, width=128)
    with pytest.raises(ValueError, match=r"64x48 is refused"):
        make_eval_env(shipped, TASK, width=48)
    make_eval_env(shipped, TASK, height=64, width=64)  # its own size is fine


def test_bad_arguments_are_refused(shipped):
    with pytest.raises(ValueError, match="unknown task"):
        make_eval_env(shipped, "goal/nope")
    with pytest.raises(ValueError, match="trials must be in"):
        make_eval_env(shipped, TASK, trials=0)
    with pytest.raises(ValueError, match="needs modality 'rgbd'"):
        make_eval_env(shipped, TASK, depth_noise=1.0)


def test_make_env_defaults_to_the_shipped_policy_size():
    size = json.loads((SHIPPED_DIR / HEADER).read_text())["extra"]["env"]
    assert (envs.EnvConfig().height, envs.EnvConfig().width) == (size["height"], size["width"]) == (64, 64)


def _project_envs(tiny_di2):
    from di2_trl.envs.queue import EpisodeQueueEnv
    from di2_trl.evaluation.rollout import TaskQueueEnv, make_task_env

    small = envs.EnvConfig(height=16, width=16, max_steps=4)
    seeds = envs.get_task(TASK).eval_seeds
    other = "goal/close_drawer"
    queue = [(TASK, seeds[0]), (other, envs.get_task(other).eval_seeds[0])]

    def task_env(task, init):
        return envs.make_env(task, small, init_seeds=init)

    return {
        "make_env": lambda: envs.make_env(TASK, small, seed=0),
        "make_env repeat_init_seeds": lambda: envs.make_env(TASK, small, init_seeds=seeds[:1], repeat_init_seeds=True),
        "task env rgb": lambda: make_task_env(TASK, small.to_dict(), seeds[:1], "rgb", 0.0, 0, repeat_init_seeds=True),
        "task env rgbd noisy": lambda: make_task_env(TASK, small.to_dict(), seeds[:1], "rgbd", 1.0, 0,
                                                     repeat_init_seeds=True),
        "EpisodeQueueEnv": lambda: EpisodeQueueEnv(queue, task_env),
        "TaskQueueEnv": lambda: TaskQueueEnv(queue[:1], small.to_dict(), "rgb"),
        "VectorEnv": lambda: envs.VectorEnv([lambda: EpisodeQueueEnv(queue[:1], task_env),
                                             lambda: EpisodeQueueEnv(queue[1:], task_env)]),
        "eval env rgb (run dir)": lambda: make_eval_env(tiny_di2, TASK, trials=1, max_steps=4),
        "eval env rgbd noisy": lambda: make_eval_env(tiny_di2, TASK, modality="rgbd", trials=1, max_steps=4,
                                                     depth_noise=1.0),
    }


def test_check_env_specs_passes_on_every_project_env(tiny_di2):
    # "both": two rollouts, two resets each time: a one-state queue must not run out
    for name, make in _project_envs(tiny_di2).items():
        env = make()
        try:
            check_env_specs(env, break_when_any_done="both")
            check_env_specs(env)
        except Exception as err:  # name the env that failed
            raise AssertionError(f"{name}: {err}") from err
        finally:
            env.close()


def test_a_finite_init_seed_queue_still_runs_out_without_repeat():
    seeds = envs.get_task(TASK).eval_seeds
    env = envs.make_env(TASK, envs.EnvConfig(height=16, width=16, render=False), init_seeds=seeds[:1])
    env.reset()
    with pytest.raises(ValueError, match="exhausted"):
        env.reset()
    with pytest.raises(ValueError, match="repeat_init_seeds needs a non-empty list"):
        envs.make_env(TASK, init_seeds=[], repeat_init_seeds=True)


def test_eval_takes_shipped_and_a_run_directory(tiny_di2, tmp_path, capsys):
    from di2_trl.cli import main
    from di2_trl.evaluation.results import EvalResults
    from di2_trl.evaluation.runner import EvalConfig, evaluate

    args = ["--suite", "goal", "--task", "open_drawer", "--trials", "1", "--max-steps", "2", "--no-progress"]
    assert main(["eval", "shipped", *args, "--out", str(tmp_path / "shipped")]) == 0
    res = EvalResults.load(tmp_path / "shipped")
    assert Path(res.checkpoint) == SHIPPED_DIR and res.variant == "rgb" and len(res.episodes) == 1
    from di2_trl.evaluation.report import PRETRAINED, label_of

    assert res.meta["stage"] == "pretrain" and label_of(res) == PRETRAINED  # not "RGB-RF" in reports
    res = evaluate(tiny_di2, [TASK], tmp_path / "run", EvalConfig(trials=1, max_steps=2, progress=False))
    assert Path(res.checkpoint) == tiny_di2 / "model" and res.variant == "di2"
    assert main(["eval", str(tmp_path / "nothing"), *args, "--out", str(tmp_path / "x")]) == 2
    assert f"no checkpoint at {tmp_path / 'nothing'}" in capsys.readouterr().err
