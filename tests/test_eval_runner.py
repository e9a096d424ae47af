"""Collector-based evaluation on real envs with small, randomly initialised (but real) policies."""

from __future__ import annotations

import contextlib
import json
import signal

import pytest
import torch

from di2_trl import keys
from di2_trl.checkpoint import HEADER, save_checkpoint
from di2_trl.envs.queue import split_queue, split_slots
from di2_trl.evaluation.loading import is_depth_key
from di2_trl.evaluation.results import EvalRecordError, EvalResults
from di2_trl.evaluation.rollout import TaskQueueEnv, make_task_env, traj_task
from di2_trl.evaluation.runner import EvalConfig, evaluate
from di2_trl.modules.config import tiny_config
from di2_trl.policies import build_policy

TASK = "spatial/bowl_behind_plate"
ENV = {"height": 32, "width": 32}


def _ckpt(root, variant, env=ENV):
    torch.manual_seed(0)
    return save_checkpoint(root / f"ckpt_{variant}", build_policy(variant, tiny_config()), extra={"env": env})


@pytest.fixture(scope="module")
def ckpts(tmp_path_factory):
    root = tmp_path_factory.mktemp("ckpt")
    return {v: _ckpt(root, v) for v in ("di2", "di2_gt", "rgb")}


@pytest.fixture(scope="module")
def serial_run(ckpts, tmp_path_factory):
    out = tmp_path_factory.mktemp("eval") / "run"
    cfg = EvalConfig(trials=2, max_steps=4, video=1, progress=False)
    return out, evaluate(ckpts["di2"], [TASK, "goal/open_drawer"], out, cfg)


def test_eval_writes_episodes_results_and_video(serial_run):
    out, res = serial_run
    assert [(e.task, e.init_index) for e in res.episodes] == [(TASK, 0), (TASK, 1), ("goal/open_drawer", 0),
                                                               ("goal/open_drawer", 1)]
    assert all(e.steps == 4 and not e.success for e in res.episodes)
    back = EvalResults.load(out)
    assert back.episodes == res.episodes and back.variant == "di2" and back.modality == "rgb"
    data = json.loads((out / "results.json").read_text())
    assert data["tasks"][TASK]["trials"] == 2 and len(data["suites"]["spatial"]["ci95"]) == 2
    md = (out / "results.md").read_text()
    assert "| spatial/bowl_behind_plate | 0/2 | 0.0 | [0.0, 65.8] |" in md
    videos = sorted((out / "videos").glob("*.mp4"))
    assert [v.name for v in videos] == ["spatial__bowl_behind_plate__00_fail.mp4"]
    assert videos[0].stat().st_size > 1000


def test_rgb_modality_hides_depth_from_the_policy(ckpts):
    env = make_task_env(TASK, ENV, [1_000_000_000], "rgb", 0.0, 0)
    try:
        td = env.reset()
        assert not any(is_depth_key(k) for k in td.keys(True, True))
        assert keys.rgb("front") in td.keys(True, True)
    finally:
        env.close()


def test_eval_resumes_and_extends(serial_run, ckpts):
    out, res = serial_run
    before = {p.name: p.stat().st_mtime_ns for p in (out / "episodes").glob("*.json")}
    res3 = evaluate(ckpts["di2"], [TASK], out, EvalConfig(trials=3, max_steps=4, progress=False))
    after = {p.name: p.stat().st_mtime_ns for p in (out / "episodes").glob("*.json")}
    assert all(after[n] == t for n, t in before.items())  # finished episodes are not rerun
    assert set(after) - set(before) == {"spatial__bowl_behind_plate__02.json"}
    assert [e.init_index for e in res3.episodes] == [0, 1, 2] and res3.episodes[:2] == res.episodes[:2]


