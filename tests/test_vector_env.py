"""VectorEnv: K envs in one process as one env of batch [K], alone and as ParallelEnv workers."""

from __future__ import annotations

import functools

import pytest
import torch
from torchrl.envs.utils import check_env_specs

from di2_trl import envs, keys
from di2_trl.envs import VectorEnv, make_vector_env

TASK = "goal/red_cube_on_plate"


def _env(max_steps: int, seeds: list[int], strings: bool = False):
    return envs.make_env(TASK, envs.EnvConfig(height=16, width=16, max_steps=max_steps), init_seeds=seeds,
                         expert=True, strings=strings)


def _rollout(env, steps: int) -> torch.Tensor:
    """Expert rollout with automatic resets; per step: init seed, proprio and a front-image checksum."""
    td = env.reset()
    rows = []
    for _ in range(steps):
        td["action"] = td["expert_action"]
        out, td = env.step_and_maybe_reset(td)
        nxt = out["next"]
        rows.append(torch.cat([out[keys.INIT_SEED].double().unsqueeze(-1), nxt[keys.PROPRIO].double(),
                               nxt[keys.rgb("front")].double().sum((-1, -2, -3)).unsqueeze(-1),
                               nxt[keys.DONE].double()], -1))
    env.close()
    return torch.stack(rows)


def test_specs_strings_and_batch():
    cfg = envs.EnvConfig(height=16, width=16)
    env = make_vector_env(TASK, cfg, 3, seed=0, expert=True)
    check_env_specs(env, seed=0)
    td = env.reset()
    assert env.batch_size == (3,) and td[keys.rgb("front")].shape == (3, 3, 16, 16)
    assert td[keys.INSTRUCTION].tolist() == [envs.get_task(TASK).instruction] * 3
    quiet = make_vector_env(TASK, cfg, 2, seed=0, expert=True, strings=False)
    check_env_specs(quiet, seed=0)
    assert keys.INSTRUCTION not in quiet.reset().keys()
    # seeded sub-envs draw different initial states; the same seed draws the same ones again
    a, b = (make_vector_env(TASK, cfg, 3, seed=0).reset()[keys.INIT_SEED] for _ in range(2))
    assert len(set(a.tolist())) == 3 and torch.equal(a, b)


def test_equals_separate_envs_with_staggered_resets():
    """Sub-envs whose episodes end at different steps: each partial reset touches only its own
    sub-env, and every step equals that env's step on its own."""
    specs = [(3, [11, 12, 13, 14, 15]), (5, [21, 22, 23])]
    vec = _rollout(VectorEnv([functools.partial(_env, m, s) for m, s in specs]), 12)
    alone = torch.stack([_rollout(_env(m, s), 12) for m, s in specs], 1)
    assert torch.equal(vec, alone)
    assert vec[:, 0, -1].sum() == 4 and vec[:, 1, -1].sum() == 2  # 3- and 5-step episodes ended


def test_parallel_env_of_vector_envs_equals_in_process():
    pair_fns = [functools.partial(VectorEnv, [functools.partial(_env, 3, [1, 2, 3, 4, 5]),
                                              functools.partial(_env, 4, [6, 7, 8, 9])]),
                functools.partial(VectorEnv, [functools.partial(_env, 5, [31, 32, 33]),
                                              functools.partial(_env, 3, [41, 42, 43, 44, 45])])]
    par = _rollout(envs.SleepyParallelEnv(2, pair_fns, mp_start_method="spawn"), 10)
    local = torch.stack([_rollout(fn(), 10) for fn in pair_fns])
    assert par.shape[1:3] == (2, 2) and torch.equal(par, local.transpose(0, 1))


def test_bad_input():
    with pytest.raises(ValueError, match="at least one"):
        VectorEnv([])
    small = functools.partial(envs.make_env, TASK, envs.EnvConfig(height=16, width=16))
    big = functools.partial(envs.make_env, TASK, envs.EnvConfig(height=24, width=24))
    with pytest.raises(ValueError, match=r"sub-env 1: full_observation_spec differs .*rgb"):
        VectorEnv([small, big])
    with pytest.raises(ValueError, match="num_envs"):
        make_vector_env(TASK, None, 0)
    with pytest.raises(ValueError, match="one queue per env"):
        make_vector_env(TASK, None, 2, init_seeds=[[1]])
    env = make_vector_env(TASK, envs.EnvConfig(height=16, width=16), 2, seed=0)
    td = env.reset()
    td["action"] = torch.full((2, 7), float("nan"))
    with pytest.raises(ValueError, match="NaN"):
        env.step(td)


def test_parallel_partial_reset_with_strings():
    """A partial reset through ParallelEnv merges the reset envs' strings with the cached ones of the
    others; the VectorEnv's step and reset outputs must therefore stack alike (same device)."""
    from torchrl.envs.utils import step_mdp

    fns = [functools.partial(VectorEnv, [functools.partial(_env, 3, list(range(10)), True),
                                         functools.partial(_env, 5, list(range(10, 20)), True)])
           for _ in range(2)]
    env = envs.SleepyParallelEnv(2, fns, mp_start_method="spawn")
    try:
        td = env.reset()
        for _ in range(3):
            td["action"] = td["expert_action"]
            td = step_mdp(env.step(td))
        td["_reset"] = torch.tensor([[True, False], [False, False]]).unsqueeze(-1)
        out = env.reset(td)
        assert out[keys.INSTRUCTION].tolist() == [[envs.get_task(TASK).instruction] * 2] * 2
        assert out[keys.INIT_SEED].tolist() == [[1, 10], [0, 10]]
    finally:
        env.close()


def test_a_collector_over_staggered_episodes_with_strings():
    """TorchRL's collector clears its carrier's device in place after each step, and the carrier holds the string
    leaves of the VectorEnv's cached reset outputs: the next partial reset must still stack (the study's first
    evaluation at 50 states per task died on "devices differ" before the fix)."""
    from torchrl.collectors import Collector

    env = VectorEnv([functools.partial(_env, 3, list(range(10)), True),
                     functools.partial(_env, 5, list(range(10, 20)), True)])
    collector = Collector(env, None, frames_per_batch=2 * 12, total_frames=2 * 12)
    try:
        batch = next(iter(collector))
    finally:
        collector.shutdown()
    done = batch["next", keys.DONE].squeeze(-1)
    assert done[0].sum() == 4 and done[1].sum() == 2  # the 3- and 5-step episodes ended apart
    assert batch[keys.INIT_SEED][0, :7].tolist() == [0, 0, 0, 1, 1, 1, 2]  # each reset took the next state
    assert batch[keys.INSTRUCTION][1][0] == envs.get_task(TASK).instruction
