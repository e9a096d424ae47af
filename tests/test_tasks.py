"""Task registry: suites, names, seeds, samplers, errors."""

from __future__ import annotations

import itertools

import mujoco
import numpy as np
import pytest

from di2_trl import envs
from di2_trl.envs.tasks.spec import EVAL_SEED_BASE, N_EVAL_SEEDS

TARGETS = ("spatial", "object", "goal", "long")


def test_suites_and_counts():
    assert envs.list_suites() == ["spatial", "object", "goal", "long", "base"]
    for s in TARGETS:
        assert len(envs.list_tasks(s)) == 10
    assert len(envs.list_tasks("base")) >= 20
    names = envs.list_tasks()
    assert len(names) == len(set(names))
    assert all(n.startswith(f"{envs.get_task(n).suite}/") for n in names)


def test_base_never_repeats_a_target_task():
    target = [envs.get_task(n) for s in TARGETS for n in envs.list_tasks(s)]
    t_instr = {t.instruction for t in target}
    t_names = {t.name.split("/", 1)[1] for t in target}
    for n in envs.list_tasks("base"):
        t = envs.get_task(n)
        assert t.instruction not in t_instr, n
        assert n.split("/", 1)[1] not in t_names, n


def test_instructions_unique_within_suites():
    for s in envs.list_suites():
        instr = [envs.get_task(n).instruction for n in envs.list_tasks(s)]
        assert len(instr) == len(set(instr)), s


def test_eval_seeds_fixed_disjoint_and_not_demo_seeds():
    all_seeds = []
    for n in envs.list_tasks():
        t = envs.get_task(n)
        assert len(t.eval_seeds) == N_EVAL_SEEDS
        assert min(t.eval_seeds) >= EVAL_SEED_BASE
        all_seeds += t.eval_seeds
    assert len(all_seeds) == len(set(all_seeds))
    env = envs.make_env("goal/open_drawer", envs.EnvConfig(render=False), seed=3)
    demo = [int(env.reset()["init_seed"]) for _ in range(5)]
    assert all(0 <= s < EVAL_SEED_BASE for s in demo)


@pytest.mark.parametrize("bad", ["nope/task", "goal/not_a_task", "goal", ""])
def test_unknown_names_list_valid_ones(bad):
    with pytest.raises(ValueError) as err:
        envs.get_task(bad)
    msg = str(err.value)
    assert "valid" in msg
    assert ("goal/open_drawer" in msg) if bad.startswith("goal/") else ("spatial" in msg)


def test_unknown_suite_lists_suites():
    with pytest.raises(ValueError, match="spatial, object, goal, long, base"):
        envs.list_tasks("bogus")


def _object_bodies(env):
    m = env.model
    return {mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, o.body) for o in env.world.objects.values()}


def test_initial_states_collision_free_for_every_task():
    """Three evaluation initial states per task: no two objects touch after settling."""
    for n in envs.list_tasks():
        t = envs.get_task(n)
        env = envs.make_env(n, envs.EnvConfig(render=False), init_seeds=t.eval_seeds[:3])
        bodies = _object_bodies(env)
        m = env.model
        drawer_ids = {b for b in range(m.nbody) if m.body_parentid[b] in bodies and b not in bodies}
        for _ in range(3):
            env.reset()
            d = env.data
            for i in range(d.ncon):
                c = d.contact[i]
                b1, b2 = (m.body_rootid[m.geom_bodyid[g]] for g in (c.geom1, c.geom2))
                r1, r2 = m.geom_bodyid[c.geom1], m.geom_bodyid[c.geom2]
                if b1 != b2 and {b1, b2} <= bodies | drawer_ids:
                    pytest.fail(f"{n}: objects in contact at reset ({r1}, {r2})")
            assert not env.scene.data.warning[mujoco.mjtWarning.mjWARN_BADQACC].number
            assert not envs.tasks.spec.task_success(env.scene, t), f"{n} starts solved"


def test_same_init_seed_same_layout():
    t = envs.get_task("object/red_can_in_basket")
    poses = []
    for _ in range(2):
        env = envs.make_env(t.name, envs.EnvConfig(render=False), init_seeds=[t.eval_seeds[7]])
        env.reset()
        poses.append(np.concatenate([env.scene.pos(n) for n in t.object_names()]))
    np.testing.assert_array_equal(poses[0], poses[1])


def test_object_sets_are_not_all_identical():
    sets = {tuple(sorted(envs.get_task(n).object_names())) for n in envs.list_tasks("base")}
    assert len(sets) > 10
    assert list(itertools.islice(sets, 1))


def test_layout_placement_jitters_one_nominal_layout_per_task():
    from di2_trl.envs.tasks.spec import nominal_layout

    t = envs.get_task("spatial/bowl_behind_plate")
    nominal, _ = nominal_layout(t)
    cfg = envs.EnvConfig(render=False)
    assert cfg.placement == "layout"
    env = envs.make_env(t.name, cfg, init_seeds=list(t.eval_seeds[:6]))
    plates = []
    for _ in range(6):
        env.reset()
        for name, (x, y, _) in nominal.items():  # settling moves objects by millimetres at most
            p = env.scene.pos(name)
            assert abs(p[0] - x) <= cfg.layout_jitter + 0.01 and abs(p[1] - y) <= cfg.layout_jitter + 0.01, name
        plates.append(env.scene.pos("white_plate")[:2].copy())
    assert np.ptp(np.array(plates), 0).max() > 0.01  # jittered, not frozen
    # goal: one layout for ten goals; spatial: a layout per task
    assert nominal_layout(envs.get_task("goal/open_drawer"))[0] == nominal_layout(envs.get_task("goal/can_on_plate"))[0]
    assert nominal_layout(envs.get_task("spatial/bowl_left_of_plate"))[0] != nominal
    # the whole-table scatter is still there
    env = envs.make_env(t.name, envs.EnvConfig(render=False, placement="scatter"), init_seeds=list(t.eval_seeds[:6]))
    far = 0
    for _ in range(6):
        env.reset()
        far += float(np.abs(env.scene.pos("white_plate")[:2] - np.array(nominal["white_plate"][:2])).max()) > 0.05
    assert far >= 3
    with pytest.raises(ValueError, match="placement"):
        envs.EnvConfig(placement="grid")
