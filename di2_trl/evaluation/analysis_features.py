"""Depth-feature fidelity on held-out demonstrations: how close the depth tokens predicted from RGB
are to the tokens of real depth (MSE and cosine, per camera; before and after the codebook) beside
two predictors that ignore the frame (the mean real token, another frame's real tokens), the parts of
the completion's error (bias, spread, correlation with the real tokens), and how the codebook is used
(histogram of chosen codes, perplexity, unused codes)."""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import torch
import torch.nn.functional as F
from tqdm import tqdm

from di2_trl import keys
from di2_trl.evaluation.analysis_replay import (
    check_dataset_env,
    episode_frames,
    heldout_episodes,
    load_completion_checkpoint,
    replay,
    training_split,
)
from di2_trl.io import atomic_write_json, atomic_write_text
from di2_trl.media import save_figure


def _usage(idx: torch.Tensor, n: int) -> dict[str, Any]:
    counts = torch.bincount(idx.flatten(), minlength=n)
    p = counts.float() / max(1, int(counts.sum()))
    ent = float(-(p[p > 0] * p[p > 0].log()).sum())
    return {"counts": counts.tolist(), "perplexity": math.exp(ent), "used_codes": int((counts > 0).sum()),
            "unused_fraction": float((counts == 0).float().mean())}


def _pair(a: torch.Tensor, b: torch.Tensor) -> dict[str, float]:
    a, b = a.float(), b.float()
    return {"mse": float(F.mse_loss(a, b)), "cosine": float(F.cosine_similarity(a, b, dim=-1).mean())}


def shuffled_frames(n: int, seed: int = 0) -> torch.Tensor:
    """A random permutation of ``n`` frames without fixed points (for ``n`` > 1): a random cyclic order,
    each frame mapped to the next one in it."""
    order = torch.randperm(n, generator=torch.Generator().manual_seed(seed))
    perm = torch.empty_like(order)
    perm[order] = order.roll(-1)
    return perm


def trivial_baselines(real: torch.Tensor, seed: int = 0) -> dict[str, dict[str, float]]:
    """What a predictor that never looks at the frame scores against the real tokens ``[F, k, D]``: the
    mean real token of each slot (over these frames) and the real tokens of another frame (a fixed random
    derangement: no frame is paired with itself). A DCM is only informative where it beats both."""
    perm = shuffled_frames(real.shape[0], seed)
    mean = real.float().mean(0, keepdim=True).expand_as(real)
    return {"baseline_mean_real_vs_real": _pair(mean, real), "baseline_shuffled_frame_vs_real": _pair(real[perm], real)}


def error_parts(pred: torch.Tensor, real: torch.Tensor) -> dict[str, float]:
    """Split the MSE of predicted tokens ``[F, k, D]`` against the real ones into the parts that say why
    it is what it is: ``mse = bias_sq + pred_var + real_var - 2 cov``, with each slot's mean over the
    frames removed from each side (``real_var`` is the mean-real-token predictor's MSE).
    ``corr`` is the pooled correlation of the two frame-dependent parts, ``skill`` is ``1 - mse /
    real_var`` (above 0: better than the mean token) and ``rescaled_mse`` what the best single scale of
    the prediction's frame-dependent part, about the real mean, would reach (``real_var (1 - corr²)``):
    a prediction that correlates with the real tokens but spreads too widely scores well there."""
    p, r = pred.float(), real.float()
    dp, dr = p - p.mean(0, keepdim=True), r - r.mean(0, keepdim=True)
    bias_sq = float(((p.mean(0) - r.mean(0)) ** 2).mean())
    pv, rv, cov = float((dp**2).mean()), float((dr**2).mean()), float((dp * dr).mean())
    corr = cov / math.sqrt(pv * rv) if pv > 0 and rv > 0 else 0.0
    return {"bias_sq": bias_sq, "pred_var": pv, "real_var": rv, "cov": cov, "corr": corr,
            "skill": 1.0 - float(F.mse_loss(p, r)) / rv if rv > 0 else 0.0,
            "rescaled_mse": rv * (1.0 - corr**2)}


