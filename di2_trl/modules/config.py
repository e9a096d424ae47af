"""Model configuration: one nested :class:`ModelConfig` builds every component and variant.

The defaults are the CPU size (trains on 2 cores in minutes); :func:`release_config` gives the
sizes of the authors' release (OpenCLIP ViT-L/14 at 224², 6-layer perceivers with 64 latents, ...).
"""

from __future__ import annotations

import dataclasses
import warnings
from typing import Any, ClassVar, Literal

from di2_trl.config import Config, ConfigError
from di2_trl.keys import CAMERAS
from di2_trl.modules.contracts import SLOTS


@dataclasses.dataclass
class ViTConfig(Config):
    BOUNDS: ClassVar[dict[str, str]] = {
        "image_size": "[8, inf)",
        "patch": "[1, inf)",
        "width": "[1, inf)",
        "depth": "[1, inf)",
        "heads": "[1, inf)",
        "mlp_ratio": "(0, inf)",
    }
    image_size: int = 128
    patch: int = 16
    width: int = 128
    depth: int = 4
    heads: int = 4
    mlp_ratio: float = 4.0
    freeze: bool = True
    weights: str | None = None  # local safetensors file with the ViT's weights
    # without a weights file the frozen ViT is a seeded random init, so the data layer's feature
    # cache and a later image-fed policy get the same encoder
    init_seed: int = 0

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.image_size % self.patch:
            raise ValueError(f"vit.image_size {self.image_size} is not a multiple of vit.patch {self.patch}")
        if self.width % self.heads:
            raise ValueError(f"vit.width {self.width} is not divisible by vit.heads {self.heads}")


@dataclasses.dataclass
class PreprocessConfig(Config):
    BOUNDS: ClassVar[dict[str, str]] = {
        "depth_min": "(0, inf)",
        "depth_max": "(0, inf)",
    }
    # OpenCLIP's RGB normalisation (release); depth gets the same one after being made 3-channel
    mean: tuple[float, float, float] = (0.48145466, 0.4578275, 0.40821073)
    std: tuple[float, float, float] = (0.26862954, 0.26130258, 0.27577711)
    depth_min: float = 0.01
    depth_max: float = 5.0

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.depth_min >= self.depth_max:
            raise ValueError(f"need preprocess.depth_min < depth_max, got {self.depth_min} and {self.depth_max}")
        if any(v <= 0 for v in self.std):
            raise ValueError(f"preprocess.std must be > 0, got {list(self.std)}")


@dataclasses.dataclass
class TextConfig(Config):
    BOUNDS: ClassVar[dict[str, str]] = {
        "max_len": "[1, inf)",
        "vocab_size": "[1, inf)",
    }
    kind: Literal["hashed", "minilm"] = "hashed"
    max_len: int = 16
    vocab_size: int = 4096  # hashed fallback: number of word buckets
    minilm_device: str = "cpu"


@dataclasses.dataclass
class PerceiverConfig(Config):
    BOUNDS: ClassVar[dict[str, str]] = {
        "layers": "[1, inf)",
        "latents": "[1, inf)",
        "heads": "[1, inf)",
        "dim_head": "[1, inf)",
        "ff_mult": "[1, inf)",
    }
    layers: int = 2
    latents: int = 16
    heads: int = 4
    dim_head: int = 32
    ff_mult: int = 4


@dataclasses.dataclass
class DCMConfig(Config):
    BOUNDS: ClassVar[dict[str, str]] = {
        "tokens": "[1, inf)",
        "layers": "[1, inf)",
        "heads": "[1, inf)",
        "dim_head": "[1, inf)",
        "ff_mult": "[1, inf)",
    }
    # deprecated: choose the DCM with components.dcm ("dcm", "mlp" or an import path). "mlp" is mapped to
    # components.dcm = "mlp" by ModelConfig (with a DeprecationWarning); "dcm", the old default, means "unset"
    kind: Literal["dcm", "mlp"] | None = None
    tokens: int | None = None  # k; None = the perceiver's latent count
    layers: int = 2
    heads: int = 4
    dim_head: int = 32
    ff_mult: int = 4
    input: Literal["proj_rgb", "vit"] = "proj_rgb"  # release: Proj_rgb output; paper: ViT patches
    detach_input: bool = True  # DCM(P, sg(f_rgb)) as in the align objective


