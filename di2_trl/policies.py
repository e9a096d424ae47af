"""Named policy variants built as ``TensorDictSequential`` chains from one :class:`ModelConfig`.

``build_policy(variant, cfg)`` returns :class:`PolicyChains`: a training chain on ``[B, T]``
windows, a deployment chain on ``[B]`` frames with the rolling history, and (where the variant can
use it) an RGB-D deployment chain. All chains share one set of components (``.modules``).
Components are resolved through a registry or an import path (``cfg.components``), so replacing
one (e.g. the DCM) is one line of config. An import path runs code named by the config, so it is only
imported with ``trust_code=True`` (:class:`UntrustedCodeError` otherwise); registry names always work.

The one selection rule (:func:`component_choice`): ``cfg.components[slot]`` when set, else the variant's
default (``VariantSpec.components``), else the slot's default (``text``: ``cfg.text.kind``; others: the
first registered name). What each slot's component must provide: :mod:`di2_trl.modules.contracts`.
"""

from __future__ import annotations

import dataclasses
import importlib
from collections.abc import Callable, Iterable, Mapping
from typing import Any, Literal

import torch
from tensordict.nn import TensorDictModuleBase, TensorDictSequential
from torch import nn

from di2_trl import keys
from di2_trl.modules.chunk_head import ChunkActionHead, ChunkEnsembleHead
from di2_trl.modules.cnn import cnn_component
from di2_trl.modules.codebook import DepthAwareCodebook, codebook_module
from di2_trl.modules.config import ModelConfig, component_args, component_target
from di2_trl.modules.contracts import SLOTS, check_component
from di2_trl.modules.dcm import DCM, MLPCompletion, dcm_module
from di2_trl.modules.depth_preprocess import depth_preprocess_module, rgb_preprocess_module
from di2_trl.modules.fusion import (
    RGB_ONLY,
    RGBD,
    GatedFusion,
    ModalityDropout,
    VisualTokens,
    VisualTokensModule,
    fusion_module,
)
from di2_trl.modules.head import (
    ActionHead,
    PoseNorm,
    RecurrentActionHead,
    TrainActionHead,
    head_input_module,
)
from di2_trl.modules.hf_vision import hf_component
from di2_trl.modules.perceiver import PerceiverResampler, perceiver_module
from di2_trl.modules.pool import make_pool, pool_step
from di2_trl.modules.proprio import proprio_module
from di2_trl.modules.text import make_text_encoder, text_module
from di2_trl.modules.vit import make_vit, vit_module
from di2_trl.stages import FLAG_PARTS, get_stage, stage_names

DepthSource = Literal["real", "pred", "q_real", "q_pred"] | None


@dataclasses.dataclass(frozen=True)
class PaperNumbers:
    """A method's success % in the paper (LIBERO, 50 trials per task); None where the paper has no such row."""

    rgb: float | None = None  # Table II, RGB-only input: the average over the suites
    rgb_suites: Mapping[str, float] = dataclasses.field(default_factory=dict)  # Table II per suite, where given
    rgbd: float | None = None  # Table I, RGB-D input (DI²'s: Ours*, its codebook fed real depth)
    ablation: float | None = None  # Table III
    ablation_row: str = ""  # Table III's name of the row


@dataclasses.dataclass(frozen=True)
class VariantSpec:
    """What a variant computes; ``train_depth``/``deploy_depth`` name the depth tokens fused. Its method facts
    (``label``, ``tables``, ``paper``) are what every report reads."""

    depth_branch: bool = False  # Proj_depth on real depth (training)
    completion: bool = False  # DCM (or its MLP ablation)
    codebook: bool = False
    train_depth: DepthSource = None
    deploy_depth: DepthSource = None  # the RGB-only deployment chain (None: RGB tokens only)
    rgbd_deploy_depth: DepthSource = None  # the RGB-D deployment chain (None: no such chain)
    dropout: bool = False
    prompts: bool = False
    teacher: bool = False  # depth branch used only as a distillation teacher
    rgb_only: bool = True  # the deployment chain reads no depth key
    # a depth control of DI² (issue 31; di2_trl.data.depth_controls): the stages that read real depth read
    # "shuffled" (another episode's of the same task) or "mean" (the training split's mean depth feature)
    depth_control: str | None = None
    # an RGB policy trained through the DI² stage sequence (those stages that train a part it has)
    di2_schedule: bool = False
    # the variant's default component per slot (registry names); cfg.components overrides them
    components: Mapping[str, str] = dataclasses.field(default_factory=dict)
    label: str = ""  # the method's name in the tables (the paper's where it has one)
    rgbd_label: str = ""  # its name with RGB-D input where that is another method of the paper (Ours*)
    # the study's tables it is a row of: "I" (RGB-D input), "II" (RGB-only input), "III" (the ablation), "C" (the
    # depth controls: how much of DI²'s gain over RGB-RF each keeps)
    tables: tuple[str, ...] = ()
    paper: PaperNumbers = PaperNumbers()