def test_eval_refuses_another_evaluation_in_the_same_dir(serial_run, ckpts):
    out, _ = serial_run
    with pytest.raises(FileExistsError, match="max_steps"):
        evaluate(ckpts["di2"], [TASK], out, EvalConfig(trials=1, max_steps=5, progress=False))
    with pytest.raises(FileExistsError, match="variant"):
        evaluate(ckpts["rgb"], [TASK], out, EvalConfig(trials=1, max_steps=4, progress=False))


def test_modality_mismatches_are_refused_before_writing(ckpts, tmp_path):
    with pytest.raises(ValueError, match="needs depth.*--modality rgbd"):
        evaluate(ckpts["di2_gt"], [TASK], tmp_path / "a", EvalConfig(trials=1, max_steps=2, progress=False))
    with pytest.raises(ValueError, match="no RGB-D deployment chain"):
        evaluate(ckpts["rgb"], [TASK], tmp_path / "b", EvalConfig(modality="rgbd", trials=1, progress=False))
    with pytest.raises(ValueError, match="unknown task"):
        evaluate(ckpts["di2"], ["spatial/nope"], tmp_path / "c", EvalConfig(trials=1, progress=False))
    assert not any(tmp_path.iterdir())


def test_checkpoint_of_another_version_is_refused(ckpts, tmp_path):
    import shutil

    bad = tmp_path / "old"
    shutil.copytree(ckpts["di2"], bad)
    header = json.loads((bad / HEADER).read_text())
    header["format_version"] = 99
    (bad / HEADER).write_text(json.dumps(header))
    with pytest.raises(ValueError, match="format_version 99"):
        evaluate(bad, [TASK], tmp_path / "out", EvalConfig(trials=1, progress=False))
    assert not (tmp_path / "out").exists()


def test_rgbd_with_depth_noise(ckpts, tmp_path):
    res = evaluate(ckpts["di2_gt"], [TASK], tmp_path / "r",
                   EvalConfig(modality="rgbd", depth_noise=1.0, trials=1, max_steps=3, progress=False))
    assert res.modality == "rgbd" and res.depth_noise == 1.0 and len(res.episodes) == 1


def test_parallel_env_workers_give_the_same_episodes(serial_run, ckpts, tmp_path):
    _, res = serial_run
    res2 = evaluate(ckpts["di2"], [TASK, "goal/open_drawer"], tmp_path / "w2",
                    EvalConfig(trials=2, max_steps=4, workers=2, backend="parallel_env", progress=False))
    assert res2.episodes == res.episodes


def test_vector_env_workers_give_the_same_episodes(serial_run, ckpts, tmp_path):
    """2 workers x 2 envs: the policy runs on a [2, 2] batch, each env on its own queue (a tiny policy
    over 4 steps, so batched rounding has no room to change an episode)."""
    _, res = serial_run
    res4 = evaluate(ckpts["di2"], [TASK, "goal/open_drawer"], tmp_path / "w2x2",
                    EvalConfig(trials=2, max_steps=4, workers=2, envs_per_worker=2, progress=False))
    assert res4.episodes == res.episodes


def test_parallel_env_workers_switch_tasks(ckpts, tmp_path):
    # 3 tasks over 2 workers: one worker switches task envs mid-queue
    tasks = [TASK, "goal/open_drawer", "object/red_can_in_basket"]
    serial = evaluate(ckpts["di2"], tasks, tmp_path / "w1", EvalConfig(trials=1, max_steps=3, progress=False))
    res = evaluate(ckpts["di2"], tasks, tmp_path / "w2",
                   EvalConfig(trials=1, max_steps=3, workers=2, backend="parallel_env", progress=False))
    assert [e.task for e in res.episodes] == [e.task for e in serial.episodes] and res.episodes == serial.episodes


@contextlib.contextmanager
def _deadline(seconds: float):
    """Fail with TimeoutError instead of hanging (SIGALRM: the main thread, Linux)."""
    def _raise(*_):
        raise TimeoutError(f"did not finish within {seconds} s")
    old = signal.signal(signal.SIGALRM, _raise)
    signal.setitimer(signal.ITIMER_REAL, seconds)
    try:
        yield
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, old)


