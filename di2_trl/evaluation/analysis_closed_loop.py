"""Closed-loop action error: along the policy's *own* rollouts with RGB-only deployment, the per-step
distance between the action it executes (the DCM path: predicted depth, through the codebook where it
has one) and the action its real-depth path would take at the same state (the env's depth render through
the depth branch). The open-loop version (:mod:`di2_trl.evaluation.analysis_actions`) replays
demonstrations; here the errors compound along the trajectories the DCM path itself produces.

Both paths run at every step with their own rolling history: the executed one in ``("history", ...)``,
the real-depth one in ``("history_real", ...)`` (a second primer), so the real-depth path sees the same
frames as the executed one but never acts. The env renders depth (``rgbd``); the executed chain reads
no depth key (the deployment contract), only the shadow does.
"""

from __future__ import annotations

import contextlib
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase, TensorDictSequential
from torchrl.envs import TensorDictPrimer
from tqdm import tqdm

from di2_trl import keys
from di2_trl.evaluation.analysis_actions import continuous_action, error_label, plot_error_curves
from di2_trl.evaluation.analysis_replay import COMPLETION_VARIANTS
from di2_trl.evaluation.loading import check_checkpoint, load_for_eval, make_env_config
from di2_trl.evaluation.rollout import collect_episodes, traj_task
from di2_trl.io import atomic_write_json, atomic_write_text

SHADOW = "history_real"  # the real-depth path's rolling window, beside the executed path's keys.HISTORY
SHADOW_FEATURES, SHADOW_LEN = (SHADOW, keys.HISTORY_FEATURES[1]), (SHADOW, keys.HISTORY_LEN[1])
EXECUTED = ("closed_loop", "executed")  # [7]: the executed path's action, gripper 2·sigmoid − 1
REAL_DEPTH = ("closed_loop", "real_depth")  # [7]: the real-depth path's action at the same state


class ShadowedPolicy(TensorDictModuleBase):
    """Acts with ``executed`` (RGB-only deployment chain) and runs ``shadow`` (the real-depth chain) beside it
    on the same observation, each with its own rolling window; writes the action, both windows under
    ``"next"`` and both continuous actions (``EXECUTED``, ``REAL_DEPTH``)."""

    def __init__(self, executed: TensorDictSequential, shadow: TensorDictSequential) -> None:
        super().__init__()
        self.executed, self.shadow = executed, shadow
        ins = [*executed.in_keys, *shadow.in_keys, SHADOW_FEATURES, SHADOW_LEN]
        self.in_keys = list(dict.fromkeys(k for k in ins if not (isinstance(k, tuple) and k[0] == "next")))
        self.out_keys = [keys.ACTION, EXECUTED, REAL_DEPTH, ("next", *keys.HISTORY_FEATURES),
                         ("next", *keys.HISTORY_LEN), ("next", *SHADOW_FEATURES), ("next", *SHADOW_LEN)]

    @torch.no_grad()
    def forward(self, td: TensorDictBase) -> TensorDictBase:
        shape = td.batch_size  # a ParallelEnv of VectorEnvs gives [workers, envs]: the chains take one batch dim
        flat = td.reshape(-1) if len(shape) > 1 else td
        act = self.executed(flat.copy())
        real_in = flat.copy()
        real_in.set(keys.HISTORY_FEATURES, flat.get(SHADOW_FEATURES))
        real_in.set(keys.HISTORY_LEN, flat.get(SHADOW_LEN))
        real = self.shadow(real_in)
        out = {keys.ACTION: act.get(keys.ACTION), EXECUTED: continuous_action(act), REAL_DEPTH: continuous_action(real),
               ("next", *keys.HISTORY_FEATURES): act.get(("next", *keys.HISTORY_FEATURES)),
               ("next", *keys.HISTORY_LEN): act.get(("next", *keys.HISTORY_LEN)),
               ("next", *SHADOW_FEATURES): real.get(("next", *keys.HISTORY_FEATURES)),
               ("next", *SHADOW_LEN): real.get(("next", *keys.HISTORY_LEN))}
        for k, v in out.items():
            td.set(k, v.reshape(*shape, *v.shape[1:]) if len(shape) > 1 else v)
        return td


def shadowed_primer(primer: TensorDictPrimer) -> TensorDictPrimer:
    """The deployment chain's history primer with a second, identical window under ``SHADOW``."""
    spec = primer.primers.clone()
    spec[SHADOW] = spec[keys.HISTORY].clone()
    return TensorDictPrimer(spec, default_value=0.0)


