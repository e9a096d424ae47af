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
    read_header,
    save_checkpoint,
)
from di2_trl.config import ConfigError, load_yaml, save_yaml
from di2_trl.data.manifest import MANIFEST
from di2_trl.data.windows import WindowConfig
from di2_trl.io import atomic_dir, read_json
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
    proprio_range,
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
    ModelPlan,
    check_init_code,
    effective_model_config,
    init_weights,
    model_plan,
    read_state,
    resolve_checkpoint,
)
from di2_trl.resources import set_torch_threads
from di2_trl.stages import get_stage
from di2_trl.train import TrainConfig
from di2_trl.train.average import WeightAverage
from di2_trl.train.config import OptimConfig, resolve_device
from di2_trl.train.distributed import DistInfo, barrier, data_parallel, init_distributed  # noqa: F401 - re-exported
from di2_trl.train.logging import make_logger
from di2_trl.train.loop import RunState
from di2_trl.train.rundir import own_run_dir  # noqa: F401 - re-exported
from di2_trl.views import check_same_front_view


# ------------------------------------------------------------------------------------------ model
@dataclasses.dataclass
class StageModel:
    """The stage's chains (the frozen ViT among their modules) and where their weights came from."""

    chains: PolicyChains
    init_from: Path | None  # the checkpoint the weights came from (None: fresh, pre-training)
    init_modules: list[str]  # the modules loaded from it; the others start fresh
    # the run's own model.* keys merged over init_from's config (recipes.weights.model_plan)
    applied: dict[str, Any] = dataclasses.field(default_factory=dict)


def data_bounds(cfg: RunConfig, model_cfg: ModelConfig) -> ModelConfig:
    """``model_cfg`` with the head's normalisation bounds filled from the datasets' statistics: the pose
    (``head.normalize``) and the proprioception (``head.proprio_normalize``) of a fresh head; a head from
    ``init_from`` was trained on what it was trained on, so asking it to normalise is refused."""
    head = model_cfg.head
    fills = [("normalize", "pose", "action", lambda: pose_range(cfg))] if head.normalize and not head.pose_low else []
    if head.use_proprio and head.proprio_normalize and not head.proprio_low:
        fills.append(("proprio_normalize", "proprio", "proprio",
                      lambda: proprio_range(cfg, head.proprio_select, head.proprio_dim)))
    for key, name, what, bounds in fills:
        if cfg.init_from:
            raise ConfigError(f"head.{key}: the head of init_from = '{cfg.init_from}' was trained on unnormalised "
                              f"{what}; normalise a fresh head (pre-training with init_from='')")
        low, high = bounds()
        model_cfg = model_cfg.replace(head={**model_cfg.head.to_dict(), f"{name}_low": low, f"{name}_high": high})
    return model_cfg


def stage_model(cfg: RunConfig, *, trust_code: bool = False) -> StageModel:
    """Build the stage's chains of ``cfg.variant`` and load ``init_from`` (and ``teacher_from``'s depth branch).

    The model config is the init checkpoint's, with the run's own ``model.*`` keys merged in and then
    ``model_overrides`` (``cfg.model`` without one; :func:`~di2_trl.recipes.weights.model_plan`): a key the
    checkpoint's weights cannot take (a width or shape of a loaded module) is a ``ConfigError`` naming it, a swapped
    component (``components.<slot>``) keeps its own weights. Import paths
    among the components that come from the ``init_from`` checkpoint are imported only with ``trust_code``;
    those of the run's own ``model`` / ``model_overrides`` always are. The training chain fuses the stage's
    depth source (:func:`di2_trl.policies.stage_train_depth`: warm-up, real depth) and starts from the cached
    ViT features with ``use_cache``; the ViT is a module of the chains either way."""
    set_torch_threads(cfg.train.num_threads)  # 0: one per free core (di2_trl.resources.torch_threads)
    plan = model_plan(cfg)
    model_cfg = plan.config
    model_cfg = data_bounds(cfg, model_cfg)  # head.normalize / head.proprio_normalize: from the datasets
    check_init_code(cfg, model_cfg, trust_code, user_slots={k.split(".", 1)[1] for k in plan.applied
                                                            if k.startswith("components.")})
    check_config(cfg, model_cfg)
    init = resolve_checkpoint(cfg.init_from) if cfg.init_from else None
    torch.manual_seed(cfg.train.seed)  # fresh modules start the same on every rank and every run
    # every import path left is the user's own (the run config) or was allowed by check_init_code
    chains = build_policy(cfg.variant, model_cfg, from_cache=cfg.use_cache,
                          train_depth=stage_train_depth(cfg.stage, cfg.variant), trust_code=True)
    try:
        loaded = init_weights(chains, init, exclude=plan.fresh) if init is not None else []
        if cfg.teacher_from:
            init_weights(chains, resolve_checkpoint(cfg.teacher_from, "teacher_from"), only={"proj_depth"})
    except ValueError as err:
        if not plan.applied:
            raise
        raise refused_model_keys(cfg, plan, err) from err
    return StageModel(chains, init, loaded, plan.applied)