# in the order of the tables (a report lists methods in this order)
VARIANTS: dict[str, VariantSpec] = {
    "rgb": VariantSpec(label="RGB-RF", tables=("II",), paper=PaperNumbers(
        rgb=57.95, rgb_suites={"object": 86.2, "spatial": 69.6, "long": 24.2, "goal": 51.8})),
    "rgbd": VariantSpec(depth_branch=True, train_depth="real", rgbd_deploy_depth="real", label="RGB-D-RF",
                        tables=("I", "II"), paper=PaperNumbers(rgb=15.65, rgbd=61.25)),
    "data_aug": VariantSpec(depth_branch=True, train_depth="real", rgbd_deploy_depth="real", dropout=True,
                            label="Data Aug", tables=("I", "II"), paper=PaperNumbers(rgb=54.50, rgbd=58.45)),
    "mm_prompt": VariantSpec(depth_branch=True, train_depth="real", rgbd_deploy_depth="real", dropout=True,
                             prompts=True, label="MM Prompt", tables=("I", "II"),
                             paper=PaperNumbers(rgb=48.90, rgbd=58.75)),
    "cmkd": VariantSpec(depth_branch=True, teacher=True, label="CMKD", tables=("II",), paper=PaperNumbers(rgb=50.60)),
    "crd": VariantSpec(depth_branch=True, teacher=True, label="CRD", tables=("II",), paper=PaperNumbers(rgb=47.60)),
    "di2_gt": VariantSpec(depth_branch=True, codebook=True, train_depth="q_real", deploy_depth="q_real",
                          rgbd_deploy_depth="q_real", rgb_only=False, label="Ours* (real depth)"),
    "di2": VariantSpec(depth_branch=True, completion=True, codebook=True, train_depth="q_real",
                       deploy_depth="q_pred", rgbd_deploy_depth="q_real", label="DI²",
                       rgbd_label="Ours* (DI² with real depth)", tables=("I", "II", "III"),
                       paper=PaperNumbers(rgb=63.15, rgb_suites={"object": 78.6, "spatial": 71.2, "long": 36.4,
                                                                 "goal": 66.4},
                                          rgbd=63.95, ablation=63.15, ablation_row="DCM + DAC")),
    # Table III's first row: no DCM (the release's MLP in its place) and no DAC
    "di2_mlp_no_dac": VariantSpec(depth_branch=True, completion=True, train_depth="real", deploy_depth="pred",
                                  rgbd_deploy_depth="real", components={"dcm": "mlp"},
                                  label="DI² w/o DCM, w/o DAC (MLP)", tables=("III",),
                                  paper=PaperNumbers(ablation=36.95, ablation_row="w/o DCM, w/o DAC")),
    "di2_no_dac": VariantSpec(depth_branch=True, completion=True, train_depth="real", deploy_depth="pred",
                              rgbd_deploy_depth="real", label="DI² w/o DAC (DCM only)", tables=("III",),
                              paper=PaperNumbers(ablation=60.20, ablation_row="DCM only")),
    # not a row of the paper: the MLP in place of the DCM, with the codebook
    "di2_mlp": VariantSpec(depth_branch=True, completion=True, codebook=True, train_depth="q_real",
                           deploy_depth="q_pred", rgbd_deploy_depth="q_real", components={"dcm": "mlp"},
                           label="DI² MLP + DAC (not in the paper)", tables=("III",),
                           paper=PaperNumbers(ablation_row="not in the paper (MLP + DAC)")),
}

# the depth controls (issue 31): trained exactly as DI² (its stages, steps, learning rates and data), each taking
# one thing away. Not rows of the paper.
VARIANTS |= {
    "di2_shuffled_depth": dataclasses.replace(
        VARIANTS["di2"], depth_control="shuffled", label="DI² (shuffled depth)",
        rgbd_label="DI² (shuffled depth) with real depth", tables=("C",), paper=PaperNumbers()),
    "di2_mean_depth": dataclasses.replace(
        VARIANTS["di2"], depth_control="mean", label="DI² (mean depth token)",
        rgbd_label="DI² (mean depth token) with real depth", tables=("C",), paper=PaperNumbers()),
    "rgb_di2_schedule": VariantSpec(di2_schedule=True, label="RGB-RF on DI²'s schedule", tables=("C",)),
}
DEPTH_CONTROLS: tuple[str, ...] = ("di2_shuffled_depth", "di2_mean_depth", "rgb_di2_schedule")

