"""What every stage recipe is made of: the run config, the stage's model with its weights, data, loss
wrapper, run directory and checkpoints. Data lives in ``recipes/data.py``, weight initialisation in
``recipes/weights.py``; the loop's helpers (optimiser, validation, logging, step checkpoints, resume) in
:mod:`di2_trl.train.loop`.

A recipe is ``main(cfg, resume, overwrite, *, trust_code) -> Path`` in ``recipes/<stage>.py`` and shows its
stage top to bottom: config → data → model and weights → trainable set → loss → optimiser → the loop →
save. :func:`run_stage` runs the recipe of ``cfg.stage``.
"""

from __future__ import annotations

import dataclasses
import shutil
from pathlib import Path
from typing import Any

import torch
from tensordict import TensorDictBase
from torch import nn

from di2_trl.checkpoint import (
    CheckpointError,
    load_into,
    save_checkpoint,
)
from di2_trl.config import ConfigError, load_yaml, save_yaml
from di2_trl.io import atomic_dir
from di2_trl.modules.config import ModelConfig
from di2_trl.objectives import LossConfig  # noqa: F401 - re-exported: the run config's loss section
from di2_trl.policies import (  # noqa: F401 - re-exported: the one list of stages and variants
    BASELINE_VARIANTS,
    DI2_STAGES,
    DI2_VARIANTS,
    STAGES,
    VARIANTS,
    VARIANTS_OF,
    PolicyChains,
    build_policy,
    decayed_parameters,
    set_trainable,
    stage_frozen_parts,
    stage_modules,
    stage_train_depth,
)

# re-exported: the pieces a recipe is made of
from di2_trl.recipes.data import (  # noqa: F401
    FeaturesToFloat,
    RunData,
    feature_cache,
    image_size,
    load_sampler_state,
    make_data,
    open_run_dataset,
    pose_range,
    sampler_state,
    val_batches,
)
from di2_trl.recipes.run_config import (  # noqa: F401 - re-exported: the run config
    CONFIG_DIR,
    RUN_YAML,
    RunConfig,
    Stage,
    default_config_path,
    load_run_config,
)
from di2_trl.recipes.weights import (  # noqa: F401
    MODEL_DIR,
    SHIPPED,
    SHIPPED_DIR,
    check_init_code,
    effective_model_config,
    init_weights,
    read_state,
    resolve_checkpoint,
)
from di2_trl.resources import set_torch_threads
from di2_trl.stages import get_stage
from di2_trl.train import TrainConfig
from di2_trl.train.config import resolve_device
from di2_trl.train.distributed import DistInfo, barrier, data_parallel, init_distributed  # noqa: F401 - re-exported
from di2_trl.train.logging import make_logger
from di2_trl.train.loop import RunState
from di2_trl.train.rundir import own_run_dir  # noqa: F401 - re-exported


# ------------------------------------------------------------------------------------------ model
@dataclasses.dataclass
class StageModel:
    """The stage's chains (the frozen ViT among their modules) and where their weights came from."""

    chains: PolicyChains
    init_from: Path | None  # the checkpoint the weights came from (None: fresh, pre-training)
    init_modules: list[str]  # the modules loaded from it; the others start fresh


def stage_model(cfg: RunConfig, *, trust_code: bool = False) -> StageModel:
    """Build the stage's chains of ``cfg.variant`` and load ``init_from`` (and ``teacher_from``'s depth branch).

    The model config is the init checkpoint's + ``model_overrides`` (``cfg.model`` without one). Import paths
    among the components that come from the ``init_from`` checkpoint are imported only with ``trust_code``;
    those of the run's own ``model`` / ``model_overrides`` always are. The training chain fuses the stage's
    depth source (:func:`di2_trl.policies.stage_train_depth`: warm-up, real depth) and starts from the cached
    ViT features with ``use_cache``; the ViT is a module of the chains either way."""
    set_torch_threads(cfg.train.num_threads)  # 0: one per free core (di2_trl.resources.torch_threads)
    model_cfg = effective_model_config(cfg)
    if model_cfg.head.normalize and not model_cfg.head.pose_low:
        if cfg.init_from:
            raise ConfigError(f"head.normalize: the head of init_from = '{cfg.init_from}' was trained without action "
                              "normalisation; normalise a fresh head (pre-training with init_from='')")
        low, high = pose_range(cfg)
        model_cfg = model_cfg.replace(head={**model_cfg.head.to_dict(), "pose_low": low, "pose_high": high})
    check_init_code(cfg, model_cfg, trust_code)
    check_config(cfg, model_cfg)
    init = resolve_checkpoint(cfg.init_from) if cfg.init_from else None
    torch.manual_seed(cfg.train.seed)  # fresh modules start the same on every rank and every run
    # every import path left is the user's own (the run config) or was allowed by check_init_code
    chains = build_policy(cfg.variant, model_cfg, from_cache=cfg.use_cache,
                          train_depth=stage_train_depth(cfg.stage, cfg.variant), trust_code=True)
    loaded = init_weights(chains, init) if init is not None else []
    if cfg.teacher_from:
        init_weights(chains, resolve_checkpoint(cfg.teacher_from, "teacher_from"), only={"proj_depth"})
    return StageModel(chains, init, loaded)


