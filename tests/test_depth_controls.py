"""The depth controls (issue 31): shuffled depth comes from another episode of the same task, the mean token is the
training split's mean, RGB-RF on DI²'s schedule trains DI²'s action-loss stages, a dataset without depth is
refused, and the share of DI²'s gain with its crossed interval."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import pytest
import torch
from tensordict import TensorDict

from di2_trl import keys
from di2_trl.data import depth_controls as dc
from di2_trl.data.storage import open_dataset
from di2_trl.data.synthetic import make_synthetic_dataset
from di2_trl.data.windows import WindowConfig, make_window_buffer, split_episodes
from di2_trl.evaluation.results import Episode, EvalResults
from di2_trl.evaluation.stats import crossed_share, crossed_weights
from di2_trl.policies import DEPTH_CONTROLS, VARIANTS
from di2_trl.recipes import pipeline
from di2_trl.recipes.data import depth_control_data, make_data
from di2_trl.train.distributed import DistInfo

from .test_recipes import tiny_run


@pytest.fixture(scope="module")
def data(tmp_path_factory) -> Path:
    return make_synthetic_dataset(tmp_path_factory.mktemp("ds") / "d", episodes_per_task=3, tasks=2, size=8)


def _no_depth(ds):
    return dataclasses.replace(ds, data=ds.data.exclude(*[keys.depth(c) for c in ds.cameras]))


# ------------------------------------------------------------------------------------------ shuffled depth
def test_partners_are_other_episodes_of_the_same_task() -> None:
    tasks = torch.tensor([0, 0, 0, 1, 1, 2, 2, 2, 2])
    partner = dc.partner_episodes(tasks, seed=3)
    assert (partner != torch.arange(len(tasks))).all()  # never the episode itself
    assert (tasks[partner] == tasks).all()
    for t in (0, 1, 2):  # a permutation of the task's episodes (each read by exactly one)
        eps = torch.nonzero(tasks == t).flatten()
        assert sorted(partner[eps].tolist()) == eps.tolist()
    assert torch.equal(partner, dc.partner_episodes(tasks, seed=3))  # fixed by its seed


def test_a_task_with_one_episode_is_refused() -> None:
    with pytest.raises(ValueError, match="task 1 of dataset x has 1 episode"):
        dc.partner_episodes(torch.tensor([0, 0, 1]), where="dataset x")


def test_partner_rows_clamp_time_to_the_partner_episode() -> None:
    # episodes: 0 (rows 0-4, L 5), 1 (rows 5-6, L 2); 0 reads 1 and 1 reads 0
    rows = dc.partner_rows(torch.tensor([0, 5]), torch.tensor([5, 2]), torch.tensor([1, 0]))
    assert rows.tolist() == [5, 6, 6, 6, 6, 0, 1]


def test_shuffled_rows_come_from_another_episode_of_the_same_task(data: Path) -> None:
    ds = open_dataset(data)
    starts, lengths = ds.episode_bounds()
    rows = dc.shuffled_rows(ds, seed=0)
    ep_of = torch.repeat_interleave(torch.arange(len(starts)), lengths)
    tasks = ds.episode_tasks()
    assert (ep_of[rows] != ep_of).all()
    assert (tasks[ep_of[rows]] == tasks[ep_of]).all()
    t = torch.arange(ds.num_steps) - starts[ep_of]
    assert torch.equal(rows - starts[ep_of[rows]], torch.minimum(t, lengths[ep_of[rows]] - 1))
    # the window buffer's rows: RGB (and everything else) of the row itself, depth of its partner row
    buf = make_window_buffer(ds, None, WindowConfig(window=2, stride=1, pad=0, batch_size=4), depth_rows=rows)
    idx = torch.tensor([0, 7, 25, ds.num_steps - 1])
    got, want, partner = buf.storage.get(idx), ds.rows(idx), ds.rows(rows[idx])
    for cam in ds.cameras:
        assert torch.equal(got.get(keys.rgb(cam)), want.get(keys.rgb(cam)))
        assert torch.equal(got.get(keys.depth(cam)), partner.get(keys.depth(cam)))
        assert not torch.equal(got.get(keys.depth(cam)), want.get(keys.depth(cam)))
    assert torch.equal(got.get(keys.ACTION), want.get(keys.ACTION))


def test_shuffled_cached_features_come_from_the_partner_row(data: Path) -> None:
    ds = open_dataset(data)
    feats, rows = _features(ds), dc.shuffled_rows(ds, seed=1)
    buf = make_window_buffer(ds, None, WindowConfig(window=2, stride=1, pad=0, batch_size=4), features=feats,
                             depth_rows=rows)
    idx = torch.tensor([3, 11, 40])
    got = buf.storage.get(idx)
    for cam in ds.cameras:
        assert torch.equal(got.get(keys.vit_depth(cam)), feats.get(keys.vit_depth(cam))[rows[idx]])
        assert torch.equal(got.get(keys.vit_rgb(cam)), feats.get(keys.vit_rgb(cam))[idx])


def test_the_shuffled_control_reads_partner_depth_at_every_depth_stage(data: Path, tmp_path: Path) -> None:
    ds = open_dataset(data)
    for stage in ("warmup", "align", "codebook", "finetune"):
        cfg = tiny_run(data, tmp_path, stage=stage, variant="di2_shuffled_depth", use_cache=False)
        got = make_data(cfg, ds, None, DistInfo())
        assert torch.equal(got.train.storage.depth_rows, dc.shuffled_rows(ds, cfg.window.split_seed))
    # DI² itself reads its own depth
    assert depth_control_data(tiny_run(data, tmp_path, stage="warmup", variant="di2"), ds, None, [0]) == {}


# ---------------------------------------------------------------------------------------------- mean depth
def _features(ds, seed: int = 0) -> TensorDict:
    g = torch.Generator().manual_seed(seed)
    out = {}
    for cam in ds.cameras:
        out[keys.vit_rgb(cam)] = torch.randn(ds.num_steps, 3, 4, generator=g).half()
        out[keys.vit_depth(cam)] = torch.randn(ds.num_steps, 3, 4, generator=g).half()
    return TensorDict(out, [ds.num_steps])


def test_the_mean_token_is_constant_and_the_training_split_mean(data: Path) -> None:
    ds = open_dataset(data)
    feats = _features(ds)
    train, _ = split_episodes(ds, 0.34, 0)
    values = dc.mean_depth_values(ds, feats, train)
    starts, lengths = ds.episode_bounds()
    rows = torch.cat([torch.arange(int(starts[e]), int(starts[e] + lengths[e])) for e in train])
    for cam in ds.cameras:
        want = feats.get(keys.vit_depth(cam))[rows].double().mean(0).float()
        torch.testing.assert_close(values[keys.vit_depth(cam)], want)
        assert keys.vit_rgb(cam) not in values  # RGB features stay the row's own
    buf = make_window_buffer(ds, train, WindowConfig(window=2, stride=1, pad=0, batch_size=3), features=feats,
                             depth_values=values)
    batch = buf.sample()
    for cam in ds.cameras:
        d = batch.get(keys.vit_depth(cam)).float()
        assert torch.equal(d, values[keys.vit_depth(cam)].half().float().expand_as(d))  # every row the mean
        assert not torch.equal(batch.get(keys.vit_rgb(cam))[0, 0], batch.get(keys.vit_rgb(cam))[1, 0])


def test_the_mean_control_needs_the_feature_cache(data: Path) -> None:
    ds = open_dataset(data)
    with pytest.raises(ValueError, match=r"needs the feature cache \(use_cache=true\) of dataset"):
        dc.mean_depth_values(ds, None, [0])


@pytest.mark.parametrize("control", ["shuffled", "mean"])
def test_a_dataset_without_depth_is_refused_naming_it(data: Path, control: str) -> None:
    ds = _no_depth(open_dataset(data))
    with pytest.raises(ValueError, match=rf"depth control '{control}': dataset {ds.root} has no depth"):
        if control == "shuffled":
            dc.shuffled_rows(ds)
        else:
            dc.mean_depth_values(ds, _features(ds), [0])


def test_a_depth_control_run_on_a_dataset_without_depth_is_refused(data: Path, tmp_path: Path) -> None:
    ds = _no_depth(open_dataset(data))
    cfg = tiny_run(data, tmp_path, stage="warmup", variant="di2_shuffled_depth", use_cache=False)
    with pytest.raises(ValueError, match="has no depth for camera"):
        make_data(cfg, ds, None, DistInfo())


# ------------------------------------------------------------------------------------ DI²'s schedule for RGB
def _pipe(variant: str) -> pipeline.PipelineConfig:
    return pipeline.PipelineConfig.from_dict({
        "variant": variant, "datasets": ["d"], "out_dir": f"runs/{variant}",
        "warmup": {"steps": 7, "optim": {"lr": 3e-4}}, "align": {"steps": 5, "optim": {"lr": 1e-3}},
        "codebook": {"steps": 3}, "finetune": {"steps": 9, "optim": {"lr": 2e-4}}})


def test_the_schedule_control_trains_di2s_action_stages_with_their_steps_and_lrs() -> None:
    di2, ctrl = _pipe("di2"), _pipe("rgb_di2_schedule")
    runs = {r.name: r for r in pipeline.stage_runs(ctrl)}
    assert list(runs) == ["warmup", "finetune"]  # align and codebook train only the DCM and the codebook
    for stage, run in runs.items():
        assert run.config.train == di2.train_of(stage)  # the same steps, lr, warm-up, decay, batch, seed
    assert runs["finetune"].config.init_from == str(runs["warmup"].model)  # fine-tuned from its warm-up
    assert sum(r.config.train.steps for r in runs.values()) == 7 + 9  # DI²'s action-loss steps, no more
    assert [r.config.train.optim.lr for r in runs.values()] == [3e-4, 2e-4]
    assert not VARIANTS["rgb_di2_schedule"].depth_branch  # no depth slot


def test_the_controls_share_no_stage_with_di2() -> None:
    for v in DEPTH_CONTROLS:
        assert not any(pipeline.same_stage_training("di2", v, s) for s in pipeline.stages_of(v))
    assert pipeline.stages_of("di2_shuffled_depth") == pipeline.stages_of("di2_mean_depth") == \
        pipeline.stages_of("di2")


def test_the_schedule_control_trains_through_the_warmup_and_finetune(data: Path, tmp_path: Path) -> None:
    from di2_trl.checkpoint import read_header
    from di2_trl.recipes.train_stage import run_stage

    pre = run_stage(tiny_run(data, tmp_path / "pre", train={"steps": 1}))
    out = {}
    for stage in ("warmup", "finetune"):
        cfg = tiny_run(data, tmp_path / stage, stage=stage, variant="rgb_di2_schedule", init_from=str(pre),
                       use_cache=False, train={"steps": 2})
        out[stage] = run_stage(cfg)
        pre = out[stage]
    header = read_header(out["finetune"])
    assert header["variant"] == "rgb_di2_schedule"
    from di2_trl.io import read_json
    assert read_json(out["finetune"].parent / "summary.json", "summary")["steps"] == 2


# ------------------------------------------------------------------------------------------ the share and CI
TASK = "goal/open_drawer"


def _outcomes(flags: list[int]) -> dict[tuple[str, int], bool]:
    return {(TASK, i): bool(f) for i, f in enumerate(flags)}


def test_share_is_the_ratio_of_the_two_gains() -> None:
    ref = _outcomes([0, 0, 0, 0, 0, 0, 0, 0, 1, 0])  # 10 %
    di2 = _outcomes([1, 1, 1, 1, 1, 1, 1, 1, 1, 0])  # 90 %: gain 80 pts
    ctl = _outcomes([1, 1, 1, 1, 0, 0, 0, 0, 1, 0])  # 50 %: keeps 40 pts
    got = crossed_share([(ctl, di2, ref)], n_boot=200)
    assert got["kept"] == pytest.approx(0.4) and got["gain"] == pytest.approx(0.8)
    assert got["share"] == pytest.approx(0.5)
    # the ratio under each replicate's one draw, computed by hand from the same draws
    _, state_w = crossed_weights(1, [TASK] * 10, n_boot=200, seed=0)
    num = torch.tensor([float(ctl[k]) - float(ref[k]) for k in sorted(ctl)], dtype=torch.float64)
    den = torch.tensor([float(di2[k]) - float(ref[k]) for k in sorted(ctl)], dtype=torch.float64)
    assert ((state_w @ den) > 0).all() and got["undefined"] == 0.0
    want = torch.quantile((state_w @ num) / (state_w @ den), torch.tensor([0.025, 0.975], dtype=torch.float64))
    assert got["ci95"] == pytest.approx(want.tolist())
    assert got["ci95"][0] < 0.5 < got["ci95"][1]


def test_share_is_one_or_zero_with_a_degenerate_interval_and_undefined_without_a_gain() -> None:
    ref = _outcomes([0, 0, 0, 0])
    di2 = _outcomes([1, 1, 1, 1])  # every replicate draws a gain of 100 pts
    keeps_all = crossed_share([(di2, di2, ref)] * 2, n_boot=300)
    assert keeps_all["share"] == 1.0 and keeps_all["ci95"] == pytest.approx([1.0, 1.0])  # no replicate with gain ≤ 0
    keeps_none = crossed_share([(ref, di2, ref)] * 2, n_boot=300)
    assert keeps_none["share"] == 0.0 and keeps_none["ci95"] == pytest.approx([0.0, 0.0])
    # one trial of four carries DI²'s gain: a replicate without it has no gain, so the interval is undefined
    lone = crossed_share([(di2, _outcomes([1, 0, 0, 0]), ref)], n_boot=300)
    assert lone["ci95"] is None and 0 < lone["undefined"] < 1


def test_share_refuses_other_trials() -> None:
    with pytest.raises(ValueError, match="not the same initial states"):
        crossed_share([(_outcomes([1, 0]), _outcomes([1, 0, 1]), _outcomes([0, 0]))])


def _result(variant: str, flags: list[int], modality: str = "rgb", seed: int = 0) -> EvalResults:
    from di2_trl import envs

    seeds = list(envs.get_task(TASK).eval_seeds)
    eps = [Episode(TASK, i, seeds[i], bool(s), 10, float(s), failure="" if s else "timeout")
           for i, s in enumerate(flags)]
    return EvalResults(variant, modality, f"ck/{variant}/{seed}", episodes=eps,
                       meta={"trials": len(flags), "seed": seed}, source=f"seed{seed}/eval/{modality}/{variant}")


def test_the_report_rows_state_the_share_and_both_verdicts() -> None:
    from di2_trl.study.controls_report import control_claims, controls_md

    ref, di2, ctl = [0] * 6 + [1] * 4 + [0] * 10, [1] * 14 + [0] * 6, [1] * 9 + [0] * 11
    tables = [{"rgb": {"rgb": _result("rgb", ref), "di2": _result("di2", di2),
                       "di2_shuffled_depth": _result("di2_shuffled_depth", ctl)}, "rgbd": {}}]
    cc = control_claims(tables)
    row = cc["di2_shuffled_depth"]["rows"]["rgb"]
    assert row["share"] == pytest.approx((0.45 - 0.2) / (0.7 - 0.2))
    assert row["method_beats_control"]["difference"] == pytest.approx(0.25)
    assert cc["di2_shuffled_depth"]["rows"]["rgbd"] is None  # not evaluated with real depth: not measured
    text = "\n".join(controls_md(cc))
    assert "| DI² (shuffled depth) | RGB only | 45.0 | +25.0 | +50.0 | 0.50 " in text
    assert "crossed bootstrap of the ratio" in text
    tables[0]["rgb"]["rgb"] = _result("rgb", ref[:10])  # another trial count: refused, naming both
    with pytest.raises(ValueError, match="evaluated on different trials"):
        control_claims(tables)


# ------------------------------------------------------------------------------------------------ power config
def test_power_config_gives_the_headline_methods_more_trials_and_seeds() -> None:
    from di2_trl.study.config import DEFAULT_METHODS, HEADLINE, ReproduceConfig, seed_configs, trials_of

    assert set(HEADLINE) == {"rgb", "di2", *DEPTH_CONTROLS}
    assert not set(DEPTH_CONTROLS) & set(DEFAULT_METHODS)  # the controls run when named (methods: [] = the paper's)
    with pytest.raises(ValueError, match=r"headline methods run 50 trials × 5 seeds and \['cmkd'.*cross_group=shared"):
        ReproduceConfig(seeds=3, headline_seeds=5, headline_trials=50)
    every = [*DEFAULT_METHODS, *DEPTH_CONTROLS]
    cfg = ReproduceConfig(seeds=3, headline_seeds=5, headline_trials=50, cross_group="shared", methods=every)
    assert [trials_of(cfg, m) for m in ("rgb", "di2", "di2_mean_depth", "mm_prompt")] == [50, 50, 50, 20]
    subs = seed_configs(cfg)
    assert [s.seed for s in subs] == [0, 1, 2, 3, 4]
    assert all(s.methods == every for s in subs[:3])  # every method at the first three seeds
    assert all(set(s.methods) == set(HEADLINE) for s in subs[3:])  # the headline methods alone at the last two
    # the headline group alone needs no cross_group: no claim crosses the groups
    ReproduceConfig(headline_trials=50, headline_seeds=5, methods=list(HEADLINE))
    with pytest.raises(ValueError, match="di2_mean_depth's constant is the mean cached depth feature"):
        ReproduceConfig(methods=["di2", "di2_mean_depth"], random_shift={"front": 3})
    with pytest.raises(ValueError, match="headline_trials must be 0"):
        ReproduceConfig(trials=20, headline_trials=10, methods=list(HEADLINE))


def test_the_plan_prices_each_method_at_its_own_trials() -> None:
    from di2_trl.study.config import ReproduceConfig
    from di2_trl.study.phases import EVAL, study_phases

    cfg = ReproduceConfig(tasks=["goal/open_drawer"], seeds=1, headline_seeds=2, headline_trials=50,
                          cross_group="shared", methods=["di2", "rgb", "mm_prompt", "di2_shuffled_depth"])
    episodes = {p.name: p.work[0].episodes for p in study_phases(cfg) if p.kind == EVAL and "/eval/" in p.name}
    assert episodes["seed0/eval/rgb/di2"] == episodes["seed1/eval/rgbd/di2_shuffled_depth"] == 50
    assert episodes["seed0/eval/rgb/mm_prompt"] == 20
    assert "seed1/eval/rgb/mm_prompt" not in episodes  # the second seed runs the headline methods alone


def test_a_cross_group_claim_uses_the_shared_trials_only_when_asked() -> None:
    from di2_trl.study.seeds_report import pooled_compare

    di2 = [1] * 15 + [0] * 5 + [1] * 30
    tables = [{"rgb": {"di2": _result("di2", di2, seed=s), "mm_prompt": _result("mm_prompt", [0] * 20, seed=s)},
               "rgbd": {}} for s in (0, 1)]
    tables.append({"rgb": {"di2": _result("di2", di2, seed=2)}, "rgbd": {}})  # a headline-only seed
    with pytest.raises(ValueError, match="evaluated on different trials"):
        pooled_compare(tables[:2], "rgb:di2", "rgb:mm_prompt")
    got = pooled_compare(tables, "rgb:di2", "rgb:mm_prompt", shared=True)
    assert got["shared_trials"] == 20 and got["shared_seeds"] == 2 and got["n"] == 40
    assert got["difference"] == pytest.approx(0.75)  # the first 20 states: 15 of 20 against 0


def test_a_powered_seed_report_shows_every_run_on_the_states_all_ran(tmp_path) -> None:
    """The powered design's seed report: the headline methods ran 50 states per task, the others 20. report.md
    (its tables and charts compare runs side by side) cuts every run to the first 20; RESULTS.md keeps all 50."""
    from dataclasses import replace

    from di2_trl.io import atomic_write_json
    from di2_trl.study.config import ReproduceConfig
    from di2_trl.study.runs import write_report

    cfg = ReproduceConfig(tasks=[TASK], headline_trials=50, cross_group="shared", methods=["rgb", "di2", "mm_prompt"],
                          out_dir=str(tmp_path))
    env = {"env": {"placement": "layout", "layout_jitter": 0.03, "layout_yaw_jitter": 0.25, "max_steps": 0},
           "max_steps": None}
    runs = [_result("rgb", [1] * 10 + [0] * 40), _result("di2", [1] * 30 + [0] * 20), _result("mm_prompt", [0] * 20)]
    runs = [replace(r, meta={**r.meta, **env}) for r in runs]
    atomic_write_json(tmp_path / "timing.json", {"phases": {}, "runs": 1, "total_s": 0.0})
    results = write_report(cfg, runs, {"actions": {}, "closed_loop": {}, "features": None, "noise": None})
    report = (tmp_path / "report.md").read_text()
    assert "cut to the initial states all ran: the first 20 per task" in report
    assert "50.0 (10/20)" in report and "100.0 (20/20)" in report  # RGB-RF's and DI²'s first 20 states
    assert "(10/50)" in results.read_text() and "(30/50)" in results.read_text()  # RESULTS.md: all 50


def test_the_pooled_report_of_the_powered_design_is_written(tmp_path) -> None:
    """Five seeds: every method at the first three (headline methods at 50 states, the rest at 20), the headline
    methods alone at the last two; the pooled claims and the top RESULTS.md build from them."""
    from di2_trl.study.config import ReproduceConfig
    from di2_trl.study.seeds_report import pooled_claims, seeds_markdown

    cfg = ReproduceConfig(tasks=[TASK], seeds=3, headline_trials=50, headline_seeds=5, cross_group="shared",
                          methods=["rgb", "di2", "mm_prompt", *DEPTH_CONTROLS], out_dir=str(tmp_path))
    per_seed = []
    for s in range(5):
        runs = [_result("rgb", [1] * (10 + s) + [0] * (40 - s), seed=s), _result("di2", [1] * 30 + [0] * 20, seed=s),
                _result("di2", [1] * 28 + [0] * 22, "rgbd", seed=s),
                *(_result(c, [1] * 20 + [0] * 30, seed=s) for c in DEPTH_CONTROLS),
                *(_result(c, [1] * 20 + [0] * 30, "rgbd", seed=s) for c in DEPTH_CONTROLS[:2])]
        if s < 3:
            runs.append(_result("mm_prompt", [1] * 5 + [0] * 15, seed=s))
        per_seed.append(runs)
    from di2_trl.evaluation.analysis_actions import error_label

    # the action errors: the first three seeds only (the headline-only seeds train no ablation, so run none)
    errors = {error_label("di2", "pred"): [[0.1, 0.2]] * 4, error_label("di2_no_dac", "pred"): [[0.3, 0.4]] * 4}
    ana = [{"actions": {"per_step": errors} if s < 3 else {}, "closed_loop": {}, "features": None, "noise": None}
           for s in range(5)]
    cl = pooled_claims(per_seed, ana, 0.05, list(range(20, 50)), shared=True)
    head = cl["di2_beats_rgb_rf"]
    assert head["n"] == 250 and len(head["per_seed"]) == 5
    codebook = cl["codebook_lowers_action_error"]
    assert codebook["episodes_lower"] == 12 and codebook["reduction"] == pytest.approx(1 - 0.15 / 0.35)
    timing = {"phases": {}, "total_s": 60.0}
    text = seeds_markdown(cfg, list(range(5)), per_seed, cl, [timing] * 5, timing,
                          {"cpus": 2, "platform": "linux", "python": "3.11", "date": "2026-12-24"})
    assert "| MM Prompt | 25.0 (5/20)" in text and "Wall time 6.0 min" in text
    assert "`di2 reproduce --scale small --seeds 3 headline_trials=50 headline_seeds=5` (5 seeds;" in text
    assert "DI² (shuffled depth)" in text