# the paper's names of its two reference fine-tunings (RGB-RF, RGB-D-RF), taken wherever a variant is named
VARIANT_ALIASES: dict[str, str] = {"rgb_rf": "rgb", "rgbd_rf": "rgbd"}


def canonical_variant(name: str) -> str:
    """``name``, or the variant an alias of :data:`VARIANT_ALIASES` stands for (``rgb_rf`` -> ``rgb``)."""
    return VARIANT_ALIASES.get(name, name)


# the variants each family of stages trains (di2_trl.stages.STAGES: a stage's ``family``)
DI2_VARIANTS: tuple[str, ...] = ("di2", "di2_mlp_no_dac", "di2_no_dac", "di2_mlp", "di2_gt", *DEPTH_CONTROLS)
BASELINE_VARIANTS: tuple[str, ...] = ("rgb", "rgbd", "data_aug", "mm_prompt", "cmkd", "crd")
VARIANTS_OF: dict[str, tuple[str, ...]] = {"rgb": ("rgb",), "di2": DI2_VARIANTS, "baseline": BASELINE_VARIANTS}
STAGES: tuple[str, ...] = stage_names()  # re-exported from the stage table
DI2_STAGES: tuple[str, ...] = stage_names("di2")


def stage_train_depth(stage: str, variant: str) -> DepthSource:
    """The depth tokens the training chain of ``variant`` fuses at ``stage`` (None: the variant's default): the
    stage table's ``train_depth`` for a variant with its own depth branch."""
    spec = VARIANTS[variant]
    return get_stage(stage).train_depth if spec.depth_branch and not spec.teacher else None  # type: ignore[return-value]


# --- component registry ------------------------------------------------------------------------
Factory = Callable[..., nn.Module]  # factory(cfg: ModelConfig, **args from the components mapping form)
REGISTRY: dict[str, dict[str, Factory]] = {
    "vit": {"vit": lambda c: make_vit(c.vit),
            # a Hugging Face CLIP / SigLIP / DINOv2 from a local directory: {vit: {target: hf, path: DIR}}
            "hf": hf_component,
            # a small CNN trained end to end (the peer of a frozen ViT): {vit: cnn} or {vit: {target: cnn, form: ...}}
            "cnn": cnn_component},
    "text": {
        "hashed": lambda c: make_text_encoder(c.text.replace(kind="hashed"), c.width),
        "minilm": lambda c: make_text_encoder(c.text.replace(kind="minilm"), c.width),
    },
    "proj_rgb": {"perceiver": lambda c: PerceiverResampler(c.perceiver, c.vit.width, c.width)},
    "proj_depth": {"perceiver": lambda c: PerceiverResampler(c.perceiver, c.vit.width, c.width)},
    "dcm": {"dcm": lambda c: DCM(c.dcm, _dcm_in(c), c.width, c.dcm.tokens or c.perceiver.latents),
            "mlp": lambda c: MLPCompletion(c.dcm, _dcm_in(c), c.width, c.perceiver.latents),
            # the MLP of this project before the release's was adopted (LayerNorm, ×ff_mult GELU, LayerNorm)
            "mlp_wide": lambda c: MLPCompletion(c.dcm, _dcm_in(c), c.width, c.perceiver.latents, shape="wide")},
    "codebook": {"dac": lambda c: DepthAwareCodebook(c.codebook, c.width)},
    "fusion": {"gated_xattn": lambda c: GatedFusion(c.fusion, c.width)},
    # lstm: the paper's RoboFlamingo head (one action per step); chunk: the next head.chunk actions per step
    "head": {"lstm": lambda c: ActionHead(c.head, head_in_dim(c)), "chunk": lambda c: ChunkActionHead(c.head,
                                                                                                      head_in_dim(c))},
}


def register_component(kind: str, name: str, factory: Factory) -> None:
    """Make ``cfg.components[kind] = name`` build ``factory(cfg)``."""
    if kind not in REGISTRY:
        raise KeyError(f"unknown component kind '{kind}'; kinds: {sorted(REGISTRY)}")
    REGISTRY[kind][name] = factory