@dataclasses.dataclass
class CodebookConfig(Config):
    BOUNDS: ClassVar[dict[str, str]] = {
        "num_codes": "[2, inf)",
        "decay": "[0, 1)",
        "beta": "[0, inf)",
        "dead_threshold": "[0, inf)",
    }
    num_codes: int = 512
    distance: Literal["cosine", "l2"] = "cosine"
    decay: float = 0.99  # λ of the usage running average
    anchor: Literal["probrandom", "closest", "random"] = "probrandom"
    beta: float = 0.25
    reinit: bool = True  # the CVQ-style re-initialisation of unused codes
    dead_threshold: float = 1e-3  # a code is dead when p_k < dead_threshold / N


@dataclasses.dataclass
class FusionConfig(Config):
    BOUNDS: ClassVar[dict[str, str]] = {
        "layers": "[1, inf)",
        "heads": "[1, inf)",
        "dim_head": "[1, inf)",
        "ff_mult": "[1, inf)",
        "gate_init": "[-10, 10]",
    }
    layers: int = 2
    heads: int = 4
    dim_head: int = 32
    ff_mult: int = 4
    # tanh-gate start value; 0 is Flamingo's (a pre-trained LM starts unchanged), training from
    # scratch needs the visual path open (see GatedCrossAttentionBlock)
    gate_init: float = 0.0


@dataclasses.dataclass
class HeadConfig(Config):
    BOUNDS: ClassVar[dict[str, str]] = {
        "hidden": "[1, inf)",
        "layers": "[1, inf)",
        "dropout": "[0, 1)",
        "proprio_dim": "[1, inf)",
        "window": "[1, inf)",
        "chunk": "[1, 1000]",
        "ensemble_m": "[0, inf)",
        "execute": "[0, inf)",
        "pool_queries": "[1, 64]",
        "proprio_dropout": "[0, 1)",
    }
    hidden: int = 256
    # one layer at the CPU size: re-running a 2-layer LSTM over the 12-step window each control step
    # cost ~0.9 ms of a 10 ms budget (docs/BENCHMARKS.md, "Policy"); the release uses 4 (release_config)
    layers: int = 1
    dropout: float = 0.1
    # how the fusion's output reaches the head (docs/MODULES.md, "Pooling"): "max" (the paper's / RoboFlamingo's: one
    # max-pooled vector over the text positions) or "attention" (pool_queries learned queries cross-attending over
    # every text position's hidden state and every visual token: the perceiver latents of each camera)
    pool: Literal["max", "attention"] = "max"
    pool_queries: int = 1
    use_proprio: bool = False
    proprio_dim: int = 15  # the size of the proprio vector the data and the env give (keys.PROPRIO)
    # which of its dimensions the head reads (empty: all proprio_dim, as before these keys); PROPRIO_EE_GRIPPER =
    # (0, ..., 7) is the end-effector pose (pos 3, quat 4) and the gripper opening, without the joints
    proprio_select: tuple[int, ...] = ()
    # per-dimension min/max of the selected proprio dims in the training data, mapped to [-1, 1] (as pose_low/high;
    # empty: raw values); filled from the datasets' manifests by pre-training with proprio_normalize=true
    proprio_normalize: bool = False
    proprio_low: tuple[float, ...] = ()
    proprio_high: tuple[float, ...] = ()
    # whole-vector dropout of the (normalised) proprio in training, against copycat behaviour: with probability p a
    # frame's proprio is replaced by zeros (the middle of the data's range); never at deployment or in eval mode
    proprio_dropout: float = 0.0
    window: int = 12
    # the chunk head (components={head: chunk}): k actions predicted per step (OpenVLA-OFT on LIBERO: 8), deployed
    # with ACT's temporal ensembling, weights exp(-m·i) from the oldest prediction (ACT: m = 0.01), or with
    # execute = n > 0 (receding horizon: a new chunk every n <= k steps)
    chunk: int = 8
    ensemble_m: float = 0.01
    execute: int = 0
    # action normalisation of the pose, min/max of the training data to [-1, 1] (empty: none, every checkpoint
    # written before it); filled from the dataset by pre-training with head.normalize=true
    normalize: bool = False
    pose_low: tuple[float, ...] = ()
    pose_high: tuple[float, ...] = ()

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.execute > self.chunk:
            raise ValueError(f"head.execute = {self.execute} must be <= head.chunk = {self.chunk} (a plan cannot "
                             "run past its chunk)")
        if len(self.pose_low) != len(self.pose_high) or len(self.pose_low) not in (0, 6):
            raise ValueError(f"head.pose_low / head.pose_high: 6 values each (or both empty), got "
                             f"{len(self.pose_low)} and {len(self.pose_high)}")
        self.proprio_select = tuple(int(i) for i in self.proprio_select)
        bad = [i for i in self.proprio_select if not 0 <= i < self.proprio_dim]
        if bad or len(set(self.proprio_select)) != len(self.proprio_select):
            raise ValueError(f"head.proprio_select: distinct indices in [0, proprio_dim = {self.proprio_dim}) "
                             f"needed, got {list(self.proprio_select)}")
        n = self.proprio_inputs
        if len(self.proprio_low) != len(self.proprio_high) or len(self.proprio_low) not in (0, n):
            raise ValueError(f"head.proprio_low / head.proprio_high: {n} values each (one per selected proprio "
                             f"dimension, head.proprio_select) or both empty, got {len(self.proprio_low)} and "
                             f"{len(self.proprio_high)}")

    @property
    def proprio_inputs(self) -> int:
        """How many proprio values the head reads: the selected dimensions (all ``proprio_dim`` without a selection)."""
        return len(self.proprio_select) or self.proprio_dim


