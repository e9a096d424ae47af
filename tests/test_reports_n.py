"""Reports: n in every cell and over every bar, 0 % bars visible, --reference and --label, runs of other
step limits or initial states refused, the pre-trained policy labelled as such, the rgb_rf alias."""

from __future__ import annotations

import pytest

from di2_trl import envs
from di2_trl.evaluation.report import PRETRAINED, bar_figure, build_report, label_of, rate_cell
from di2_trl.evaluation.results import Episode, EvalResults
from di2_trl.evaluation.stats import Rate

ENV = {"placement": "layout", "layout_jitter": 0.03, "layout_yaw_jitter": 0.25, "max_steps": 0}


def _res(variant, modality, successes, n=10, suites=("spatial", "goal"), meta=None, ckpt=None):
    eps = []
    for s in suites:
        task = envs.get_task(envs.list_tasks(s)[0])
        eps += [Episode(task=task.name, init_index=i, init_seed=task.eval_seeds[i], success=i < successes, steps=10,
                        ret=float(i < successes)) for i in range(n)]
    return EvalResults(variant=variant, modality=modality, checkpoint=ckpt or f"ckpt/{variant}", episodes=eps,
                       meta=dict(meta or {}))


def _saved(tmp_path, name, res):
    res.save(tmp_path / name)
    return str(tmp_path / name)


def test_cells_show_successes_over_trials():
    assert rate_cell(Rate(4, 20)) == "20.0 (4/20) [8, 42]"
    assert rate_cell(Rate(0, 7)).startswith("0.0 (0/7) [0, ")
    assert rate_cell(Rate(0, 0)) == "–"


def test_report_tables_show_n(tmp_path):
    text = build_report([_res("rgb", "rgb", 2), _res("di2", "rgb", 9)], tmp_path / "r.md").read_text()
    assert "| RGB-RF | 20.0 (2/10) [" in text and "| 20.0 (4/20) [" in text  # per suite, then all trials
    assert "| DI² | 90.0 (9/10) [" in text and "(p=0.000122, n=20)" in text


def test_bars_carry_n_and_a_zero_rate_is_drawn():
    import matplotlib.pyplot as plt

    fig = bar_figure([_res("rgb", "rgb", 0), _res("di2", "rgb", 9)], "t")
    try:
        ax = fig.axes[0]
        assert sorted(t.get_text() for t in ax.texts) == ["0/10", "0/10", "9/10", "9/10"]
        zero = [c for c in ax.collections if c.get_gid() == "zero-rate"]
        assert len(zero) == 2  # RGB-RF's two suites; DI² has no 0 % bar
        from matplotlib.container import BarContainer

        rgb_bars = next(c for c in ax.containers if isinstance(c, BarContainer)).patches  # RGB-RF sorts first
        for line, bar in zip(zero, rgb_bars, strict=True):
            (x0, y0), (x1, y1) = line.get_segments()[0]
            assert (x0, x1) == pytest.approx((bar.get_x(), bar.get_x() + bar.get_width())) and 0 < y0 == y1 < 2
            assert line.get_linewidth()[0] >= 2 and tuple(line.get_color()[0]) == pytest.approx(bar.get_facecolor())
    finally:
        plt.close(fig)


def test_reference_picks_the_delta_column(tmp_path):
    runs = [_res("rgb", "rgb", 2), _res("di2", "rgb", 9)]
    for ref in ("rgb", "RGB-RF"):
        text = build_report(runs, tmp_path / "r.md", reference=ref).read_text()
        assert "Δ vs RGB-RF" in text and "Δ vs DI²" not in text
        assert "+70.0 (p=0.000122, n=20)" in text  # DI² against RGB-RF now
    with pytest.raises(ValueError, match=r"reference 'crd' is not among the runs \(their methods: .*DI².*RGB-RF"):
        build_report(runs, tmp_path / "r.md", reference="crd")


def test_default_reference_missing_is_said(tmp_path):
    text = build_report([_res("rgb", "rgb", 2), _res("cmkd", "rgb", 3)], tmp_path / "r.md").read_text()
    assert "(DI² is not in this table)" in text