def head_in_dim(cfg: ModelConfig) -> int:
    return cfg.width + (cfg.head.proprio_inputs if cfg.head.use_proprio else 0)


def _dcm_in(cfg: ModelConfig) -> int:
    return cfg.width if cfg.dcm.input == "proj_rgb" else cfg.vit.width


def component_choice(kind: str, cfg: ModelConfig, spec: VariantSpec = VariantSpec()) -> tuple[str, dict[str, Any]]:
    """The one rule that selects slot ``kind``'s component: ``(name or import path, factory arguments)``.

    ``cfg.components[kind]`` (``"name"`` or ``{target: name, **args}``) when set; else the variant's
    default ``spec.components[kind]``; else the slot's default (``text``: ``cfg.text.kind``, the built-in
    encoder's config; every other slot: its first registered name). The deprecated ``dcm.kind`` was
    mapped into ``cfg.components`` when the config was made (:class:`ModelConfig`)."""
    if kind not in REGISTRY:
        raise KeyError(f"unknown component kind '{kind}'; kinds: {sorted(REGISTRY)}")
    value = cfg.components.get(kind)
    if value is not None:
        return component_target(kind, value), component_args(value)
    if kind in spec.components:
        return spec.components[kind], {}
    if kind == "text":
        return cfg.text.kind, {}
    return next(iter(REGISTRY[kind])), {}


class UntrustedCodeError(ValueError):
    """A config names code by import path (``pkg.mod:Obj``) and the caller did not opt in to importing it."""

    def __init__(self, paths: Mapping[str, str], source: str | None = None) -> None:
        self.paths = dict(paths)
        self.source = source
        where = f"{source}: " if source else ""
        listed = "\n  ".join(f"components.{slot} = '{path}'" for slot, path in sorted(self.paths.items()))
        super().__init__(
            f"{where}refusing to import code named by import path in the model config "
            f"({len(self.paths)} untrusted):\n  {listed}\n"
            "Importing a path runs whatever code it names. If you trust where this config comes from, opt in with "
            "trust_code=True (Python) or --trust-code (di2 train / eval / analyze); registry names "
            "(register_component) need no opt-in."
        )


def is_import_path(name: str) -> bool:
    """Whether a ``components`` value is an import path (``pkg.mod:Obj``) rather than a registry name."""
    return ":" in name


def import_paths(cfg: ModelConfig) -> dict[str, str]:
    """The ``components`` slots of ``cfg`` given as import paths: ``{slot: "pkg.mod:Obj"}`` (the ``target``
    of the mapping form ``{target: "pkg.mod:Obj", ...}`` too)."""
    targets = {slot: component_target(slot, value) for slot, value in cfg.components.items()}
    return {slot: name for slot, name in targets.items() if is_import_path(name)}


def check_trusted(cfg: ModelConfig, trust_code: bool, source: str | None = None) -> None:
    """Raise :class:`UntrustedCodeError` listing every import path of ``cfg`` unless ``trust_code``."""
    paths = import_paths(cfg)
    if paths and not trust_code:
        raise UntrustedCodeError(paths, source)


def _import(path: str) -> Any:
    mod_name, _, attr = path.partition(":")
    try:
        obj: Any = importlib.import_module(mod_name)
    except ImportError as err:
        raise ImportError(f"component override '{path}': cannot import module '{mod_name}': {err}") from err
    for part in attr.split("."):
        if not hasattr(obj, part):
            raise ImportError(f"component override '{path}': '{mod_name}' has no attribute '{attr}'")
        obj = getattr(obj, part)
    return obj


def build_component(kind: str, cfg: ModelConfig, spec: VariantSpec = VariantSpec(), *,
                    trust_code: bool = False) -> nn.Module:
    """The component of slot ``kind`` (:func:`component_choice`): ``factory(cfg, **args)`` of a registry name
    or of an import path ``pkg.mod:Obj``; a core module is checked against the slot's contract
    (:mod:`di2_trl.modules.contracts`).

    An import path is imported only with ``trust_code=True`` (:class:`UntrustedCodeError` otherwise)."""
    name, args = component_choice(kind, cfg, spec)
    if is_import_path(name):
        if not trust_code:
            raise UntrustedCodeError({kind: name})
        factory = _import(name)
    elif name in REGISTRY[kind]:
        factory = REGISTRY[kind][name]
    else:
        raise KeyError(f"components.{kind} = '{name}': not a registered name {sorted(REGISTRY[kind])} "
                       "nor an import path 'pkg.mod:Obj'")
    try:
        module = factory(cfg, **args)
    except TypeError as err:
        if args and "argument" in str(err):
            raise TypeError(f"components.{kind} = '{name}' with arguments {sorted(args)}: {err}") from err
        raise
    if not isinstance(module, nn.Module):
        raise TypeError(f"components.{kind} = '{name}' built a {type(module).__name__}, not an nn.Module")
    if not isinstance(module, TensorDictModuleBase):
        check_component(kind, module, f"components.{kind} = '{name}'")
    return module