# head.proprio_select for the end-effector pose (pos 3, quat wxyz 4) and the gripper opening (keys.PROPRIO's first 8)
PROPRIO_EE_GRIPPER = tuple(range(8))


@dataclasses.dataclass
class ModelConfig(Config):
    BOUNDS: ClassVar[dict[str, str]] = {
        "width": "[1, inf)",
        "dropout_p_rgb": "[0, 1]",
        "dropout_p_depth": "[0, 1]",
    }
    cameras: tuple[str, ...] = CAMERAS
    width: int = 128  # the shared token width (perceivers, DCM, codebook, fusion)
    vit: ViTConfig = dataclasses.field(default_factory=ViTConfig)
    preprocess: PreprocessConfig = dataclasses.field(default_factory=PreprocessConfig)
    text: TextConfig = dataclasses.field(default_factory=TextConfig)
    perceiver: PerceiverConfig = dataclasses.field(default_factory=PerceiverConfig)
    dcm: DCMConfig = dataclasses.field(default_factory=DCMConfig)
    codebook: CodebookConfig = dataclasses.field(default_factory=CodebookConfig)
    fusion: FusionConfig = dataclasses.field(default_factory=FusionConfig)
    head: HeadConfig = dataclasses.field(default_factory=HeadConfig)
    # modality dropout (Data Aug / MM Prompt): u < p_rgb → RGB only, u < p_rgb + p_depth → depth only
    dropout_p_rgb: float = 0.3
    dropout_p_depth: float = 0.3
    # stage 1: the release trains the RGB perceiver too; the paper freezes the RGB model
    warmup_train_rgb_perceiver: bool = True
    # after pre-training the release keeps the LM (MPT) frozen and trains its gated cross-attention, input
    # embeddings and head; here the fusion's LM-side blocks (GatedFusion.LM_PARTS) stay frozen likewise.
    # True: every later stage trains the whole fusion (the behaviour before)
    finetune_lm: bool = False
    # depth the di2 fusion sees in training: the release fine-tunes on real depth through the codebook
    di2_train_depth: Literal["real", "pred"] = "real"
    # component per slot, overriding the variant's default (the one selection rule: docs/MODULES.md):
    # {"dcm": "mlp"} (registry name), {"dcm": "my_pkg.my_mod:MyDCM"} (import path, needs trust_code), or
    # {"dcm": {"target": "my_pkg.my_mod:MyDCM", "hidden": 256}} (the other keys are the factory's arguments)
    components: dict[str, str | dict[str, Any]] = dataclasses.field(default_factory=dict)

    def __post_init__(self) -> None:
        super().__post_init__()
        self.cameras = tuple(self.cameras)
        bad = [c for c in self.cameras if c not in CAMERAS]
        if not self.cameras or bad or len(set(self.cameras)) != len(self.cameras):
            raise ValueError(f"cameras must be distinct names from {list(CAMERAS)}, got {list(self.cameras)}")
        if self.dropout_p_rgb + self.dropout_p_depth > 1:
            raise ValueError(f"dropout_p_rgb + dropout_p_depth must be <= 1, got {self.dropout_p_rgb} + "
                             f"{self.dropout_p_depth}")
        self.components = dict(self.components)
        for slot, value in self.components.items():
            component_target(slot, value)  # validates the slot name and the value's form
        self._map_deprecated_dcm_kind()

    def _map_deprecated_dcm_kind(self) -> None:
        """``dcm.kind`` (deprecated) → ``components.dcm``: the one place the old field is read."""
        kind = self.dcm.kind
        if kind is None:
            return
        if kind == "mlp":
            chosen = self.components.get("dcm")
            target = component_target("dcm", chosen) if chosen is not None else None
            if target is not None and target != "mlp":
                raise ConfigError(f"dcm.kind = 'mlp' (deprecated) conflicts with components.dcm = {chosen!r}: "
                                  "drop dcm.kind and choose the DCM with components.dcm only")
            if target is None:
                warnings.warn("dcm.kind = 'mlp' is deprecated: use components: {dcm: mlp}", DeprecationWarning,
                              stacklevel=4)
                self.components["dcm"] = "mlp"
        # "dcm" was the old default: it meant "the variant's DCM" (di2_mlp's spec chose the MLP over it)
        self.dcm = dataclasses.replace(self.dcm, kind=None)


