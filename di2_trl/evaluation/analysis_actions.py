"""Action-prediction error (the paper's Fig. 4): on held-out demonstration episodes, the per-timestep
Euclidean distance between the actions a model predicts from *predicted* depth (DCM alone; DCM + DAC)
and those it predicts from *real* depth, as a plot over the episode timeline and one number each.

Actions are the 7-D policy output with the gripper as its continuous value ``2·sigmoid(logit) − 1``
(the executed ±1 gripper would make the distance jump by 2 on a single flip).
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import torch
from tqdm import tqdm

from di2_trl import keys
from di2_trl.evaluation.analysis_replay import (
    check_dataset_env,
    codebook_bypass_chain,
    episode_frames,
    heldout_episodes,
    load_completion_checkpoint,
    replay,
    training_split,
)
from di2_trl.io import atomic_write_json, atomic_write_text
from di2_trl.media import save_figure
from di2_trl.policies import VARIANTS

_ACT = [keys.POSE, keys.GRIPPER_LOGIT]


def continuous_action(td: Any) -> torch.Tensor:
    return torch.cat([td.get(keys.POSE), 2 * torch.sigmoid(td.get(keys.GRIPPER_LOGIT)) - 1], -1).float()


def error_label(variant: str, kind: str) -> str:
    """The name of a model's error curve: ``kind`` "pred" (its RGB-only path) or "bypass" (codebook bypassed),
    from the variant's parts (:data:`di2_trl.policies.VARIANTS`): its completion module and its codebook."""
    spec = VARIANTS.get(variant)
    module = "MLP" if spec is not None and spec.components.get("dcm") == "mlp" else "DCM"
    if kind == "bypass":
        return f"{variant}: {module} alone (codebook bypassed)"
    if spec is None or not spec.completion:
        return variant
    return f"{variant}: {module} {'+ DAC' if spec.codebook else 'alone'}"


def action_error(checkpoints: Sequence[str | Path], dataset: str | Path, out_dir: str | Path, *,
                 episodes: Sequence[int] | None = None, max_episodes: int = 10, progress: bool = True,
                 trust_code: bool = False) -> dict[str, Any]:
    """Write ``action_error.json``, ``action_error.md`` and ``action_error.png`` into ``out_dir``.
    ``trust_code``: import the components the checkpoints' configs name by import path."""
    from di2_trl.data.storage import open_dataset

    if not checkpoints:
        raise ValueError("give at least one checkpoint to the action-prediction error")
    ds = open_dataset(dataset, verify="auto")
    models, headers = [], []
    for ck in checkpoints:  # every input is checked before anything is computed or written
        chains, header = load_completion_checkpoint(ck, "the action-prediction error", trust_code=trust_code)
        check_dataset_env(ds, header, Path(ck))
        models.append((Path(ck), chains))
        headers.append(header)
    splits = [training_split(h, str(ck)) for h, (ck, _) in zip(headers, models, strict=True)] if not episodes else []
    if len({s.key for s in splits}) > 1:
        raise ValueError(f"the checkpoints were trained with different validation splits "
                         f"{sorted({s.key for s in splits})} (val_fraction, split_seed); "
                         "pass --episodes to choose the held-out episodes")
    idx = heldout_episodes(ds, episodes, max_episodes, splits[0] if splits else None)
    curves: dict[str, list[torch.Tensor]] = {}
    variants = [c.variant for _, c in models]
    for ck, chains in models:
        # two checkpoints of one variant (e.g. two seeds) are told apart by their directory name
        tag = f" [{ck.name}]" if variants.count(chains.variant) > 1 else ""
        runs = {"real": chains.deploy_rgbd, "pred": chains.deploy}
        bypass = codebook_bypass_chain(chains)
        if bypass is not None:
            runs["bypass"] = bypass
        for e in tqdm(idx, desc=f"actions {chains.variant}", unit="ep", disable=not progress):
            ep, instruction = episode_frames(ds, e)
            out = replay(runs, ep, instruction, {k: _ACT for k in runs})
            real = continuous_action(out["real"])
            for kind in [k for k in runs if k != "real"]:
                err = (continuous_action(out[kind]) - real).norm(dim=-1)
                curves.setdefault(error_label(chains.variant, kind) + tag, []).append(err)
    summary = {
        name: {"mean": float(torch.cat(v).mean()), "median": float(torch.cat(v).median()),
               "final_step_mean": float(torch.stack([c[-1] for c in v]).mean()), "steps": int(sum(map(len, v)))}
        for name, v in curves.items()
    }
    result = {
        "dataset": str(dataset),
        "checkpoints": [str(c) for c, _ in models],
        "episodes": idx,
        "metric": "Euclidean distance between 7-D actions (gripper 2*sigmoid-1) from predicted vs real depth",
        "summary": summary,
        "per_step": {name: [c.tolist() for c in v] for name, v in curves.items()},
    }
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    plot_error_curves(curves, out / "action_error.png")
    atomic_write_json(out / "action_error.json", result)
    lines = ["# Action-prediction error: predicted depth vs real depth", "",
             f"Held-out demonstration episodes {idx} of `{dataset}`; lower is better.", "",
             "| model | mean | median | at the last step | steps |", "|---|---|---|---|---|"]
    lines += [f"| {n} | {s['mean']:.4f} | {s['median']:.4f} | {s['final_step_mean']:.4f} | {s['steps']} |"
              for n, s in summary.items()]
    lines += ["", "![action error](action_error.png)", ""]
    atomic_write_text(out / "action_error.md", "\n".join(lines))
    return result


def plot_error_curves(curves: dict[str, list[torch.Tensor]], path: Path,
                      title: str = "Action-prediction error on held-out demonstrations",
                      xlabel: str = "step of the episode") -> None:
    """Mean ± std of each model's per-step error over its episodes (episodes of unequal length: NaN-padded)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    fig, ax = plt.subplots(figsize=(7, 3.8))
    for name, v in curves.items():
        length = max(len(c) for c in v)
        padded = np.full((len(v), length), np.nan)
        for i, c in enumerate(v):
            padded[i, : len(c)] = c.numpy()
        mean, std = np.nanmean(padded, 0), np.nanstd(padded, 0)
        t = np.arange(length)
        ax.plot(t, mean, label=f"{name} (mean {np.nanmean(padded):.3g})")
        ax.fill_between(t, mean - std, mean + std, alpha=0.2)
    ax.set_xlabel(xlabel)
    ax.set_ylabel("‖a(pred. depth) − a(real depth)‖")
    ax.set_title(title)
    ax.legend(fontsize=7)
    fig.tight_layout()
    save_figure(fig, path)
