"""The shared rollout driver (``di2_trl.evaluation.driver.run_episodes``): every item once, tagged with its index,
whatever the split over envs; and collection's per-episode expert noise."""

from __future__ import annotations

import functools

import pytest
import torch
from tensordict import TensorDict

from di2_trl import keys
from di2_trl.data.collect import EpisodeNoiseExpert, _noise_gen
from di2_trl.envs.queue import QUEUE_ITEM, EpisodeQueueEnv
from di2_trl.evaluation.driver import run_episodes

ENV = {"height": 16, "width": 16, "max_steps": 3}


def _task_env(task, init_seeds):
    from di2_trl import envs
    return envs.make_env(task, envs.EnvConfig(**ENV), init_seeds=list(init_seeds), expert=True, strings=False)


def _slot(slot):
    return _task_env


def _run(items, **kw):
    got = {}
    for i, traj in run_episodes(items, _slot, EpisodeNoiseExpert(), strings=False,
                                transform=_init_tracker, **kw):
        assert i not in got, "an item was yielded twice"
        got[i] = traj
    return got


def _init_tracker():
    from torchrl.envs import InitTracker

    return InitTracker()


def test_every_item_once_with_its_index_and_the_same_trajectory_in_one_or_several_envs():
    from di2_trl import envs
    seeds = envs.get_task("goal/open_drawer").eval_seeds
    # a seed twice (two items, told apart by index, not by (task, seed)) and a task switch in a queue
    items = [("goal/open_drawer", seeds[0]), ("goal/close_drawer", seeds[0]), ("goal/open_drawer", seeds[1]),
             ("goal/open_drawer", seeds[0])]
    one = _run(items)
    assert sorted(one) == [0, 1, 2, 3]
    for i, traj in one.items():
        assert traj.shape == (3,) and bool(traj.get(QUEUE_ITEM).eq(i).all())
        assert int(traj.get(keys.INIT_SEED)[0]) == items[i][1]
    vec = _run(items, envs_per_worker=3)  # 1 worker x 3 envs, in process
    for i in one:
        for k in (keys.ACTION, keys.PROPRIO, keys.rgb("front"), ("next", keys.depth("wrist"))):
            assert torch.equal(one[i].get(k), vec[i].get(k)), (i, k)


def test_queue_env_ids_must_match_the_queue():
    with pytest.raises(ValueError, match="2 ids for 1 queue entries"):
        EpisodeQueueEnv([("goal/open_drawer", 1)], functools.partial(_task_env), ids=[0, 1])


def test_free_only_noise_spares_the_contact_steps():
    base = torch.zeros(4, 7)
    base[:, 6] = 1.0
    contact = torch.tensor([[False], [True], [False], [True]])
    td = TensorDict({keys.EXPERT_ACTION: base, keys.INIT_SEED: torch.tensor([3, 3, 4, 4]),
                     keys.IS_INIT: torch.ones(4, 1, dtype=torch.bool), keys.EXPERT_CONTACT: contact}, [4])
    everywhere = EpisodeNoiseExpert(0.1)(td.clone()).get(keys.ACTION)
    free = EpisodeNoiseExpert(0.1, free_only=True)(td.clone()).get(keys.ACTION)
    assert torch.equal(free[1], base[1]) and torch.equal(free[3], base[3])  # in contact: the expert's action
    assert torch.equal(free[[0, 2]], everywhere[[0, 2]]) and not torch.equal(free[0], base[0])


def test_queue_env_step_after_close_is_an_error():
    env = EpisodeQueueEnv([("goal/open_drawer", 1)], functools.partial(_task_env))
    env.close()
    with pytest.raises(RuntimeError, match="EpisodeQueueEnv: step\\(\\) after close\\(\\)"):
        env._step(TensorDict({keys.ACTION: torch.zeros(7)}, []))


def test_expert_noise_is_drawn_per_episode_from_its_seed():
    noisy = EpisodeNoiseExpert(0.1)
    base = torch.zeros(2, 7)
    base[:, 6] = 1.0

    def step(seeds, init):
        td = TensorDict({keys.EXPERT_ACTION: base.clone(), keys.INIT_SEED: torch.tensor(seeds),
                         keys.IS_INIT: torch.tensor(init).view(2, 1)}, [2])
        return noisy(td).get(keys.ACTION)

    first = step([5, 6], [True, True])
    second = step([5, 6], [False, True])  # env 1 starts a new episode of the same seed: same noise again
    g = _noise_gen(5)
    want0 = [torch.randn(6, generator=g) * 0.1 for _ in range(2)]
    torch.testing.assert_close(first[0, :6], want0[0].clamp(-1, 1), rtol=0, atol=0)
    torch.testing.assert_close(second[0, :6], want0[1].clamp(-1, 1), rtol=0, atol=0)
    assert torch.equal(first[1], second[1]) and torch.equal(first[:, 6], base[:, 6])  # the gripper is never noisy
    assert torch.equal(EpisodeNoiseExpert(0.0)(TensorDict({keys.EXPERT_ACTION: base.clone()}, [2])).get(keys.ACTION),
                       base)
    with pytest.raises(ValueError, match="noise_std"):
        EpisodeNoiseExpert(-1.0)
