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