def feature_fidelity(checkpoint: str | Path, dataset: str | Path, out_dir: str | Path, *,
                     episodes: Sequence[int] | None = None, max_episodes: int = 10, progress: bool = True,
                     trust_code: bool = False) -> dict[str, Any]:
    """Write ``features.json``, ``features.md`` and ``features.png`` into ``out_dir``.
    ``trust_code``: import the components the checkpoint's config names by import path."""
    from di2_trl.data.storage import open_dataset

    ds = open_dataset(dataset, verify="auto")
    chains, header = load_completion_checkpoint(checkpoint, "the depth-feature fidelity", trust_code=trust_code)
    check_dataset_env(ds, header, Path(checkpoint))
    split = None if episodes else training_split(header, str(checkpoint))
    idx = heldout_episodes(ds, episodes, max_episodes, split)
    cams = list(chains.cfg.cameras)
    has_cb = chains.spec.codebook
    rec_real = [keys.depth_tokens(c) for c in cams]
    rec_pred = [keys.depth_pred_tokens(c) for c in cams]
    if has_cb:
        rec_real += [keys.depth_q_tokens(c) for c in cams] + [keys.codebook_index(c) for c in cams]
        rec_pred += [keys.depth_q_tokens(c) for c in cams] + [keys.codebook_index(c) for c in cams]
    runs = {"real": chains.deploy_rgbd, "pred": chains.deploy}
    acc: dict[str, dict[str, list[torch.Tensor]]] = {"real": {}, "pred": {}}
    for e in tqdm(idx, desc="features", unit="ep", disable=not progress):
        ep, instruction = episode_frames(ds, e)
        out = replay(runs, ep, instruction, {"real": rec_real, "pred": rec_pred})
        for name, keys_ in (("real", rec_real), ("pred", rec_pred)):
            for k in keys_:
                acc[name].setdefault(k, []).append(out[name].get(k))
    cat = {n: {k: torch.cat(v) for k, v in d.items()} for n, d in acc.items()}
    per_cam: dict[str, Any] = {}
    for c in cams:
        real = cat["real"][keys.depth_tokens(c)]
        pred = cat["pred"][keys.depth_pred_tokens(c)]
        entry = {"dcm_vs_real": _pair(pred, real), **trivial_baselines(real),
                 "dcm_error_parts": error_parts(pred, real)}
        if has_cb:
            entry["quantised_pred_vs_quantised_real"] = _pair(cat["pred"][keys.depth_q_tokens(c)],
                                                              cat["real"][keys.depth_q_tokens(c)])
            entry["quantised_pred_vs_real"] = _pair(cat["pred"][keys.depth_q_tokens(c)], real)
            entry["code_agreement"] = float((cat["pred"][keys.codebook_index(c)]
                                             == cat["real"][keys.codebook_index(c)]).float().mean())
        per_cam[c] = entry
    result: dict[str, Any] = {"dataset": str(dataset), "checkpoint": str(checkpoint), "variant": chains.variant,
                              "episodes": idx, "frames": int(sum(ds.episode_bounds()[1][i] for i in idx)),
                              "per_camera": per_cam}
    if has_cb:
        n = chains.cfg.codebook.num_codes
        result["codebook"] = {
            "num_codes": n,
            "real_depth": _usage(torch.cat([cat["real"][keys.codebook_index(c)] for c in cams]), n),
            "predicted_depth": _usage(torch.cat([cat["pred"][keys.codebook_index(c)] for c in cams]), n),
        }
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    _plot(result, out / "features.png")
    atomic_write_json(out / "features.json", result)
    atomic_write_text(out / "features.md", _markdown(result))
    return result


