import json
from pathlib import Path

import pytest

from di2_trl import envs
from di2_trl.evaluation.report import build_report
from di2_trl.evaluation.results import NONFINITE_ACTION, Episode, EvalRecordError, EvalResults

REPO = Path(__file__).resolve().parents[1]
PUBLISHED = sorted((REPO / "docs" / "archive" / "results_session3" / "eval").glob("*/*/results.json"))  # session 3


def _res(variant, modality, successes, n=10, suites=("spatial", "goal")):
    eps = []
    for s in suites:
        task = envs.get_task(envs.list_tasks(s)[0])
        eps += [Episode(task=task.name, init_index=i, init_seed=task.eval_seeds[i], success=i < successes, steps=10,
                        ret=float(i < successes)) for i in range(n)]
    return EvalResults(variant=variant, modality=modality, checkpoint=f"ckpt/{variant}", episodes=eps)


def test_results_roundtrip(tmp_path):
    res = _res("di2", "rgb", 7)
    res.save(tmp_path)
    back = EvalResults.load(tmp_path)
    assert back.episodes == res.episodes and back.per_suite()["goal"].successes == 7
    data = json.loads((tmp_path / "results.json").read_text())
    assert data["failures"] == {"timeout": 6, "diverged": 0, "non-finite action": 0}
    assert data["episodes"][0]["failure"] == "" and data["episodes"][9]["failure"] == "timeout"


def test_the_published_results_are_found():
    assert len(PUBLISHED) == 13  # the session-3 study's table runs: moving them must not skip the test below


@pytest.mark.parametrize("path", PUBLISHED, ids=lambda p: "/".join(p.parts[-3:-1]))
def test_published_results_still_load(path):
    """Written before episodes named their failure: it is derived (no non-finite actions back then)."""
    data = json.loads(path.read_text())
    assert "failure" not in data["episodes"][0]
    res = EvalResults.load(path)
    assert len(res.episodes) == len(data["episodes"]) and res.overall().successes == data["overall"]["successes"]
    assert sum(res.failures().values()) == data["overall"]["trials"] - data["overall"]["successes"]
    assert res.failures()[NONFINITE_ACTION] == 0


def _saved(tmp_path):
    res = _res("di2", "rgb", 7, n=3)
    res.save(tmp_path)
    return tmp_path / "results.json", json.loads((tmp_path / "results.json").read_text())


def _set(field, value, i=0):
    def edit(data):
        data["episodes"][i][field] = value
    return edit


def _drop(field, i=0):
    def edit(data):
        del data["episodes"][i][field]
    return edit


def _top(field, value):
    def edit(data):
        data[field] = value
    return edit


def _dup(data):
    data["episodes"][1] = dict(data["episodes"][0])


def _summary(data):
    data["overall"]["successes"] += 1


def _task_summary(data):
    data["tasks"][SPATIAL0.name]["trials"] += 1


def _failure_summary(data):
    data["failures"]["timeout"] += 1


SPATIAL0 = envs.get_task(envs.list_tasks("spatial")[0])