def _wrap(kind: str, core: nn.Module, default: Callable[[nn.Module], TensorDictModuleBase],
          in_keys: list, out_keys: list) -> TensorDictModuleBase:
    """A core nn.Module is wrapped with the slot's keys; a TensorDictModule must already have them."""
    if isinstance(core, TensorDictModuleBase):
        got_in, got_out = [_k(k) for k in core.in_keys], [_k(k) for k in core.out_keys]
        want_in, want_out = [_k(k) for k in in_keys], [_k(k) for k in out_keys]
        if set(got_in) != set(want_in) or not set(want_out) <= set(got_out):
            raise ValueError(
                f"component '{kind}' ({type(core).__name__}) has in_keys={got_in} out_keys={got_out}; "
                f"this chain needs in_keys={want_in} out_keys ⊇ {want_out}"
            )
        return core
    return default(core)


def _k(key: Any) -> tuple:
    return (key,) if isinstance(key, str) else tuple(key)


# --- chains ------------------------------------------------------------------------------------
@dataclasses.dataclass
class PolicyChains:
    variant: str
    cfg: ModelConfig
    spec: VariantSpec
    modules: nn.ModuleDict
    train: TensorDictSequential
    deploy: TensorDictSequential
    deploy_rgbd: TensorDictSequential | None
    from_cache: bool = False

    def make_tensordict_primer(self):  # noqa: ANN201 - torchrl type
        """The env transform that adds the deployment chain's (zero) rolling history on reset."""
        return self.deploy[-1].make_tensordict_primer()

    def parameters(self) -> Iterable[nn.Parameter]:
        return self.modules.parameters()


def build_policy(variant: str, cfg: ModelConfig | None = None, from_cache: bool = False, *,
                 train_depth: DepthSource = None, trust_code: bool = False) -> PolicyChains:
    """Build the training / deployment chains of ``variant`` (see :data:`VARIANTS`).

    ``train_depth``: the depth tokens the training chain fuses instead of the variant's (a stage's own
    source, :func:`stage_train_depth`: warm-up fuses real depth); the chain then computes only those.

    ``cfg.components`` given as import paths (``pkg.mod:Obj``) are imported only with ``trust_code=True``;
    otherwise :class:`UntrustedCodeError` lists them all before anything is imported or built."""
    variant = canonical_variant(variant)
    if variant not in VARIANTS:
        raise KeyError(f"unknown policy variant '{variant}'; variants: {sorted(VARIANTS)} "
                       f"(aliases: {', '.join(f'{a} = {v}' for a, v in VARIANT_ALIASES.items())})")
    cfg = cfg or ModelConfig()
    check_trusted(cfg, trust_code)
    spec = VARIANTS[variant]
    if spec.completion and component_choice("dcm", cfg, spec)[0] in ("mlp", "mlp_wide") and cfg.dcm.input == "vit":
        raise ValueError("components.dcm = 'mlp' needs dcm.input='proj_rgb' (a token-wise MLP keeps the token count)")
    mods: dict[str, nn.Module] = {}
    # the ViT is always a module of the chains (and of every checkpoint); from_cache only decides that the
    # chains start from its cached features instead of running it
    mods["vit"] = build_component("vit", cfg, spec, trust_code=trust_code)
    mods["text"] = build_component("text", cfg, spec, trust_code=trust_code)
    mods["proj_rgb"] = build_component("proj_rgb", cfg, spec, trust_code=trust_code)
    if spec.depth_branch:
        mods["proj_depth"] = build_component("proj_depth", cfg, spec, trust_code=trust_code)
    # the DCM and the codebook draw their initialisation from a copy of the generator: having them does not
    # shift the initialisation of the modules built after them (a DI² chain's fresh fusion slots start as an
    # RGB-D chain's would, and the DCM starts the same whether built at warm-up or later)
    with torch.random.fork_rng(devices=[]):
        if spec.completion:
            mods["dcm"] = build_component("dcm", cfg, spec, trust_code=trust_code)
        if spec.codebook:
            mods["codebook"] = build_component("codebook", cfg, spec, trust_code=trust_code)
    mods["visual"] = VisualTokens(_slots(cfg, spec), cfg.width, prompts=spec.prompts)
    mods["fusion"] = build_component("fusion", cfg, spec, trust_code=trust_code)
    mods["head"] = build_component("head", cfg, spec, trust_code=trust_code)
    pool = make_pool(cfg.head.pool, cfg.width, cfg.head.pool_queries)
    if pool is not None:  # its own module (the stage table trains "pool" with the head); "max" has no parameters
        mods["pool"] = pool
    if isinstance(mods["head"], TensorDictModuleBase):
        raise TypeError(f"components.head built a TensorDictModule ({type(mods['head']).__name__}); the head slot "
                        "takes a core module (HeadSlot: forward(x, mask) -> (pose, logit), in_dim, optional last())")
    modules = nn.ModuleDict(mods)
    if train_depth is not None:  # a stage's own depth source (warm-up: real depth): computes only what it fuses
        extras = False
    elif spec.codebook and spec.completion:
        train_depth = "q_pred" if cfg.di2_train_depth == "pred" else "q_real"
        extras = True
    elif spec.completion:
        train_depth = "pred" if cfg.di2_train_depth == "pred" else "real"
        extras = True
    else:
        train_depth, extras = spec.train_depth, True
    train = _chain(modules, cfg, spec, from_cache, train_depth, training=True, modality=RGBD, extras=extras)
    deploy = _chain(modules, cfg, spec, from_cache, spec.deploy_depth, training=False, modality=RGB_ONLY)
    rgbd = None
    if spec.rgbd_deploy_depth is not None:
        rgbd = _chain(modules, cfg, spec, from_cache, spec.rgbd_deploy_depth, training=False, modality=RGBD)
    return PolicyChains(variant, cfg, spec, modules, train, deploy, rgbd, from_cache)