def _first_lines(text: str, n: int = 6) -> str:
    lines = text.splitlines()
    return "\n".join(lines[:n] + ([f"  ... and {len(lines) - n} more"] if len(lines) > n else []))


def refused_model_keys(cfg: RunConfig, plan: ModelPlan, err: ValueError) -> ConfigError:
    """The error of a run whose own ``model.*`` keys (``plan.applied``) the ``init_from`` weights cannot take: each
    key is tried alone over the checkpoint's config, and those whose model cannot load them are named, with the
    loader's list of the tensors at fault (all of them when no key alone fails)."""
    culprits: dict[str, str] = {}
    for key in plan.applied:
        alone = model_plan(cfg, keys=[key])
        chains = build_policy(cfg.variant, alone.config, from_cache=cfg.use_cache,
                              train_depth=stage_train_depth(cfg.stage, cfg.variant), trust_code=True)
        try:
            init_weights(chains, resolve_checkpoint(cfg.init_from), exclude=alone.fresh)
            if cfg.teacher_from:
                init_weights(chains, resolve_checkpoint(cfg.teacher_from, "teacher_from"), only={"proj_depth"})
        except ValueError as one:
            culprits[key] = _first_lines(str(one))
    named = culprits or {", model.".join(plan.applied): _first_lines(str(err))}
    lines = [f"model.{key} = {plan.applied.get(key, '...')!r}: the weights of init_from = '{cfg.init_from}' cannot "
             f"take it ({reason})" for key, reason in named.items()]
    return ConfigError("\n".join(lines) + "\n(drop the key, or train a fresh model with init_from='')")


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
    if cfg.teacher_from and not VARIANTS[cfg.variant].teacher:
        raise ConfigError(f"teacher_from = '{cfg.teacher_from}': variant '{cfg.variant}' distils from no teacher "
                          "(cmkd and crd do); drop the key")
    check_window_keys(cfg)
    check_schedule_keys(cfg.train)


def check_schedule_keys(train: TrainConfig) -> None:
    """``train.optim.min_lr_ratio`` and ``cosine_steps`` are the cosine's floor and horizon: with another schedule
    they would change nothing."""
    o = train.optim
    for key in ("min_lr_ratio", "cosine_steps"):
        if getattr(o, key) and o.schedule != "cosine":
            raise ConfigError(f"train.optim.{key} = {getattr(o, key)} belongs to the cosine schedule, but "
                              f"train.optim.schedule = {o.schedule!r}: set schedule=cosine or drop the key")


# window keys that act on the images of a batch (recipes/data.make_data, di2_trl.data.windows.make_window_buffer):
# with use_cache the batches carry the cached features instead, and they would change nothing
_IMAGE_ONLY = ("depth_noise", "depth_preprocess", "rgb_float", "depth")