@pytest.mark.parametrize("edit,match", [
    (_set("success", "no"), r"episodes\[0\]: field 'success' must be a JSON boolean"),
    (_set("success", 1), r"episodes\[0\]: field 'success' must be a JSON boolean"),
    (_set("diverged", "false"), r"field 'diverged' must be a JSON boolean"),
    (_set("init_index", "0"), r"field 'init_index' must be an integer"),
    (_set("init_index", True), r"field 'init_index' must be an integer"),
    (_set("init_index", 50), r"field 'init_index' 50 is outside \[0, 50\)"),
    (_set("init_index", -1), r"field 'init_index' -1 is outside"),
    (_set("init_seed", SPATIAL0.eval_seeds[1]), r"field 'init_seed' \d+ is not .*evaluation seed"),
    (_set("steps", -1), r"field 'steps' must be >= 0"),
    (_set("steps", 2.5), r"field 'steps' must be an integer"),
    (_set("ret", float("nan")), r"results.json: evaluation results is not valid JSON \(NaN is not valid JSON\)"),
    (_set("ret", "0"), r"field 'ret' must be a finite number"),
    (_set("task", "spatial/nope"), r"field 'task': unknown task 'spatial/nope'"),
    (_set("task", 3), r"field 'task' must be a string"),
    (_set("failure", "crashed"), r"field 'failure' must be one of"),
    (_set("failure", "timeout"), r"fields 'success' and 'failure' disagree"),  # episode 0 succeeded
    (_set("diverged", True), r"fields 'diverged' \(True\) and 'failure' \(''\) disagree"),
    (_set("reward", 1.0), r"unknown field\(s\) \['reward'\]"),
    (_drop("steps"), r"missing field\(s\) \['steps'\]"),
    (_dup, r"episodes\[1\] and episodes\[0\] are both .* init_index 0"),
    (_summary, r"field 'overall' .* disagrees with the episodes"),
    (_task_summary, r"field 'tasks' .*spatial.*: 3/4.* disagrees with the episodes"),
    (_failure_summary, r"field 'failures' .* disagrees with the episodes"),
    (_top("modality", "depth"), r"field 'modality' must be one of"),
    (_top("episodes", {}), r"field 'episodes' must be a list"),
])
def test_results_with_a_bad_field_are_refused(tmp_path, edit, match):
    path, data = _saved(tmp_path)
    edit(data)
    path.write_text(json.dumps(data))
    with pytest.raises(EvalRecordError, match=match) as err:
        EvalResults.load(tmp_path)
    assert str(path) in str(err.value)


def test_cli_report_on_bad_results_exits_with_the_message(tmp_path, capsys):
    from di2_trl.cli import main

    path, data = _saved(tmp_path / "run")
    data["episodes"][2]["success"] = "no"
    path.write_text(json.dumps(data))
    assert main(["report", str(tmp_path / "run"), "--out", str(tmp_path / "report.md")]) == 2
    err = capsys.readouterr().err
    assert f"di2 report: error: {path}: episodes[2]: field 'success' must be a JSON boolean" in err
    assert "Traceback" not in err and not (tmp_path / "report.md").exists()


def test_report_names_the_checkpoint_of_non_finite_actions(tmp_path):
    res = _res("di2", "rgb", 7, n=3)
    res.episodes[1] = Episode(task=res.episodes[1].task, init_index=1, init_seed=res.episodes[1].init_seed,
                              success=False, steps=1, ret=0.0, failure=NONFINITE_ACTION)
    res.save(tmp_path / "run")
    back = EvalResults.load(tmp_path / "run")
    assert back.failures() == {"timeout": 0, "diverged": 0, "non-finite action": 1}
    text = build_report([back, _res("rgb", "rgb", 2)], tmp_path / "r.md").read_text()
    assert "**Non-finite actions**" in text
    assert f"- `ckpt/di2` (DI², rgb): 1 episode(s) — {res.episodes[1].task} #1" in text
    assert "ckpt/rgb`" not in text.split("**Non-finite actions**")[1].split("###")[0]


def test_results_rejects_other_format(tmp_path):
    (tmp_path / "results.json").write_text('{"format": "other"}')
    with pytest.raises(ValueError, match="results.json.*format"):
        EvalResults.load(tmp_path)


def test_report_tables_and_paired_test(tmp_path):
    out = build_report(
        [_res("rgb", "rgb", 2), _res("di2", "rgb", 9), _res("di2_no_dac", "rgb", 5), _res("rgbd", "rgbd", 8)],
        tmp_path / "report.md",
    )
    text = out.read_text()
    assert "Table I" in text and "Table II" in text and "Table III" in text
    # RGB-RF vs DI²: 14 trials only DI² succeeded, none only RGB-RF -> p = 2 / 2^14
    assert "| RGB-RF | 20.0" in text and "-70.0 (p=0.000122, n=20)" in text
    assert (tmp_path / "report_rgb.png").stat().st_size > 1000


def test_report_refuses_duplicates(tmp_path):
    with pytest.raises(ValueError, match="same method"):
        build_report([_res("rgb", "rgb", 2), _res("rgb", "rgb", 3)], tmp_path / "r.md")


def test_report_flags_incomplete_runs(tmp_path):
    part = _res("rgb", "rgb", 2)
    part.meta["complete"] = False
    text = build_report([part, _res("di2", "rgb", 9)], tmp_path / "r.md").read_text()
    assert "**Incomplete evaluations**" in text and "ckpt/rgb" in text