def test_process_backend_workers_switch_tasks(ckpts, tmp_path):
    """3 tasks over 2 process-backend workers: worker 0 switches task envs after its first episode. Its
    later episodes used to come back with the first episode's task name (the collector's shared buffers
    do not carry strings), so they were mislabelled, or never matched and the run hung."""
    tasks = [TASK, "goal/open_drawer", "object/red_can_in_basket"]
    serial = evaluate(ckpts["di2"], tasks, tmp_path / "w1", EvalConfig(trials=1, max_steps=3, progress=False))
    with _deadline(600):
        res = evaluate(ckpts["di2"], tasks, tmp_path / "p3",
                       EvalConfig(trials=1, max_steps=3, workers=2, backend="process", progress=False))
    assert res.episodes == serial.episodes


def test_process_backend_gives_the_same_episodes(serial_run, ckpts, tmp_path):
    _, res = serial_run
    res2 = evaluate(ckpts["di2"], [TASK], tmp_path / "p2",
                    EvalConfig(trials=2, max_steps=4, workers=2, backend="process", progress=False))
    assert res2.episodes == res.episodes[:2]


def test_process_backend_batches_envs_in_each_worker(ckpts, tmp_path):
    """2 process-backend workers x 2 envs (each worker's policy on a batch of 2, its envs switching tasks)
    give the episodes of the serial run."""
    tasks = [TASK, "goal/open_drawer", "object/red_can_in_basket"]
    serial = evaluate(ckpts["di2"], tasks, tmp_path / "s", EvalConfig(trials=2, max_steps=3, progress=False))
    with _deadline(600):
        res = evaluate(ckpts["di2"], tasks, tmp_path / "pv", EvalConfig(trials=2, max_steps=3, workers=2,
                                                                      envs_per_worker=2, backend="process",
                                                                      progress=False))
    assert res.episodes == serial.episodes


def test_eval_config_validation():
    with pytest.raises(ValueError, match="trials"):
        EvalConfig(trials=51)
    with pytest.raises(ValueError, match="no effect with modality 'rgb'"):
        EvalConfig(depth_noise=0.5)
    q = [("a", 1), ("a", 2), ("b", 3)]
    assert split_queue(q, 2) == [[("a", 1), ("b", 3)], [("a", 2)]] and split_queue(q[:1], 4) == [[("a", 1)]]
    # workers x envs: never more envs than items, so no env starts idle
    assert split_slots(q, 2, 4) == (1, [[("a", 1), ("b", 3)], [("a", 2)]])
    assert split_slots(q * 2, 2, 4) == (3, [[x] for x in q * 2])


def test_dealt_shares_balance_tasks_of_different_lengths():
    # an evaluation's queue is sorted by task; a long task's episodes must not all land on one env
    steps = {"short": 100, "long": 320}
    items = [("short", s) for s in range(8)] + [("long", s) for s in range(8)]
    shares = split_queue(items, 4)
    assert [sum(steps[t] for t, _ in share) for share in shares] == [840] * 4
    assert sorted(x for share in shares for x in share) == sorted(items)  # each item once
    assert all(share == sorted(share, key=items.index) for share in shares)  # queue order kept: one switch per task


def test_cli_eval_bad_suite(ckpts, tmp_path, capsys):
    from di2_trl.cli import main

    assert main(["eval", str(ckpts["di2"]), "--suite", "nope", "--out", str(tmp_path / "x")]) == 2
    assert "unknown suite 'nope'" in capsys.readouterr().err
    assert not (tmp_path / "x").exists()


