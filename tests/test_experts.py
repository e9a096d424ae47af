"""One expert episode per target suite (physics only) succeeds; experts never teleport objects."""

from __future__ import annotations

import math

import pytest

from di2_trl import envs, keys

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


# initial states the expert used to fail on: a can left precessing on its rim (no rolling friction),
# and a grasp axis that drove the hand into a basket wall, the cabinet or its open drawer
HARD = [("goal/push_can_to_mark", 1000026012), ("base/small_red_cube_in_basket", 1000047019),
        ("base/orange_cube_in_brown_drawer", 1000051005), ("base/open_brown_drawer_put_green_cube_in", 1000058008),
        ("object/white_can_in_basket", 1000014001)]


@pytest.mark.parametrize(("name", "seed"), HARD)
def test_expert_solves_hard_layouts(name, seed):
    env = envs.make_env(name, envs.EnvConfig(render=False), init_seeds=[seed], expert=True)
    env.reset()
    ok, steps, diverged = env.expert_episode()
    assert ok and not diverged, f"{name}: expert failed on {seed} after {steps} steps"


def test_grasp_axis_turns_away_from_an_obstacle():
    from di2_trl.envs.experts import _grasp_yaw

    env = envs.make_env("base/small_red_cube_in_basket", envs.EnvConfig(render=False), init_seeds=[1000047019],
                        expert=True)
    env.reset()
    s = env.state
    face = _wrap_quarter(s.yaw("small_red_cube"))
    turned = _grasp_yaw(s, "small_red_cube", face, (math.pi / 2,))
    # the cube sits beside the basket wall: the default axis is blocked, the other is clear
    assert abs(abs(turned - face) - math.pi / 2) < 1e-6, (face, turned)


def _wrap_quarter(a: float) -> float:
    return (a + math.pi / 4) % (math.pi / 2) - math.pi / 4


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


# (task, share of the motion on contact steps, motion before the first one in m: the fingers coming down
# behind the can graze it)
@pytest.mark.parametrize(("name", "share", "early"), [("goal/push_can_to_mark", 0.75, 0.015),
                                                       ("goal/open_drawer", 0.95, 0.002)])
def test_contact_flag_marks_the_steps_that_move_the_object(name, share, early):
    """``expert_contact`` is set on the steps that push the can or pull the drawer: most of the object's
    motion happens on them, little of it before the first."""
    import numpy as np

    t = envs.get_task(name)
    env = envs.make_env(name, envs.EnvConfig(render=False), init_seeds=[t.eval_seeds[0]], expert=True)
    td = env.reset()
    s = env.state

    def where():
        return np.array([*(s.pos(n)[:2] for n in s.objects),
                         *([s.drawer(n), 0.0] for n, o in s.objects.items() if o.kind == "cabinet")])

    flags, moved, before = [], [], where()
    while not td[keys.DONE].item():
        flags.append(bool(td[keys.EXPERT_CONTACT].item()))
        td["action"] = td["expert_action"]
        td = env.step(td)["next"]
        now = where()
        moved.append(float(np.linalg.norm(now - before, axis=1).max()))
        before = now
    flags, moved = np.array(flags), np.array(moved)
    assert td[keys.SUCCESS].item() and not flags[0] and flags.sum() >= 5
    assert moved[flags].sum() >= share * moved.sum()
    assert moved[: int(np.argmax(flags))].sum() < early
