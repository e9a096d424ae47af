"""`di2 compare`: two recipes over their training seeds — the pooled figures by hand and against scipy, the verdict,
and the inputs it refuses (unequal seed counts, other trials, one run given twice)."""

from __future__ import annotations

import json

import pytest
from scipy import stats as sps

from di2_trl import envs
from di2_trl.evaluation.results import Episode, EvalResults
from di2_trl.study.compare import compare_markdown, compare_runs

TASKS = [envs.list_tasks("base")[i] for i in (0, 1)]


def _res(tmp_path, name: str, wins: dict[str, set[int]], n: int = 10) -> EvalResults:
    """An evaluation of the first ``n`` states of TASKS, succeeding on the states in ``wins[task]``, saved and
    read back (as `di2 compare` reads it)."""
    eps = []
    for t in TASKS:
        task = envs.get_task(t)
        eps += [Episode(task=t, init_index=i, init_seed=task.eval_seeds[i], success=i in wins.get(t, set()),
                        steps=5, ret=float(i in wins.get(t, set()))) for i in range(n)]
    res = EvalResults(variant="rgb", modality="rgb", checkpoint=f"ckpt/{name}", episodes=eps)
    res.save(tmp_path / name)
    return EvalResults.load(tmp_path / name)


def test_pooled_figures_by_hand_and_against_scipy(tmp_path):
    t0, t1 = TASKS
    a = [_res(tmp_path, "a0", {t0: set(range(8)), t1: set(range(6))}),   # 14/20
         _res(tmp_path, "a1", {t0: set(range(5)), t1: set(range(3))})]   # 8/20
    b = [_res(tmp_path, "b0", {t0: set(range(4)), t1: {0, 9}}),          # 6/20
         _res(tmp_path, "b1", {t0: set(range(2)), t1: {0}})]             # 3/20
    c = compare_runs(a, b, name_a="new", name_b="old", n_boot=500)
    d = c["difference"]
    # seed 0: A alone succeeds on t0 4-7 and t1 1-5 (9 trials), B alone on t1 9 (1); seed 1: A alone on t0 2-4
    # and t1 1-2 (5), B alone on none
    assert (d["only_a"], d["only_b"], d["n"]) == (14, 1, 40)
    assert d["difference"] == pytest.approx((14 + 8 - 6 - 3) / 40)
    assert d["p"] == pytest.approx(sps.binomtest(1, 15, 0.5).pvalue)
    per = [(14 - 6) / 20, (8 - 3) / 20]
    assert d["per_seed"] == pytest.approx(per)
    assert d["seed_test"]["p"] == pytest.approx(sps.ttest_1samp(per, 0.0).pvalue)
    arm = c["arms"]["new"]
    assert arm["pooled"]["successes"] == 22 and arm["pooled"]["trials"] == 40
    assert arm["spread"]["range"] == pytest.approx(0.3)
    wide = arm["spread"]["widest_pair"]
    assert wide["seeds"] == [0, 1] and (wide["only_a"], wide["only_b"]) == (6, 0)
    assert wide["p"] == pytest.approx(sps.binomtest(0, 6, 0.5).pvalue)
    assert c["verdict"] in ("holds", "same direction, not significant")
    assert c["verdict"] == ("holds" if d["ci95"][0] > 0 else "same direction, not significant")
    page = compare_markdown(c)
    assert "**new − old: +32.5 pts**" in page and "| new | 1 | " in page and "8/20 (40.0 %)" in page


def test_one_seed_each_says_the_seed_test_needs_two(tmp_path):
    t0, _ = TASKS
    c = compare_runs([_res(tmp_path, "a", {t0: {0, 1}})], [_res(tmp_path, "b", {t0: {0}})], n_boot=200)
    assert c["difference"]["seed_test"]["note"] == "needs ≥ 2 seeds"
    assert c["verdict"] == "same direction, not significant"  # 1 vs 0 discordant: p = 1
    assert "seed-level test: needs ≥ 2 seeds" in compare_markdown(c)
    assert "one seed: not measured" in compare_markdown(c)


def test_bad_inputs_are_refused_by_name(tmp_path):
    t0, _ = TASKS
    a0, a1, b0 = (_res(tmp_path, n, {t0: {0}}) for n in ("a0", "a1", "b0"))
    with pytest.raises(ValueError, match="--a has 2 evaluations and --b 1"):
        compare_runs([a0, a1], [b0])
    with pytest.raises(ValueError, match="given more than once"):
        compare_runs([a0, a1], [b0, b0])
    short = _res(tmp_path, "short", {t0: {0}}, n=5)
    with pytest.raises(ValueError, match=r"short.*ran 10 trials and .*a0.* 20"):
        compare_runs([a0], [short])


def test_cli_prints_and_writes_page_and_json(tmp_path, capsys):
    from di2_trl.cli import main

    t0, t1 = TASKS
    for n, w in (("a0", {t0: set(range(9))}), ("a1", {t0: set(range(7))}), ("b0", {t0: {1}}), ("b1", {t1: {2}})):
        _res(tmp_path, n, w)
    out = tmp_path / "cmp.md"
    assert main(["compare", "--a", str(tmp_path / "a0"), str(tmp_path / "a1"), "--b", str(tmp_path / "b0"),
                 str(tmp_path / "b1"), "--name-a", "EMA", "--name-b", "const", "--margin", "0.05",
                 "--out", str(out)]) == 0
    assert "# EMA against const" in capsys.readouterr().out
    data = json.loads(out.with_suffix(".json").read_text())
    assert data["format"] == "di2-compare/1" and data["seeds"] == 2 and "tost" in data["difference"]
    assert out.read_text().startswith("<!-- di2 compare -->\n# EMA against const")
    again = ["compare", "--a", str(tmp_path / "a0"), "--b", str(tmp_path / "b0"), "--out", str(out)]
    assert main(again) == 2 and "pass --overwrite" in capsys.readouterr().err  # its own page: only when asked
    assert main([*again, "--overwrite"]) == 0 and json.loads(out.with_suffix(".json").read_text())["seeds"] == 1
    notes = tmp_path / "notes.md"
    notes.write_text("mine\n")
    assert main([*again[:-1], str(notes), "--overwrite"]) == 2 and notes.read_text() == "mine\n"
    assert "is not a comparison" in capsys.readouterr().err
    assert main([*again[:-1], str(tmp_path / "a0" / "cmp.md")]) == 2  # inside an evaluation directory
    assert "refusing to write into" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(["compare", "--a", str(tmp_path / "a0")])  # --b missing: argparse's usage error
    assert main(["compare", "--a", str(tmp_path / "a0"), "--b", str(tmp_path / "b0"), "--margin", "5"]) == 2