def test_task_queue_env_switches_tasks_with_the_right_frames():
    from di2_trl import envs
    seeds = [envs.get_task(t).eval_seeds[i] for t, i in ((TASK, 0), ("goal/open_drawer", 1))]
    q = [(TASK, seeds[0]), ("goal/open_drawer", seeds[1])]
    env = TaskQueueEnv(q, ENV, "rgbd")
    try:
        got = []
        for _ in range(3):  # the third reset repeats the last episode
            td = env.reset()
            got.append((traj_task(td), int(td.get(keys.INIT_SEED))))
        assert got == [q[0], q[1], q[1]]
        ref = envs.make_env("goal/open_drawer", envs.EnvConfig(**ENV), init_seeds=[seeds[1]])
        try:
            want = ref.reset()
        finally:
            ref.close()
        assert torch.equal(td.get(keys.rgb("front")), want.get(keys.rgb("front")))
        assert torch.equal(td.get(keys.depth("wrist")), want.get(keys.depth("wrist")))
    finally:
        env.close()


def test_interrupted_eval_keeps_finished_episodes_and_resumes(ckpts, tmp_path, monkeypatch):
    from di2_trl.evaluation import runner

    real, calls = runner._episode_from_traj, []

    def flaky(*args, **kwargs):
        calls.append(1)
        if len(calls) == 2:
            raise KeyboardInterrupt
        return real(*args, **kwargs)

    monkeypatch.setattr(runner, "_episode_from_traj", flaky)
    cfg = EvalConfig(trials=2, max_steps=3, progress=False)
    with pytest.raises(KeyboardInterrupt):
        evaluate(ckpts["di2"], [TASK], tmp_path / "r", cfg)
    part = EvalResults.load(tmp_path / "r")
    assert len(part.episodes) == 1 and part.meta["complete"] is False
    assert "incomplete run" in (tmp_path / "r" / "results.md").read_text()
    monkeypatch.setattr(runner, "_episode_from_traj", real)
    full = evaluate(ckpts["di2"], [TASK], tmp_path / "r", cfg)
    assert [e.init_index for e in full.episodes] == [0, 1] and full.meta["complete"] is True
    assert full.episodes[0] == part.episodes[0]