def _slots(cfg: ModelConfig, spec: VariantSpec) -> list[str]:
    slots = [f"rgb/{c}" for c in cfg.cameras]
    if spec.train_depth or spec.deploy_depth or spec.rgbd_deploy_depth:
        slots += [f"depth/{c}" for c in cfg.cameras]
    return slots


def _depth_key(source: DepthSource, cam: str) -> tuple:
    return {"real": keys.depth_tokens, "pred": keys.depth_pred_tokens,
            "q_real": keys.depth_q_tokens, "q_pred": keys.depth_q_tokens}[source](cam)


def _chain(modules: nn.ModuleDict, cfg: ModelConfig, spec: VariantSpec, from_cache: bool,
           fuse_depth: DepthSource, *, training: bool, modality: int, extras: bool = True) -> TensorDictSequential:
    cams = list(cfg.cameras)
    # which depth tokens this chain computes; a training chain with ``extras`` also computes those its
    # stages' losses read (real depth tokens for distillation, the DCM's for align, the codebook's)
    extra = training and extras
    need_real = extra and spec.depth_branch or fuse_depth in ("real", "q_real")
    need_pred = spec.completion and (extra or fuse_depth in ("pred", "q_pred"))
    q_source = None
    if spec.codebook:
        if fuse_depth in ("q_real", "q_pred"):
            q_source = "real" if fuse_depth == "q_real" else "pred"
        elif extra:
            q_source = "real"
    need_real = need_real or q_source == "real"
    need_pred = need_pred or q_source == "pred"
    dcm_from_vit = cfg.dcm.input == "vit"
    steps: list[TensorDictModuleBase] = []
    size = cfg.vit.image_size
    if not from_cache:
        vit = modules["vit"]
        steps.append(rgb_preprocess_module(cfg.preprocess, size, cams))
        steps.append(_wrap("vit", vit, lambda m: vit_module(m, [keys.rgb_in(c) for c in cams],
                                                            [keys.vit_rgb(c) for c in cams]),
                           [keys.rgb_in(c) for c in cams], [keys.vit_rgb(c) for c in cams]))
        if need_real:
            steps.append(depth_preprocess_module(cfg.preprocess, size, cams))
            steps.append(_wrap("vit", vit, lambda m: vit_module(m, [keys.depth_in(c) for c in cams],
                                                                [keys.vit_depth(c) for c in cams]),
                               [keys.depth_in(c) for c in cams], [keys.vit_depth(c) for c in cams]))
    steps.append(_per_cam("proj_rgb", modules, perceiver_module, keys.vit_rgb, keys.rgb_tokens, cams))
    if need_real:
        steps.append(_per_cam("proj_depth", modules, perceiver_module, keys.vit_depth, keys.depth_tokens, cams))
    if need_pred:
        src = keys.vit_rgb if dcm_from_vit else keys.rgb_tokens
        steps.append(_per_cam("dcm", modules, dcm_module, src, keys.depth_pred_tokens, cams))
    if q_source is not None:
        src = keys.depth_tokens if q_source == "real" else keys.depth_pred_tokens
        ins, outs = [src(c) for c in cams], [keys.depth_q_tokens(c) for c in cams]
        idx = [keys.codebook_index(c) for c in cams]
        steps.append(_wrap("codebook", modules["codebook"], lambda m: codebook_module(m, ins, outs, idx),
                           ins, outs + idx + [keys.CODEBOOK_LOSS]))
    use_modality = training and spec.dropout
    if use_modality:
        steps.append(ModalityDropout(cfg.dropout_p_rgb, cfg.dropout_p_depth, like=keys.rgb_tokens(cams[0])))
    steps.append(_wrap("text", modules["text"], text_module, [keys.INSTRUCTION], [keys.TEXT_TOKENS, keys.TEXT_MASK]))
    sources = {f"rgb/{c}": keys.rgb_tokens(c) for c in cams}
    if fuse_depth is not None:
        sources.update({f"depth/{c}": _depth_key(fuse_depth, c) for c in cams})
    steps.append(VisualTokensModule(modules["visual"], sources, use_modality=use_modality,
                                    default_modality=modality))
    fin = [keys.TEXT_TOKENS, keys.TEXT_MASK, keys.VISUAL_TOKENS, keys.VISUAL_MASK]
    steps.append(_wrap("fusion", modules["fusion"], fusion_module, fin, [keys.LM_HIDDEN]))
    steps.append(pool_step(modules["pool"] if "pool" in modules else None))
    proprio = proprio_module(cfg.head, training=training) if cfg.head.use_proprio else None
    if proprio is not None:
        steps.append(proprio)
    steps.append(head_input_module(cfg.head.use_proprio, keys.PROPRIO_IN if proprio is not None else keys.PROPRIO))
    head, norm = modules["head"], PoseNorm(cfg.head.pose_low, cfg.head.pose_high)
    if training:
        steps.append(TrainActionHead(head, norm))
    elif int(getattr(head, "chunk", 1)) > 1:  # a chunk head: ACT's temporal ensembling (or receding horizon)
        steps.append(ChunkEnsembleHead(head, cfg.head.window, m=cfg.head.ensemble_m, execute=cfg.head.execute,
                                       unnormalize=norm))
    else:
        steps.append(RecurrentActionHead(head, cfg.head.window, unnormalize=norm))
    return TensorDictSequential(*steps)