def component_target(slot: str, value: Any) -> str:
    """The registry name or import path of a ``components`` entry: ``"name"`` or ``{"target": "name", ...}``."""
    if slot not in SLOTS:
        raise ConfigError(f"components.{slot}: unknown component slot; slots: {list(SLOTS)}")
    if isinstance(value, str):
        target = value
    elif isinstance(value, dict):
        target = value.get("target")
        if not isinstance(target, str):
            raise ConfigError(f"components.{slot}: the mapping form needs 'target' (a registry name or "
                              f"'pkg.mod:Obj'), got {value!r}")
        for arg in value:
            if not isinstance(arg, str) or not arg.isidentifier():
                raise ConfigError(f"components.{slot}.{arg}: argument names must be identifiers")
    else:
        raise ConfigError(f"components.{slot} must be a name, 'pkg.mod:Obj' or {{target: ..., <args>}}, got {value!r}")
    if not target:
        raise ConfigError(f"components.{slot}: empty component name")
    return target


def component_args(value: str | dict[str, Any]) -> dict[str, Any]:
    """The factory arguments of a ``components`` entry (``{}`` for the plain string form)."""
    return {k: v for k, v in value.items() if k != "target"} if isinstance(value, dict) else {}


def tiny_config() -> ModelConfig:
    """A very small model for tests."""
    return ModelConfig(
        width=32,
        vit=ViTConfig(image_size=32, patch=8, width=32, depth=1, heads=2),
        text=TextConfig(max_len=8, vocab_size=256),
        perceiver=PerceiverConfig(layers=1, latents=4, heads=2, dim_head=16),
        dcm=DCMConfig(layers=1, heads=2, dim_head=16),
        codebook=CodebookConfig(num_codes=16),
        fusion=FusionConfig(layers=1, heads=2, dim_head=16),
        head=HeadConfig(hidden=32, layers=1, window=4),
    )


def release_config() -> ModelConfig:
    """The sizes of the authors' release (RoboFlamingo + DI²); too large to train on a CPU."""
    return ModelConfig(
        width=1024,
        vit=ViTConfig(image_size=224, patch=14, width=1024, depth=24, heads=16),
        text=TextConfig(kind="minilm", max_len=32),
        perceiver=PerceiverConfig(layers=6, latents=64, heads=8, dim_head=64),
        dcm=DCMConfig(tokens=64, layers=6, heads=8, dim_head=64),
        codebook=CodebookConfig(num_codes=512),
        fusion=FusionConfig(layers=4, heads=8, dim_head=64),
        head=HeadConfig(hidden=1024, layers=4, dropout=0.1, window=12),
    )
