"""The analyses: action-prediction error, depth-feature fidelity, depth-noise robustness, videos."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch

from di2_trl import keys
from di2_trl.checkpoint import save_checkpoint
from di2_trl.data.storage import episode_to_steps, write_dataset
from di2_trl.data.synthetic import synthetic_cameras, synthetic_rollout
from di2_trl.data.windows import split_episodes
from di2_trl.evaluation.analysis_actions import action_error
from di2_trl.evaluation.analysis_features import feature_fidelity
from di2_trl.evaluation.analysis_noise import noise_sweep, parse_checkpoint_spec, robustness
from di2_trl.evaluation.results import Episode, EvalResults
from di2_trl.evaluation.runner import EvalConfig
from di2_trl.evaluation.video import rollout_frames, tokens_pca_images
from di2_trl.modules.config import tiny_config
from di2_trl.policies import build_policy
from tests._di2_batch import open_gates

ENV = {"height": 16, "width": 16}


def _dataset(root: Path, env: dict | None, n: int = 3, length: int = 5) -> Path:
    eps = []
    for k in range(n):
        steps, final = episode_to_steps(synthetic_rollout(length, size=16, seed=k), list(keys.CAMERAS), task_index=0)
        eps.append((steps, final, {"task_index": 0, "attempt": k, "init_seed": k, "success": True}))
    extra = {"env": env} if env is not None else {}
    table = [{"index": 0, "name": "spatial/x", "instruction": "put the bowl behind the plate", "discarded": 0}]
    write_dataset(root, eps, tasks=table, cameras=synthetic_cameras(16), extra=extra)
    return root


@pytest.fixture(scope="module")
def setup(tmp_path_factory):
    root = tmp_path_factory.mktemp("analysis")
    torch.manual_seed(0)
    cks = {}
    for v in ("di2", "di2_no_dac", "rgb", "di2_gt"):
        ch = build_policy(v, tiny_config())
        open_gates(ch)  # a random init has closed gates: actions would ignore the depth tokens
        cks[v] = save_checkpoint(root / v, ch, extra={"env": ENV})
    return root, cks, _dataset(root / "ds", ENV)


def test_action_error_curves_and_summary(setup, tmp_path):
    _, cks, ds = setup
    r = action_error([cks["di2"], cks["di2_no_dac"]], ds, tmp_path / "out", episodes=[0, 2], progress=False)
    assert set(r["summary"]) == {"di2: DCM + DAC", "di2: DCM alone (codebook bypassed)", "di2_no_dac: DCM alone"}
    for s in r["summary"].values():
        assert s["steps"] == 10 and s["mean"] > 0
    assert all(len(c) == 5 for v in r["per_step"].values() for c in v)
    assert (tmp_path / "out" / "action_error.png").stat().st_size > 1000
    assert json.loads((tmp_path / "out" / "action_error.json").read_text())["episodes"] == [0, 2]
    assert "| di2: DCM + DAC |" in (tmp_path / "out" / "action_error.md").read_text()


def test_feature_fidelity_numbers_and_codebook(setup, tmp_path):
    _, cks, ds = setup
    r = feature_fidelity(cks["di2"], ds, tmp_path / "f", episodes=[1], progress=False)
    cfg = tiny_config()
    for cam in keys.CAMERAS:
        e = r["per_camera"][cam]
        assert e["dcm_vs_real"]["mse"] > 0 and -1 <= e["dcm_vs_real"]["cosine"] <= 1
        assert {"baseline_mean_real_vs_real", "baseline_shuffled_frame_vs_real"} <= set(e)
        parts = e["dcm_error_parts"]
        assert parts["real_var"] == pytest.approx(e["baseline_mean_real_vs_real"]["mse"], rel=1e-5)
        assert e["dcm_vs_real"]["mse"] == pytest.approx(
            parts["bias_sq"] + parts["pred_var"] + parts["real_var"] - 2 * parts["cov"], rel=1e-4)
        assert 0 <= e["code_agreement"] <= 1
    cb = r["codebook"]
    assert sum(cb["real_depth"]["counts"]) == 5 * len(keys.CAMERAS) * cfg.perceiver.latents
    assert 1 <= cb["real_depth"]["perplexity"] <= cfg.codebook.num_codes
    assert (tmp_path / "f" / "features.png").stat().st_size > 1000
    assert "| front | " in (tmp_path / "f" / "features.md").read_text().split("The DCM's error in parts")[1]
    r2 = feature_fidelity(cks["di2_no_dac"], ds, tmp_path / "g", episodes=[1], progress=False)
    assert "codebook" not in r2 and "code_agreement" not in r2["per_camera"]["front"]


def test_trivial_baselines_by_hand():
    from di2_trl.evaluation.analysis_features import shuffled_frames, trivial_baselines

    real = torch.tensor([[[1.0, 0.0]], [[0.0, 1.0]], [[1.0, 1.0]]])  # 3 frames, 1 token, 2 dims
    b = trivial_baselines(real, seed=0)
    # the mean token is (2/3, 2/3): squared errors (1/9 + 4/9), (4/9 + 1/9), (1/9 + 1/9) over 6 entries
    assert b["baseline_mean_real_vs_real"]["mse"] == pytest.approx((5 + 5 + 2) / 9 / 6)
    cos = [2 / 3 / (2**0.5 * 2 / 3 * 1.0), 2 / 3 / (2**0.5 * 2 / 3), 4 / 3 / (2**0.5 * 2 / 3 * 2**0.5)]
    assert b["baseline_mean_real_vs_real"]["cosine"] == pytest.approx(sum(cos) / 3)
    perm = shuffled_frames(3, seed=0)
    assert sorted(perm.tolist()) == [0, 1, 2] and all(perm[i] != i for i in range(3))  # another frame, always
    want = float(((real[perm] - real) ** 2).mean())
    assert b["baseline_shuffled_frame_vs_real"]["mse"] == pytest.approx(want)


def test_error_parts_by_hand():
    from di2_trl.evaluation.analysis_features import error_parts

    real = torch.tensor([[[1.0, 0.0]], [[0.0, 1.0]], [[1.0, 1.0]]])  # 3 frames, 1 token, 2 dims
    pred = torch.tensor([[[3.0, 0.0]], [[1.0, 2.0]], [[2.0, 1.0]]])
    d = error_parts(pred, real)
    # means: real (2/3, 2/3), pred (2, 1) -> bias² ((4/3)² + (1/3)²) / 2 = 17/18
    assert d["bias_sq"] == pytest.approx(17 / 18)
    # centred real: (1/3, -2/3), (-2/3, 1/3), (1/3, 1/3); centred pred: (1, -1), (-1, 1), (0, 0)
    assert d["real_var"] == pytest.approx((1 + 4 + 4 + 1 + 1 + 1) / 9 / 6)
    assert d["pred_var"] == pytest.approx(4 / 6)
    assert d["cov"] == pytest.approx((1 / 3 + 2 / 3 + 2 / 3 + 1 / 3) / 6)
    mse = float(((pred - real) ** 2).mean())
    assert mse == pytest.approx(d["bias_sq"] + d["pred_var"] + d["real_var"] - 2 * d["cov"])
    assert d["corr"] == pytest.approx(d["cov"] / (d["pred_var"] * d["real_var"]) ** 0.5)
    assert d["skill"] == pytest.approx(1 - mse / d["real_var"])
    assert d["rescaled_mse"] == pytest.approx(d["real_var"] - d["cov"] ** 2 / d["pred_var"])
    # a prediction that is the real tokens, shifted and spread twice as wide: skill below 0, yet corr 1
    far = error_parts(2 * (real - real.mean(0)) + real.mean(0) + 0.5, real)
    assert far["corr"] == pytest.approx(1.0) and far["skill"] < 0 and far["rescaled_mse"] == pytest.approx(0, abs=1e-7)


def test_analyses_refuse_bad_input_before_writing(setup, tmp_path):
    root, cks, ds = setup
    with pytest.raises(ValueError, match="predicts no depth"):
        action_error([cks["rgb"]], ds, tmp_path / "a", progress=False)
    other = _dataset(tmp_path / "other", {"height": 16, "width": 16, "substeps": 5}, n=1)
    with pytest.raises(ValueError, match="(?s)another env config.*substeps: dataset 5 != checkpoint 10"):
        action_error([cks["di2"]], other, tmp_path / "b", progress=False)
    bare = _dataset(tmp_path / "bare", None, n=1)
    with pytest.raises(ValueError, match="records no env config"):
        feature_fidelity(cks["di2"], bare, tmp_path / "c", progress=False)
    with pytest.raises(ValueError, match="out of range"):
        feature_fidelity(cks["di2"], ds, tmp_path / "d", episodes=[7], progress=False)
    assert [n for n in "abcd" if (tmp_path / n).exists()] == []


def _res(variant, modality, noise, k, n=10):
    eps = [Episode(task="spatial/t", init_index=i, init_seed=i, success=i < k, steps=5, ret=0.0) for i in range(n)]
    return EvalResults(variant=variant, modality=modality, checkpoint=variant, depth_noise=noise, episodes=eps)


def test_robustness_plot_and_table(tmp_path):
    runs = [_res("rgbd", "rgbd", 0.0, 8), _res("rgbd", "rgbd", 1.0, 5), _res("rgbd", "rgbd", 2.0, 2),
            _res("di2", "rgb", 0.0, 7)]
    table = robustness(runs, tmp_path)
    assert [p["severity"] for p in table["RGB-D-RF (rgbd)"]] == [0.0, 1.0, 2.0]
    md = (tmp_path / "noise.md").read_text()
    assert "| DI² (rgb) | 70.0" in md and md.count("70.0") == 3  # flat across the severities
    assert (tmp_path / "noise.png").stat().st_size > 1000
    with pytest.raises(ValueError, match="same depth-noise severity"):
        robustness([_res("rgbd", "rgbd", 1.0, 1), _res("rgbd", "rgbd", 1.0, 2)], tmp_path)


def test_noise_sweep_runs_real_evaluations(setup, tmp_path):
    _, cks, _ = setup
    cfg = EvalConfig(trials=1, max_steps=2, progress=False)
    table = noise_sweep([cks["di2_gt"], cks["di2"]], ["spatial/bowl_behind_plate"], [0.0, 1.0], tmp_path, cfg)
    assert len(table["Ours* (real depth) (rgbd)"]) == 2 and len(table["DI² (rgb)"]) == 1
    assert (tmp_path / "di2_gt_di2_gt" / "rgbd_s1" / "results.json").is_file()
    assert parse_checkpoint_spec("a/b@rgbd") == (Path("a/b"), "rgbd")
    with pytest.raises(ValueError, match="after '@'"):
        parse_checkpoint_spec("a@depth")


def test_noise_sweep_copies_the_runs_without_noise_from_the_tables_evaluations(setup, tmp_path):
    """Severity 0 (and the RGB run) are the main evaluation's first states: copied, not run again. The copied
    record is edited first, so a sweep that re-ran the episode would not report it."""
    from di2_trl.evaluation.runner import evaluate

    _, cks, _ = setup
    cfg = EvalConfig(trials=2, max_steps=2, progress=False)
    task = "spatial/bowl_behind_plate"
    main = {"rgbd": tmp_path / "eval_rgbd", "rgb": tmp_path / "eval_rgb"}
    evaluate(cks["di2_gt"], [task], main["rgbd"], cfg.replace(modality="rgbd"))
    evaluate(cks["di2"], [task], main["rgb"], cfg)
    for d in main.values():
        rec = d / "episodes" / "spatial__bowl_behind_plate__00.json"
        ep = json.loads(rec.read_text())
        rec.write_text(json.dumps({**ep, "success": True, "steps": 1, "ret": 1.0, "failure": ""}))
    reuse = {str(cks["di2_gt"]): main["rgbd"], str(cks["di2"]): main["rgb"]}
    out = tmp_path / "noise"
    table = noise_sweep([cks["di2_gt"], cks["di2"]], [task], [0.0, 1.0], out, cfg.replace(trials=1), reuse)
    s0, s1 = table["Ours* (real depth) (rgbd)"]
    assert (s0["successes"], s0["trials"]) == (1, 1)  # the edited record: copied
    assert table["DI² (rgb)"][0]["successes"] == 1
    copied = json.loads((out / "di2_gt_di2_gt" / "rgbd_s0" / "episodes" / "spatial__bowl_behind_plate__00.json")
                        .read_text())
    assert copied["steps"] == 1
    assert not (out / "di2_gt_di2_gt" / "rgbd_s0" / "episodes" / "spatial__bowl_behind_plate__01.json").exists()
    assert json.loads((out / "di2_gt_di2_gt" / "rgbd_s1" / "episodes" /
                       "spatial__bowl_behind_plate__00.json").read_text())["steps"] == 2  # with noise: run


def test_reuse_from_refuses_another_evaluation(setup, tmp_path):
    from di2_trl.evaluation.runner import evaluate

    _, cks, _ = setup
    cfg = EvalConfig(trials=1, max_steps=2, progress=False)
    task = "spatial/bowl_behind_plate"
    evaluate(cks["di2"], [task], tmp_path / "a", cfg)
    with pytest.raises(ValueError, match=r"reuse_from: .*a holds another evaluation \(differs in weights_sha256"):
        evaluate(cks["di2_no_dac"], [task], tmp_path / "b", cfg.replace(reuse_from=[str(tmp_path / "a")]))
    with pytest.raises(ValueError, match="differs in max_steps: 2 != 1"):
        evaluate(cks["di2"], [task], tmp_path / "c", cfg.replace(max_steps=1, reuse_from=[str(tmp_path / "a")]))
    with pytest.raises(FileNotFoundError, match=r"reuse_from: .*nowhere holds no run.json"):
        evaluate(cks["di2"], [task], tmp_path / "d", cfg.replace(reuse_from=[str(tmp_path / "nowhere")]))


def test_video_frames_show_rgb_depth_and_token_pca():
    n, k, d = 4, 9, 8
    traj = synthetic_rollout(n, size=16, seed=0)
    for cam in keys.CAMERAS:
        traj.set(keys.depth_q_tokens(cam), torch.randn(n, k, d))
    ep = Episode(task="spatial/t", init_index=3, init_seed=0, success=True, steps=n, ret=1.0)
    tok = [keys.depth_q_tokens(c) for c in keys.CAMERAS]
    frames = rollout_frames(traj, ep, cams=list(keys.CAMERAS), token_keys=tok)
    assert len(frames) == n + 10
    h, w, _ = frames[0].shape
    assert w == 3 * 160 and h == 22 + 2 * 160  # RGB | depth | PCA per camera row, under a banner
    assert (frames[-1][0, 0] == [60, 180, 60]).all()  # success marked in green on the outcome frames
    imgs = tokens_pca_images([torch.randn(n, k, d)], 30)
    assert imgs[0].shape == (n, 30, 30, 3) and imgs[0].dtype.name == "uint8"


def test_cli_analyze(setup, tmp_path, capsys):
    from di2_trl.cli import main

    _, cks, ds = setup
    assert main(["analyze", "actions", str(cks["di2"]), "--data", str(ds), "--episodes", "0",
                 "--out", str(tmp_path / "o"), "--no-progress"]) == 0
    assert "mean action error" in capsys.readouterr().out
    assert main(["analyze", "features", str(cks["rgb"]), "--data", str(ds), "--out", str(tmp_path / "p")]) == 2
    assert "predicts no depth" in capsys.readouterr().err


def test_cli_analyze_refuses_import_paths_unless_trusted(setup, tmp_path, monkeypatch, capsys):
    from di2_trl.cli import main
    from tests.helpers.untrusted import MODULE, marker_module, with_components

    _, cks, ds = setup
    marker = marker_module(tmp_path / "code", monkeypatch)
    ck = with_components(cks["di2"], tmp_path / "ck", {"head": f"{MODULE}:head"})
    for analysis in ("actions", "features"):
        assert main(["analyze", analysis, str(ck), "--data", str(ds), "--episodes", "0",
                     "--out", str(tmp_path / analysis), "--no-progress"]) == 2
        err = capsys.readouterr().err
        assert f"components.head = '{MODULE}:head'" in err and "--trust-code" in err
    assert not marker.exists()
    for analysis in ("actions", "features"):
        assert main(["analyze", analysis, str(ck), "--data", str(ds), "--episodes", "0",
                     "--out", str(tmp_path / analysis), "--no-progress", "--trust-code"]) == 0
    assert marker.exists()
    assert main(["analyze", "noise-sweep", f"{ck}@rgb", "--suite", "spatial", "--task", "bowl_behind_plate",
                 "--trials", "1", "--max-steps", "2", "--out", str(tmp_path / "n"), "--no-progress"]) == 2
    assert f"components.head = '{MODULE}:head'" in capsys.readouterr().err


def test_heldout_split_comes_from_the_checkpoint(setup):
    from di2_trl.data.manifest import MANIFEST
    from di2_trl.data.storage import open_dataset
    from di2_trl.evaluation.analysis_replay import HeldOutSplit, heldout_episodes, training_split
    from di2_trl.io import sha256_file

    ds = open_dataset(setup[2])
    sha = sha256_file(ds.root / MANIFEST)
    rec = {"val_fraction": 0.34, "split_seed": 3, "dataset_sha256": sha, "heldout_episodes": [2]}
    split = training_split({"extra": {"split": rec}})
    assert split == HeldOutSplit(0.34, 3, sha, (2,))
    assert heldout_episodes(ds, None, 0, split) == [2]  # the recorded episodes of the dataset it was drawn from
    other = HeldOutSplit(0.34, 3, "0" * 64, (2,))  # another dataset: the same split function, fraction and seed
    assert heldout_episodes(ds, None, 0, other) == split_episodes(ds, 0.34, 3)[1]
    with pytest.raises(ValueError, match="unreadable extra"):
        training_split({"extra": {"split": {"val_fraction": "x"}}})


def test_heldout_split_of_an_old_checkpoint_falls_back_with_a_warning(setup):
    from di2_trl.data.storage import open_dataset
    from di2_trl.evaluation.analysis_replay import heldout_episodes, training_split

    ds = open_dataset(setup[2])
    header = {"extra": {"run_config": {"window": {"val_fraction": 0.34, "split_seed": 3}}}}
    with pytest.warns(FutureWarning, match="records no held-out split"):
        split = training_split(header)
    assert split.key == (0.34, 3)
    with pytest.warns(FutureWarning):
        assert training_split({"extra": {}}).key == (0.1, 0)
    assert len(heldout_episodes(ds, None, 0, split)) == 1