def _per_cam(kind: str, modules: nn.ModuleDict, wrapper: Callable, src: Callable, dst: Callable,
             cams: list[str]) -> TensorDictModuleBase:
    ins, outs = [src(c) for c in cams], [dst(c) for c in cams]
    return _wrap(kind, modules[kind], lambda m: wrapper(m, ins, outs), ins, outs)


def build_vit_encoder(cfg: ModelConfig | None = None, depth: bool = True,
                      vit: nn.Module | None = None, *, trust_code: bool = False) -> TensorDictSequential:
    """The frozen image → ViT-feature chain (preprocessing + shared ViT) that the feature cache stores.

    Images ``rgb(cam)`` (and ``depth(cam)``) → ``vit_rgb(cam)`` (and ``vit_depth(cam)``); a policy
    built with ``from_cache=True`` starts from those keys.
    """
    cfg = cfg or ModelConfig()
    cams, size = list(cfg.cameras), cfg.vit.image_size
    vit = vit if vit is not None else build_component("vit", cfg, trust_code=trust_code)
    steps = [rgb_preprocess_module(cfg.preprocess, size, cams),
             vit_module(vit, [keys.rgb_in(c) for c in cams], [keys.vit_rgb(c) for c in cams])]
    if depth:
        steps += [depth_preprocess_module(cfg.preprocess, size, cams),
                  vit_module(vit, [keys.depth_in(c) for c in cams], [keys.vit_depth(c) for c in cams])]
    return TensorDictSequential(*steps)