def test_an_evaluation_interrupted_before_its_first_episode_writes_valid_results(ckpts, tmp_path, monkeypatch):
    from di2_trl.evaluation import runner

    def interrupted(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(runner, "_episode_from_traj", interrupted)
    with pytest.raises(KeyboardInterrupt):
        evaluate(ckpts["di2"], [TASK], tmp_path / "r", EvalConfig(trials=1, max_steps=3, progress=False))

    def no_nan(name):
        raise AssertionError(f"results.json holds {name}: not valid JSON")

    json.loads((tmp_path / "r" / "results.json").read_text(), parse_constant=no_nan)
    part = EvalResults.load(tmp_path / "r")
    assert part.episodes == [] and part.meta["complete"] is False and part.overall().trials == 0


def test_checkpoint_whose_weights_are_of_another_variant_is_refused(ckpts, tmp_path):
    import shutil

    bad = tmp_path / "relabelled"
    shutil.copytree(ckpts["di2"], bad)
    header = json.loads((bad / HEADER).read_text())
    header["variant"] = "rgb"
    (bad / HEADER).write_text(json.dumps(header))
    with pytest.raises(ValueError, match="weights do not match variant 'rgb'"):
        evaluate(bad, [TASK], tmp_path / "out", EvalConfig(trials=1, progress=False))
    assert not (tmp_path / "out").exists()


def test_checkpoint_without_env_config_uses_its_image_size(tmp_path):
    from di2_trl.evaluation.loading import load_for_eval

    ck = save_checkpoint(tmp_path / "c", build_policy("rgb", tiny_config()), extra={"env": {}, "image_size": 24})
    with pytest.warns(UserWarning, match="does not record the env config"):
        loaded = load_for_eval(ck, "rgb")
    assert loaded.env == {"height": 24, "width": 24} and not loaded.env_recorded


def test_cli_eval_refuses_import_paths_unless_trusted(ckpts, tmp_path, monkeypatch, capsys):
    from di2_trl import policies
    from di2_trl.cli import main
    from tests.helpers.untrusted import MODULE, marker_module, with_components

    marker = marker_module(tmp_path / "code", monkeypatch)
    bad = with_components(ckpts["rgb"], tmp_path / "bad", {"head": "builtins:print", "fusion": f"{MODULE}:fusion"})
    args = ["--suite", "spatial", "--task", "bowl_behind_plate", "--trials", "1", "--max-steps", "2", "--no-progress"]
    with monkeypatch.context() as m:
        m.setattr(policies, "_import", lambda p: pytest.fail(f"imported {p}"))
        assert main(["eval", str(bad), *args, "--out", str(tmp_path / "a")]) == 2
    cap = capsys.readouterr()
    assert "components.head = 'builtins:print'" in cap.err and f"components.fusion = '{MODULE}:fusion'" in cap.err
    assert "--trust-code" in cap.err and str(bad / HEADER) in cap.err
    assert not marker.exists() and "ModelConfig(" not in cap.out and not (tmp_path / "a").exists()
    good = with_components(ckpts["rgb"], tmp_path / "good", {"head": f"{MODULE}:head"})
    assert main(["eval", str(good), *args, "--out", str(tmp_path / "b")]) == 2
    assert not marker.exists()
    assert main(["eval", str(good), *args, "--out", str(tmp_path / "c"), "--trust-code"]) == 0
    assert marker.exists() and (tmp_path / "c" / "results.json").is_file()


def test_process_backend_workers_get_the_trust_code_opt_in(ckpts, tmp_path, monkeypatch):
    from di2_trl.evaluation import runner
    from di2_trl.policies import UntrustedCodeError
    from tests.helpers.untrusted import MODULE, marker_module, with_components

    marker_module(tmp_path / "code", monkeypatch)
    good = with_components(ckpts["rgb"], tmp_path / "good", {"head": f"{MODULE}:head"})
    threads = torch.get_num_threads()
    try:
        with pytest.raises(UntrustedCodeError):
            runner.make_policy(str(good), "rgb", ())
        assert runner.make_policy(str(good), "rgb", (), trust_code=True) is not None
    finally:
        torch.set_num_threads(threads)
    factories = []

    class NoEpisodes:  # what the collector would yield, without running it
        def __iter__(self):
            return iter(())

        def close(self):
            pass

    def fake_collect(*args, policy_factory, **kw):
        factories.append(policy_factory)
        return NoEpisodes()

    monkeypatch.setattr(runner, "collect_episodes", fake_collect)
    with pytest.raises(UntrustedCodeError):
        evaluate(good, [TASK], tmp_path / "x", EvalConfig(trials=1, progress=False))
    evaluate(good, [TASK], tmp_path / "y", EvalConfig(trials=1, workers=2, backend="process", progress=False,
                                                     trust_code=True))
    assert len(factories) == 1 and factories[0].keywords == {"trust_code": True}


def test_eval_of_a_weights_file_names_its_directory(ckpts, tmp_path, capsys):
    from di2_trl.checkpoint import WEIGHTS
    from di2_trl.cli import main

    f = ckpts["rgb"] / WEIGHTS
    assert main(["eval", str(f), "--suite", "spatial", "--out", str(tmp_path / "x")]) == 2
    err = capsys.readouterr().err
    assert f"{f} is a file" in err and f"pass its directory {ckpts['rgb']}" in err


def _nan_policy_on(task):
    """A DeployedPolicy that emits NaN actions on ``task``'s episodes and the real ones elsewhere."""
    from di2_trl.evaluation.rollout import DeployedPolicy

    class NaNOnTask(DeployedPolicy):
        def forward(self, td):
            td = super().forward(td)
            assert td.batch_dims == 0  # one in-process env
            if traj_task(td) == task:
                td.set(keys.ACTION, torch.full_like(td.get(keys.ACTION), float("nan")))
            return td

    return NaNOnTask


def test_non_finite_actions_fail_their_episodes_and_the_evaluation_goes_on(serial_run, ckpts, tmp_path,
                                                                           monkeypatch):
    from di2_trl.evaluation import runner

    _, ref = serial_run
    monkeypatch.setattr(runner, "DeployedPolicy", _nan_policy_on(TASK))
    out = tmp_path / "nan"
    res = evaluate(ckpts["di2"], [TASK, "goal/open_drawer"], out, EvalConfig(trials=2, max_steps=4, video=1,
                                                                            progress=False))
    bad = [e for e in res.episodes if e.task == TASK]
    assert [(e.init_index, e.success, e.steps, e.failure, e.diverged) for e in bad] == [
        (0, False, 1, "non-finite action", False), (1, False, 1, "non-finite action", False)]
    # the other task's episodes ran and were scored as without the NaN
    assert [e for e in res.episodes if e.task != TASK] == [e for e in ref.episodes if e.task != TASK]
    assert all(e.failure == "timeout" for e in res.episodes if e.task != TASK)
    data = json.loads((out / "results.json").read_text())
    assert data["failures"] == {"timeout": 2, "diverged": 0, "non-finite action": 2}
    assert data["task_failures"][TASK]["non-finite action"] == 2 and data["tasks"][TASK]["successes"] == 0
    assert json.loads((out / "episodes" / "spatial__bowl_behind_plate__01.json").read_text())["failure"] == (
        "non-finite action")
    md = (out / "results.md").read_text()
    assert "| spatial/bowl_behind_plate | 0 | 0 | 2 |" in md and "| **all** | 2 | 0 | 2 |" in md
    assert (f"**2 episode(s) ended on a non-finite (NaN/inf) action** of the policy `{res.checkpoint}`" in md
            and f"{TASK} #0, {TASK} #1" in md)
    assert [v.name for v in (out / "videos").glob("*.mp4")] == ["spatial__bowl_behind_plate__00_fail.mp4"]
    assert EvalResults.load(out).episodes == res.episodes


def _copy_run(serial_run, tmp_path):
    import shutil

    out, _ = serial_run
    shutil.copytree(out, tmp_path / "run")
    return tmp_path / "run"


def _edit_record(path, **fields):
    rec = json.loads(path.read_text())
    rec.update(fields)
    path.write_text(json.dumps(rec))


@pytest.mark.parametrize("name,edit,match", [
    ("spatial__bowl_behind_plate__01", {"success": "no"}, "field 'success' must be a JSON boolean"),
    # a record of the other task under this task's name would inflate that task's trials
    ("spatial__bowl_behind_plate__01", "copy", "field 'task' is 'goal/open_drawer', but the file name says "
                                               "'spatial/bowl_behind_plate'"),
    ("goal__open_drawer__00", "copy", "field 'init_index' is 1, but the file name says 0"),
    ("goal__open_drawer__00", "garbage", "not valid JSON"),
])
def test_resume_refuses_an_invalid_episode_record(serial_run, ckpts, tmp_path, name, edit, match):
    run = _copy_run(serial_run, tmp_path)
    path = run / "episodes" / f"{name}.json"
    if edit == "copy":  # the record of goal/open_drawer #1 under another name
        path.write_text((run / "episodes" / "goal__open_drawer__01.json").read_text())
    elif edit == "garbage":
        path.write_text('{"task": ')
    else:
        _edit_record(path, **edit)
    before = (run / "results.json").read_bytes()
    with pytest.raises(EvalRecordError, match=match) as err:
        evaluate(ckpts["di2"], [TASK, "goal/open_drawer"], run, EvalConfig(trials=2, max_steps=4, progress=False))
    assert str(path) in str(err.value) and f"delete {path} and rerun" in str(err.value)
    assert (run / "results.json").read_bytes() == before  # nothing was rebuilt from it
    path.unlink()  # as the message says: the episode is evaluated again
    res = evaluate(ckpts["di2"], [TASK, "goal/open_drawer"], run, EvalConfig(trials=2, max_steps=4, progress=False))
    assert res.episodes == serial_run[1].episodes
