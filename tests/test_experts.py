"""One expert episode per target suite (physics only) succeeds; experts never teleport objects."""

from __future__ import annotations

import pytest

import envs
from di2_trl import keys

CASES = ["spatial/bowl_left_of_plate", "object/green_cube_in_basket", "goal/push_can_to_mark",
         "long/open_drawer_and_put_red_cube_in"]


@pytest.mark.parametrize("name", CASES)
def test_expert_solves(name):
    t = envs.get_task(name)
    env = envs.make_env(name, envs.EnvConfig(render=False), init_seeds=[t.eval_seeds[0]], expert=True)
    td = env.reset()
    for _ in range(env.max_steps):
        td["action"] = td["expert_action"]
        td = env.step(td)["next"]
        if td[keys.DONE].item():
            break
    assert td[keys.SUCCESS].item(), f"{name}: expert failed on {t.eval_seeds[0]}"
    assert not td[keys.DIVERGED].item()


def test_fast_expert_path_equals_step_path():
    """`expert_episode` (used for the success table) follows exactly the trajectory of env.step."""
    t = envs.get_task("goal/stack_red_on_blue")
    a = envs.make_env(t.name, envs.EnvConfig(render=False), init_seeds=[t.eval_seeds[3]], expert=True)
    a.reset()
    ok_fast, steps_fast, _ = a.expert_episode()
    b = envs.make_env(t.name, envs.EnvConfig(render=False), init_seeds=[t.eval_seeds[3]], expert=True)
    td = b.reset()
    steps = 0
    while True:
        td["action"] = td["expert_action"]
        td = b.step(td)["next"]
        steps += 1
        if td[keys.DONE].item():
            break
    assert (ok_fast, steps_fast) == (bool(td[keys.SUCCESS].item()), steps)
    assert (a.data.qpos == b.data.qpos).all()