def stage_data(cfg: RunConfig, chains: PolicyChains, dist: DistInfo) -> RunData:
    """The run's dataset as training / held-out window buffers; with ``use_cache`` they read the frozen-ViT
    features (the dataset's cache for this ViT, built by rank 0 on first use; RGB only for pre-training)."""
    ds = open_run_dataset(cfg, dist)
    depth = get_stage(cfg.stage).depth_data
    features = (feature_cache(ds, chains.cfg, chains.modules["vit"], dist, cfg.cache_batch_size, depth=depth,
                              device=cfg.train.device, num_threads=cfg.train.num_threads) if cfg.use_cache else None)
    return make_data(cfg, ds, features, dist, action_chunk=int(getattr(chains.modules["head"], "chunk", 1)))


class StageLoss(nn.Module):
    """The stage's loss (which owns the training chain, :mod:`di2_trl.objectives`); ``train()``/``eval()``
    keep the modules the stage freezes in eval mode (no dropout, no codebook updates).

    Several ranks (``dist``, under ``torchrun``): the loss module runs inside ``DistributedDataParallel``
    (:func:`di2_trl.train.distributed.data_parallel`), which averages the gradients of the parameters the
    stage trains in ``backward()``; build it after ``set_trainable``. Validation (eval mode or no grad) calls
    the loss module directly. ``self.loss`` stays the unwrapped module: checkpoints and the loss's own state
    keep their keys."""

    def __init__(self, loss: nn.Module, chains: PolicyChains, stage: str, train: TrainConfig | None = None,
                 dist: DistInfo | None = None) -> None:
        super().__init__()
        self.loss = loss
        self.trainable = stage_modules(chains, stage)
        # names → modules, for the mode switch only (a plain dict: the loss owns them through its network)
        self._by_name: dict[str, nn.Module] = dict(chains.modules.items())
        # train.device / train.precision: the loss (and the chain it owns) lives on the device, every batch
        # is moved there (pinned first on CUDA), the forward runs under bf16 autocast if asked
        self.device = resolve_device(train.device if train is not None else "cpu")
        self.bf16 = train is not None and train.precision == "bf16"
        self.loss.to(self.device)
        for mod in self._by_name.values():  # the frozen modules too (the ViT of an image-fed chain)
            mod.to(self.device)
        # not a registered submodule: the state_dict keeps the loss's keys, with no "module." copy
        self._parallel: list[nn.Module] = [data_parallel(self.loss, dist or DistInfo())]

    def train(self, mode: bool = True) -> StageLoss:
        super().train(mode)  # reaches the chain through the loss's network
        for name, mod in self._by_name.items():
            if name not in self.trainable:
                mod.eval()
        return self

    def own_parameters(self) -> list[nn.Parameter]:
        """The loss's own parameters (CRD's projections), not the policy's."""
        return self.loss.own_parameters()

    def own_state_dict(self) -> dict[str, torch.Tensor]:
        return self.loss.own_state_dict()

    def load_own_state_dict(self, state: dict[str, torch.Tensor], source: str = "loss state") -> None:
        self.loss.load_own_state_dict(state, source)

    def forward(self, td: TensorDictBase) -> TensorDictBase:
        if self.device.type != "cpu":
            td = td.pin_memory().to(self.device, non_blocking=True)
        # a training step goes through DDP (its backward averages the gradients); validation does not
        run = self._parallel[0] if self.training and torch.is_grad_enabled() else self.loss
        with torch.autocast(self.device.type, dtype=torch.bfloat16, enabled=self.bf16):
            return run(td)


def check_config(cfg: RunConfig, model_cfg: ModelConfig) -> None:
    if cfg.window.window != model_cfg.head.window:
        raise ConfigError(f"window.window = {cfg.window.window} but the policy's history is "
                          f"model.head.window = {model_cfg.head.window}; they must be equal")
    if cfg.window.pad >= cfg.window.window:
        # a window would be padding only: no frame to learn from (and NaN in CRD's contrastive term)
        raise ConfigError(f"window.pad = {cfg.window.pad} must be < window.window = {cfg.window.window}")
    if cfg.use_cache and not model_cfg.vit.freeze:
        raise ConfigError("use_cache=true needs a frozen ViT (model.vit.freeze=true); "
                          "set use_cache=false to train the ViT on images")
    if VARIANTS[cfg.variant].teacher and not cfg.teacher_from:
        raise ConfigError(f"variant '{cfg.variant}' distils from a trained depth branch: set teacher_from to a "
                          "warm-up run (e.g. teacher_from=runs/di2/warmup)")