# --- per-stage trainable parameters ---------------------------------------------------------------
def stage_modules(chains: PolicyChains, stage: str) -> set[str]:
    """Names in ``chains.modules`` that ``stage`` trains (the stage table, :data:`di2_trl.stages.STAGES`)."""
    st, spec = get_stage(stage), chains.spec
    # DI²'s schedule for an RGB policy: a stage that trains a part it lacks is not in its sequence (stages.py);
    # the warm-up's other parts (fusion, head) it has
    if st.requires is not None and not getattr(spec, st.requires) and not spec.di2_schedule:
        raise ValueError(f"stage '{stage}' trains {FLAG_PARTS[st.requires]}; variant '{chains.variant}' has none")
    if any(getattr(spec, flag) for flag in st.forbids):
        raise ValueError(f"stage '{stage}' is for the baselines; '{chains.variant}' uses the DI² stages")
    return st.modules(spec, chains.cfg) & set(chains.modules)


def stage_frozen_parts(chains: PolicyChains, stage: str) -> list[str]:
    """Parameter-name prefixes (``"fusion.lm"``, ``"fusion.norm"``) frozen *inside* the modules ``stage`` trains:
    the fusion's ``LM_PARTS`` (:class:`~di2_trl.modules.contracts.FusionSlot`) at a stage whose table entry says
    ``lm_frozen`` (every stage after pre-training), unless ``cfg.finetune_lm``. Empty for a stage that does not
    train the fusion or a fusion without ``LM_PARTS``."""
    if not get_stage(stage).lm_frozen or chains.cfg.finetune_lm or "fusion" not in stage_modules(chains, stage):
        return []
    fusion = chains.modules["fusion"]
    return [f"fusion.{part}" for part in getattr(fusion, "LM_PARTS", ()) if hasattr(fusion, part)]


def stage_parameters(chains: PolicyChains, stage: str) -> list[str]:
    """Names (in ``chains.modules``) of every parameter ``stage`` trains, in registration order: those of
    :func:`stage_modules` less :func:`stage_frozen_parts`."""
    names, frozen = stage_modules(chains, stage), stage_frozen_parts(chains, stage)
    return [n for n, _ in chains.modules.named_parameters() if n.split(".", 1)[0] in names
            and not any(n == f or n.startswith(f + ".") for f in frozen)]


def set_trainable(chains: PolicyChains, stage: str) -> list[nn.Parameter]:
    """Freeze everything but the parameters ``stage`` trains (:func:`stage_parameters`); return them for the
    optimiser.

    Modules the stage does not train are also put in eval mode (no dropout, no codebook re-initialisation);
    call this after ``chains.train.train()``.
    """
    names, trained = stage_modules(chains, stage), set(stage_parameters(chains, stage))
    for name, mod in chains.modules.items():
        if name not in names:
            mod.eval()
    params: list[nn.Parameter] = []
    for name, p in chains.modules.named_parameters():
        p.requires_grad_(name in trained)
        if name in trained:
            params.append(p)
    if not params:
        raise ValueError(f"stage '{stage}' of variant '{chains.variant}' has no trainable parameters")
    return params


def decayed_parameters(chains: PolicyChains) -> list[nn.Parameter]:
    """The parameters the release applies weight decay to: the linear weights of the gated cross-attention
    (``fusion.XATTN``), not its tanh gates, norms or biases (its ``get_grouped_params``); none for a fusion
    without ``XATTN``. :func:`di2_trl.train.loop.make_optimizer` gives every other parameter no decay."""
    fusion = chains.modules["fusion"]
    part = getattr(fusion, "XATTN", None)
    if part is None or not hasattr(fusion, part):
        return []
    return [m.weight for m in getattr(fusion, part).modules() if isinstance(m, nn.Linear)]


def count_parameters(module: nn.Module, trainable_only: bool = False) -> int:
    return sum(p.numel() for p in module.parameters() if p.requires_grad or not trainable_only)


__all__ = [
    "VARIANTS", "VARIANTS_OF", "VARIANT_ALIASES", "canonical_variant", "STAGES", "DI2_STAGES", "DI2_VARIANTS",
    "BASELINE_VARIANTS", "DEPTH_CONTROLS", "REGISTRY",
    "stage_train_depth", "SLOTS", "PolicyChains", "UntrustedCodeError", "VariantSpec", "build_policy",
    "build_component", "build_vit_encoder", "check_trusted", "component_choice", "import_paths", "is_import_path",
    "register_component", "set_trainable", "stage_modules", "stage_parameters", "stage_frozen_parts",
    "decayed_parameters", "count_parameters", "head_in_dim",
]