def test_duplicates_suggest_a_label_and_labels_tell_them_apart(tmp_path, capsys):
    from di2_trl.cli import main

    a = _saved(tmp_path, "a", _res("rgb", "rgb", 2))
    b = _saved(tmp_path, "b", _res("rgb", "rgb", 5))
    out = str(tmp_path / "r.md")
    assert main(["report", a, b, "--out", out]) == 2
    err = capsys.readouterr().err
    assert f"same method and input: {a} and {b}" in err and "--label RUN_DIR=NAME" in err
    assert main(["report", a, b, "--out", out, "--label", f"{b}=RGB-RF seed 1", "--reference", "RGB-RF seed 1"]) == 0
    text = (tmp_path / "r.md").read_text()
    assert "| RGB-RF seed 1 |" in text and "Δ vs RGB-RF seed 1" in text and "-30.0 (p=" in text
    assert main(["report", a, "--out", out, "--overwrite", "--label", f"{tmp_path / 'c'}=x"]) == 2
    assert "is not one of the runs given" in capsys.readouterr().err
    # two rgb runs: the variant is ambiguous
    assert main(["report", a, b, "--out", out, "--overwrite", "--reference", "rgb"]) == 2
    assert main(["report", a, "--out", out, "--overwrite", "--reference", "nope"]) == 2
    assert "reference 'nope' is not among the runs" in capsys.readouterr().err


def test_runs_of_other_step_limits_or_initial_states_are_refused(tmp_path):
    base = {"env": ENV, "trials": 10, "max_steps": None}
    ok = _res("rgb", "rgb", 2, meta=base)
    build_report([ok, _res("di2", "rgb", 9, meta=base)], tmp_path / "r.md")
    short = _res("di2", "rgb", 9, meta={**base, "max_steps": 50})
    short.source = "evals/di2_short"
    ok.source = "evals/rgb"
    with pytest.raises(ValueError, match=r"evals/rgb and evals/di2_short were evaluated with different step limits: "
                                         r"each task's own against 50 steps"):
        build_report([ok, short], tmp_path / "r.md")
    other = _res("di2", "rgb", 9, meta={**base, "trials": 5})
    with pytest.raises(ValueError, match=r"different initial states: the first 10 per task.* against the first 5"):
        build_report([ok, other], tmp_path / "r.md")
    moved = _res("di2", "rgb", 9, meta={**base, "env": {**ENV, "placement": "scatter"}})
    with pytest.raises(ValueError, match=r"placement 'layout'.* against .*placement 'scatter'"):
        build_report([ok, moved], tmp_path / "r.md")


def test_the_pretrained_policy_is_not_rgb_rf(tmp_path):
    zero_shot = _res("rgb", "rgb", 1, meta={"stage": "pretrain"})
    assert label_of(zero_shot) == PRETRAINED
    older = _res("rgb", "rgb", 1, ckpt="/somewhere/di2_trl/assets/pretrained_rgb")  # before meta.stage
    assert label_of(older) == PRETRAINED and label_of(_res("rgb", "rgb", 1, meta={"stage": "baseline"})) == "RGB-RF"
    text = build_report([zero_shot, _res("rgb", "rgb", 4)], tmp_path / "r.md").read_text()  # not duplicates
    assert f"| {PRETRAINED} | 10.0 (1/10)" in text and "| RGB-RF | 40.0 (4/10)" in text


def test_rgb_rf_is_an_alias_of_rgb():
    from di2_trl.modules.config import tiny_config
    from di2_trl.policies import build_policy
    from di2_trl.recipes.common import RunConfig

    assert build_policy("rgb_rf", tiny_config()).variant == "rgb"
    assert build_policy("rgbd_rf", tiny_config()).variant == "rgbd"
    assert RunConfig(stage="baseline", variant="rgb_rf").variant == "rgb"
    with pytest.raises(KeyError, match="aliases: rgb_rf = rgb"):
        build_policy("rgb_rff", tiny_config())


def test_runs_of_more_states_are_cut_to_the_states_all_ran(tmp_path):
    from di2_trl.evaluation.report import first_states

    meta = {"env": ENV, "max_steps": None}
    head = _res("rgb", "rgb", 30, n=50, meta={**meta, "trials": 50})  # a headline method: every fixed state
    other = _res("rgbd", "rgb", 4, n=20, meta={**meta, "trials": 20})
    with pytest.raises(ValueError, match="different initial states: the first 50 per task"):
        build_report([head, other], tmp_path / "r.md")
    cut, n = first_states([head, other])
    assert n == 20 and [len(r.episodes) for r in cut] == [40, 40] and cut[0].meta["trials"] == 20
    assert all(e.init_index < 20 for e in cut[0].episodes) and cut[1] == other and len(head.episodes) == 100
    text = build_report(cut, tmp_path / "r.md", note="Every run cut to the first 20 per task.").read_text()
    assert "Every run cut to the first 20 per task." in text
    assert "| RGB-RF | 100.0 (20/20) [" in text  # its first 20 states per suite: successes 0-29 cover them
    assert first_states([other, other]) == ([other, other], None)