def _markdown(r: dict[str, Any]) -> str:
    lines = [f"# Depth-feature fidelity — {r['variant']}", "",
             f"`{r['checkpoint']}` on held-out episodes {r['episodes']} of `{r['dataset']}` ({r['frames']} frames).",
             "", "| camera | comparison | MSE | cosine |", "|---|---|---|---|"]
    for cam, e in r["per_camera"].items():
        for name, v in e.items():
            if isinstance(v, dict) and "mse" in v:
                lines.append(f"| {cam} | {name.replace('_', ' ')} | {v['mse']:.4g} | {v['cosine']:.4f} |")
        if "code_agreement" in e:
            lines.append(f"| {cam} | same codeword for predicted and real depth | – | {e['code_agreement']:.3f} |")
    lines += ["", "The DCM's error in parts (`mse = bias² + prediction variance + real variance − 2 cov`; skill = "
              "1 − MSE / the mean token's MSE; rescaled: the best single scale of the prediction's spread):", "",
              "| camera | bias² | prediction variance | real variance | correlation | skill | rescaled MSE |",
              "|---|---|---|---|---|---|---|"]
    for cam, e in r["per_camera"].items():
        d = e["dcm_error_parts"]
        lines.append(f"| {cam} | {d['bias_sq']:.3g} | {d['pred_var']:.3g} | {d['real_var']:.3g} | {d['corr']:.3f} | "
                     f"{d['skill']:.3f} | {d['rescaled_mse']:.3g} |")
    if "codebook" in r:
        cb = r["codebook"]
        lines += ["", f"Codebook ({cb['num_codes']} codes):", "", "| depth | perplexity | codes used | unused |",
                  "|---|---|---|---|"]
        for name in ("real_depth", "predicted_depth"):
            u = cb[name]
            lines.append(f"| {name.replace('_', ' ')} | {u['perplexity']:.1f} | {u['used_codes']} | "
                         f"{100 * u['unused_fraction']:.1f}% |")
    lines += ["", "![features](features.png)", ""]
    return "\n".join(lines)


def _plot(r: dict[str, Any], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    has_cb = "codebook" in r
    fig, axes = plt.subplots(1, 2 if has_cb else 1, figsize=(11 if has_cb else 5, 3.8), squeeze=False)
    ax = axes[0, 0]
    cams = list(r["per_camera"])
    comps = [k for k, v in r["per_camera"][cams[0]].items() if isinstance(v, dict) and "cosine" in v]
    width = 0.8 / len(comps)
    for i, comp in enumerate(comps):
        vals = [r["per_camera"][c][comp]["cosine"] for c in cams]
        ax.bar(np.arange(len(cams)) + (i - (len(comps) - 1) / 2) * width, vals, width, label=comp.replace("_", " "))
    ax.set_xticks(np.arange(len(cams)), cams)
    ax.set_ylabel("cosine similarity")
    ax.set_ylim(min(0.0, ax.get_ylim()[0]), 1.0)
    ax.set_title("predicted vs real depth tokens")
    ax.legend(fontsize=7)
    if has_cb:
        ax = axes[0, 1]
        cb = r["codebook"]
        real = np.array(cb["real_depth"]["counts"], float)
        pred = np.array(cb["predicted_depth"]["counts"], float)
        order = np.argsort(-real, kind="stable")
        x = np.arange(len(real))
        ax.bar(x, real[order] / max(1, real.sum()), 1.0, alpha=0.6,
               label=f"real depth (perplexity {cb['real_depth']['perplexity']:.1f})")
        ax.bar(x, pred[order] / max(1, pred.sum()), 1.0, alpha=0.6,
               label=f"predicted (perplexity {cb['predicted_depth']['perplexity']:.1f})")
        ax.set_xlabel("codeword (sorted by use on real depth)")
        ax.set_ylabel("share of tokens")
        ax.set_title("codebook usage")
        ax.legend(fontsize=7)
    fig.tight_layout()
    save_figure(fig, path)