def check_window_keys(cfg: RunConfig) -> None:
    """Refuse the ``window.*`` keys a training run would not apply (issue #33: every key applied or refused)."""
    w, default = cfg.window, WindowConfig()
    if not w.instruction:
        raise ConfigError("window.instruction = false: every policy reads its instruction (the text encoder); "
                          "drop the key")
    if w.batch_size != default.batch_size and w.batch_size != cfg.train.batch_size:
        raise ConfigError(f"window.batch_size = {w.batch_size}: a training run batches train.batch_size = "
                          f"{cfg.train.batch_size} windows; set train.batch_size instead")
    if cfg.use_cache:
        changed = [f"window.{k} = {getattr(w, k)!r}" for k in _IMAGE_ONLY if getattr(w, k) != getattr(default, k)]
        if changed:
            raise ConfigError(f"{', '.join(changed)}: acts on the images of a batch, but use_cache=true trains on "
                              "the cached ViT features; set use_cache=false to train on images")
    elif not w.depth and VARIANTS[cfg.variant].depth_branch:
        raise ConfigError(f"window.depth = false: variant '{cfg.variant}' reads depth")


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
        "model_applied": model.applied,  # the run's model.* keys applied over init_from's config
        "trained_modules": sorted(stage_modules(model.chains, cfg.stage)),
        "frozen_parts": stage_frozen_parts(model.chains, cfg.stage),  # frozen inside them (the LM side)
        "image_size": image_size(ds),
        "split": data.split,
        "run_config": cfg.to_dict(),
    }


def stage_run_state(cfg: RunConfig, model: StageModel, data: RunData, loss: StageLoss,
                    optimizer: torch.optim.Optimizer, scheduler: torch.optim.lr_scheduler.LRScheduler,
                    dist: DistInfo, resume: bool, *, average: WeightAverage | None = None) -> RunState:
    """What the stage's step checkpoints hold (:func:`di2_trl.train.loop.save_step_checkpoint`): the chains'
    weights + ``run.yaml``, and — in the verified train state — the sampler of every rank and the loss's own
    parameters (CRD's projections); with ``average`` (``train.ema_decay``), the averaged weights as the checkpoint's
    and the live ones in the train state. Rank 0 checks a resumed run's config and writes ``run.yaml``."""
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
                    load_loss_state=(lambda d, s: restore_loss_state(loss, d, s)) if own else None,
                    average=average)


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


# ------------------------------------------------------------------------------------- checks
def check_weight_decay(cfg: RunConfig, params: list[nn.Parameter], chains: PolicyChains) -> None:
    """Refuse ``train.optim`` decay keys set away from their defaults where :func:`make_optimizer` decays nothing:
    Adam (no decay), or ``decay: release`` at a stage that trains none of the parameters it decays."""
    o, default = cfg.train.optim, OptimConfig()
    changed = [f"train.optim.{k} = {getattr(o, k)!r}" for k in ("weight_decay", "decay")
               if getattr(o, k) != getattr(default, k)]
    if not changed:
        return
    if o.name != "adamw":
        raise ConfigError(f"{', '.join(changed)}: optimiser '{o.name}' decays no weight; use train.optim.name=adamw")
    ids = {id(p) for p in decayed_parameters(chains)}
    if o.decay == "release" and not any(id(p) in ids for p in params) and o.weight_decay != default.weight_decay:
        raise ConfigError(f"train.optim.weight_decay = {o.weight_decay}: stage '{cfg.stage}' trains none of the "
                          "parameters optim.decay=release decays (the fusion's cross-attention weights); set "
                          "train.optim.decay=all or drop the key")


def check_front_views(cfg: RunConfig, init_from: Path | None) -> str:
    """The one front-camera framing of the run's datasets (their manifests' ``env``) and of the ``init_from``
    checkpoint (its ``extra["env"]``); a mix is refused naming each (records without one are "v1")."""
    records: dict[str, Any] = {}
    for d in cfg.datasets:
        manifest = Path(d) / MANIFEST
        if manifest.is_file():  # a missing one is reported when the dataset is opened
            records[f"dataset {d}"] = read_json(manifest, "dataset manifest").get("env")
    if init_from is not None and records:
        records[f"init_from {init_from}"] = (read_header(init_from).get("extra") or {}).get("env")
    return check_same_front_view(records, f"the '{cfg.stage}' run")


def stage_average(chains: PolicyChains, stage: str, decay: float) -> WeightAverage | None:
    """The exponential moving average of the parameters of the modules ``stage`` trains (``train.ema_decay``;
    None when 0). The modules it does not train keep their weights, so averaging them would change nothing."""
    if not decay:
        return None
    return WeightAverage({name: chains.modules[name] for name in stage_modules(chains, stage)}, decay)