def closed_loop_action_error(checkpoints: Sequence[str | Path], tasks: Sequence[str], out_dir: str | Path, *,
                             trials: int = 5, workers: int = 1, envs_per_worker: int = 1,
                             max_steps: int | None = None, progress: bool = True,
                             trust_code: bool = False) -> dict[str, Any]:
    """Roll out every checkpoint (DI² or an ablation with a depth-completion module) with RGB-only input from
    the first ``trials`` evaluation initial states of each task; write ``closed_loop.{json,md,png}`` into
    ``out_dir``. ``trust_code``: import the components the checkpoints' configs name by import path."""
    from di2_trl import envs
    from di2_trl.evaluation.runner import resolve_tasks

    if not checkpoints:
        raise ValueError("give at least one checkpoint to the closed-loop action error")
    tasks = resolve_tasks(tasks)
    specs = {t: envs.get_task(t) for t in tasks}
    if not 1 <= trials <= min(len(s.eval_seeds) for s in specs.values()):
        raise ValueError(f"trials must be in [1, {min(len(s.eval_seeds) for s in specs.values())}], got {trials}")
    loaded = []
    for ck in checkpoints:  # every input is checked before anything runs or is written
        variant = check_checkpoint(ck, "rgbd")["variant"]
        if variant not in COMPLETION_VARIANTS:
            raise ValueError(f"{ck}: variant '{variant}' predicts no depth; the closed-loop action error needs "
                             f"one of {list(COMPLETION_VARIANTS)}")
        loaded.append(load_for_eval(ck, "rgbd", trust_code=trust_code))
    items = [(t, specs[t].eval_seeds[i]) for t in tasks for i in range(trials)]
    variants = [lp.variant for lp in loaded]
    curves: dict[str, list[torch.Tensor]] = {}
    episodes: dict[str, list[dict[str, Any]]] = {}
    for lp in loaded:
        name = error_label(lp.variant, "pred") + (f" [{lp.path.name}]" if variants.count(lp.variant) > 1 else "")
        env_cfg = make_env_config(lp.env, max_steps=max_steps, cameras=tuple(lp.chains.cfg.cameras),
                                  source=str(lp.path))
        limit = env_cfg.max_steps or max(specs[t].max_steps for t in tasks)
        policy = ShadowedPolicy(lp.chains.deploy, lp.chains.deploy_rgbd)
        runs = collect_episodes(items, shadowed_primer(lp.chains.make_tensordict_primer()), policy,
                                env_cfg=env_cfg.to_dict(), max_steps=limit, modality="rgbd", depth_noise=0.0,
                                noise_seed=0, workers=workers, backend="parallel_env", envs_per_worker=envs_per_worker)
        got: dict[tuple[str, int], tuple[torch.Tensor, bool]] = {}
        with contextlib.closing(runs):
            for traj in tqdm(runs, total=len(items), desc=f"closed loop {lp.variant}", unit="ep", disable=not progress):
                err = (traj.get(EXECUTED) - traj.get(REAL_DEPTH)).norm(dim=-1)
                success = bool(traj.get(("next", keys.SUCCESS))[-1].item())
                got[(traj_task(traj), int(traj.get(keys.INIT_SEED)[0]))] = (err, success)
        # in the order of items (task, initial state), whatever order the workers finished them in
        curves[name] = [got[it][0] for it in items]
        episodes[name] = [{"task": t, "init_seed": s, "steps": len(got[(t, s)][0]), "success": got[(t, s)][1]}
                          for t, s in items]
    summary = {
        name: {"mean": float(torch.cat(v).mean()), "median": float(torch.cat(v).median()),
               "final_step_mean": float(torch.stack([c[-1] for c in v]).mean()), "steps": int(sum(map(len, v))),
               "episode_means": [float(c.mean()) for c in v],
               "successes": sum(e["success"] for e in episodes[name]), "episodes": len(v)}
        for name, v in curves.items()
    }
    result = {"checkpoints": [str(lp.path) for lp in loaded], "tasks": tasks, "trials": trials,
              "metric": "Euclidean distance between 7-D actions (gripper 2*sigmoid-1) of the executed RGB-only "
                        "path and the real-depth path, along the executed path's own rollouts",
              "summary": summary, "episodes": episodes,
              "per_step": {name: [c.tolist() for c in v] for name, v in curves.items()}}
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    plot_error_curves(curves, out / "closed_loop.png", title="Closed-loop action error along the policy's own rollouts",
          xlabel="step of the rollout")
    atomic_write_json(out / "closed_loop.json", result)
    lines = ["# Closed-loop action error: the executed RGB-only path vs the real-depth path", "",
             f"Rollouts from the first {trials} evaluation initial states of {', '.join(f'`{t}`' for t in tasks)}, "
             "RGB-only deployment (the env renders depth for the real-depth path only); lower is better.", "",
             "| model | mean | median | at the last step | steps | successes |", "|---|---|---|---|---|---|"]
    lines += [f"| {n} | {s['mean']:.4f} | {s['median']:.4f} | {s['final_step_mean']:.4f} | {s['steps']} | "
              f"{s['successes']}/{s['episodes']} |" for n, s in summary.items()]
    lines += ["", "![closed-loop action error](closed_loop.png)", ""]
    atomic_write_text(out / "closed_loop.md", "\n".join(lines))
    return result