# ------------------------------------------------------------------------------------------- run
RESUME_MAY_CHANGE = ("train.steps", "train.ckpt_every", "train.val_every", "train.log_every", "train.logger",
                     "train.keep_checkpoints", "cache_batch_size")


def check_resume_config(cfg: RunConfig, out: Path, resume: bool) -> None:
    """Resuming continues the same run: only the length and the bookkeeping may change."""
    saved = out / RUN_YAML
    if not (resume and saved.is_file()):
        return
    old = load_yaml(RunConfig, saved)
    diff = [d for d in old.diff(cfg) if not d.startswith(RESUME_MAY_CHANGE)]
    if diff:
        raise ConfigError(f"{saved}: --resume with another config than the run's:\n  " + "\n  ".join(diff)
                          + "\n(use another out_dir, or drop --resume to start over)")


def checkpoint_extra(cfg: RunConfig, model: StageModel, data: RunData) -> dict[str, Any]:
    """What a checkpoint of this run records beside the weights (``checkpoint.json`` ``extra``)."""
    ds = data.dataset
    return {
        "stage": cfg.stage,
        "variant": cfg.variant,
        "env": data.env,
        "tasks": list(ds.task_names),
        "instructions": list(ds.instructions),
        "datasets": [str(Path(d)) for d in cfg.datasets],
        "init_from": str(model.init_from) if model.init_from is not None else "",
        "init_modules": model.init_modules,
        "trained_modules": sorted(stage_modules(model.chains, cfg.stage)),
        "frozen_parts": stage_frozen_parts(model.chains, cfg.stage),  # frozen inside them (the LM side)
        "image_size": image_size(ds),
        "split": data.split,
        "run_config": cfg.to_dict(),
    }


def stage_run_state(cfg: RunConfig, model: StageModel, data: RunData, loss: StageLoss,
                    optimizer: torch.optim.Optimizer, scheduler: torch.optim.lr_scheduler.LRScheduler,
                    dist: DistInfo, resume: bool) -> RunState:
    """What the stage's step checkpoints hold (:func:`di2_trl.train.loop.save_step_checkpoint`): the chains'
    weights + ``run.yaml``, and — in the verified train state — the sampler of every rank and the loss's own
    parameters (CRD's projections). Rank 0 checks a resumed run's config and writes ``run.yaml``."""
    out, chains, extra = Path(cfg.out_dir), model.chains, checkpoint_extra(cfg, model, data)

    def save_model(d: Path) -> None:
        save_checkpoint(d, chains, extra=extra)
        save_yaml(cfg, d / RUN_YAML)

    def load_model(d: Path) -> None:
        load_into(chains.modules, read_state(d), source=d, what=f"variant '{chains.variant}'")  # verified state

    own = bool(loss.own_state_dict())  # parameters (CRD's heads) or buffers (its memory bank)
    if dist.is_main:
        check_resume_config(cfg, out, resume)
        out.mkdir(parents=True, exist_ok=True)
        save_yaml(cfg, out / RUN_YAML)
    return RunState(out, optimizer, scheduler, save_model, load_model, dist, cfg.train.keep_checkpoints,
                    sampler_state=lambda: sampler_state(data.train),
                    load_sampler_state=lambda s: load_sampler_state(data.train, s),
                    loss_state=loss.own_state_dict if own else None,
                    load_loss_state=(lambda d, s: restore_loss_state(loss, d, s)) if own else None)


def run_name(cfg: RunConfig) -> str:
    return f"{cfg.stage}-{cfg.variant}"


def stage_logger(cfg: RunConfig, dist: DistInfo) -> Any:
    """The run's TorchRL logger (``<out_dir>/logs/<stage>-<variant>/``), on rank 0 only."""
    return make_logger(cfg.train.logger, Path(cfg.out_dir) / "logs", run_name(cfg)) if dist.is_main else None


def save_final(cfg: RunConfig, model: StageModel, data: RunData, summary: dict[str, Any], step: int,
               dist: DistInfo) -> Path:
    """``<out_dir>/model``: the run's final checkpoint (what the next stage starts from), its ``extra``
    with the run's summary and step count."""
    final = Path(cfg.out_dir) / MODEL_DIR
    if dist.is_main:
        if final.exists():
            shutil.rmtree(final)
        with atomic_dir(final) as tmp:
            save_checkpoint(tmp, model.chains, extra={**checkpoint_extra(cfg, model, data), "summary": summary,
                                                      "steps": step})
            save_yaml(cfg, tmp / RUN_YAML)
    barrier(dist)
    return final


def restore_loss_state(loss: StageLoss, d: Path, state: dict[str, torch.Tensor] | None) -> None:
    """Resume the loss's own state from step checkpoint ``d``: the ``loss/*`` tensors of its train state."""
    if not loss.own_state_dict():
        return
    if not state:
        raise CheckpointError(f"{d}: no state for the loss's own parameters ({sorted(loss.own_state_dict())}) in "
                              "its train state; cannot resume exactly")
    loss.load_own_state_dict(state, f"{d} (train state 'loss/*')")
