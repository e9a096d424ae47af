"""A small CNN in the ``vit`` slot, trained end to end: the peer a user would pick instead of a frozen ViT.

``components: {vit: cnn}`` (defaults) or ``{vit: {target: cnn, form: spatial_softmax, widths: [16, 32, 64], ...}}``
(the keys of :class:`CNNConfig`). Both forms share a ResNet-18-like trunk of BasicBlocks; they differ in how its last
feature map becomes the slot's tokens ``[*B, N, D_vit]`` (``D_vit = vit.width``: what the perceivers read):

- ``resnet``: every position of the last map is a token (a linear map to ``D_vit``, a learned position embedding,
  LayerNorm, as the ViT's patch tokens end; the perceiver's cross-attention is blind to the tokens' order, so where
  a token sits must be in it). At 64 px the default trunk's stride 8 gives 8 × 8 = 64 tokens, the count the ViT
  gives at patch 8.
- ``spatial_softmax``: robomimic's encoder (``VisualCore`` with ``SpatialSoftmax``): a 1 × 1 conv to K maps, a
  softmax over each map's positions, and each map's expected (x, y) in [-1, 1] — K keypoints. They become K tokens
  (:class:`KeypointTokens`).

The trunk reads whatever 3-channel image the slot is given, so, as the ViT, one instance encodes RGB and the
preprocessed depth image (``depth_preprocess.py``: clipped metric depth, /max, copied to 3 channels, normalised as
RGB). Pre-training (``model.vit.freeze=false use_cache=false``) trains it on RGB; the later stages freeze it
(``recipes/weights.py``) and cache its features for RGB and depth as they do the ViT's.
"""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path
from typing import Any, Literal

import torch
import torch.nn.functional as F
from torch import nn

from di2_trl.config import Config, ConfigError
from di2_trl.modules.common import FreezableEncoder, check_last_dims, flatten_batch

WHERE = "components.vit"  # every key of CNNConfig is set in the components mapping form of the vit slot


@dataclasses.dataclass
class CNNConfig(Config):
    """The settings of ``components: {vit: {target: cnn, <key>: <value>, ...}}``; the output width, image size,
    freezing and seed are ``vit.width``, ``vit.image_size``, ``vit.freeze`` and ``vit.init_seed``."""

    form: Literal["resnet", "spatial_softmax"] = "resnet"
    # channels of each stage: the first runs at the stem's resolution, each later one halves it. ResNet-18 has 64,
    # 128, 256, 512 after a stem that divides by 4; here its first two stages at half width: at 64 px the last map
    # is 8 × 8 (the ViT's 64 tokens at patch 8), where ResNet-18's stride 32 would leave 2 × 2. Training it costs
    # about 5 times the frozen ViT's forward pass per image on the 2-core CPU (docs/MODULES.md, "The CNN peer")
    widths: tuple[int, ...] = (32, 64)
    blocks: int = 2  # BasicBlocks per stage (ResNet-18's 2)
    stem_stride: int = 4  # ResNet-18's stem divides by 4 (7 × 7 / 2 and a max-pool); here one 7 × 7 / 4 conv
    groups: int = 8  # GroupNorm groups (each width must be a multiple)
    keypoints: int = 32  # spatial_softmax: K (robomimic's default num_kp)
    temperature: float = 1.0  # spatial_softmax: the softmax's temperature (robomimic's default, not learned)

    def __post_init__(self) -> None:
        super().__post_init__()
        self.widths = tuple(self.widths)
        if not self.widths or any(isinstance(w, bool) or not isinstance(w, int) or w < 1 for w in self.widths):
            raise ConfigError(f"{WHERE}.widths = {list(self.widths)}: one positive channel count per stage needed")
        for key, low in (("blocks", 1), ("stem_stride", 1), ("groups", 1), ("keypoints", 1)):
            if getattr(self, key) < low:
                raise ConfigError(f"{WHERE}.{key} = {getattr(self, key)}: must be >= {low}")
        if not self.temperature > 0:
            raise ConfigError(f"{WHERE}.temperature = {self.temperature}: must be > 0")
        bad = [w for w in self.widths if w % self.groups]
        if bad:
            raise ConfigError(f"{WHERE}.groups = {self.groups} does not divide {WHERE}.widths {bad} (GroupNorm)")

    @property
    def stride(self) -> int:
        """How much the trunk divides the image side by."""
        return self.stem_stride * 2 ** (len(self.widths) - 1)


def _norm(channels: int, groups: int) -> nn.GroupNorm:
    # GroupNorm, not ResNet's BatchNorm: a frame's features never depend on the other frames of its batch. BatchNorm's
    # training statistics would mix the cameras and the modalities that PerKey stacks into one batch and the 12
    # consecutive (near-identical) frames of a window, its running buffers would be averaged neither by DDP nor by the
    # weight average (train.ema_decay), and its train-mode output differs from the eval-mode one that deployment and
    # the feature cache see. Diffusion Policy replaces BatchNorm by GroupNorm in its ResNet for the same reasons.
    return nn.GroupNorm(groups, channels)


class BasicBlock(nn.Module):
    """ResNet's two 3 × 3 convolutions with a residual connection (a 1 × 1 projection where the shape changes)."""

    def __init__(self, cin: int, cout: int, stride: int, groups: int) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(cin, cout, 3, stride, 1, bias=False)
        self.norm1 = _norm(cout, groups)
        self.conv2 = nn.Conv2d(cout, cout, 3, 1, 1, bias=False)
        self.norm2 = _norm(cout, groups)
        self.down = None
        if stride != 1 or cin != cout:
            self.down = nn.Sequential(nn.Conv2d(cin, cout, 1, stride, bias=False), _norm(cout, groups))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        h = F.relu(self.norm1(self.conv1(x)))
        h = self.norm2(self.conv2(h))
        return F.relu(h + (x if self.down is None else self.down(x)))


class Trunk(nn.Module):
    """Stem (one conv of stride ``stem_stride``) and the stages of BasicBlocks: ``[B, 3, S, S] -> [B, widths[-1],
    S / stride, S / stride]``."""

    def __init__(self, cfg: CNNConfig) -> None:
        super().__init__()
        w0 = cfg.widths[0]
        k = max(3, 2 * cfg.stem_stride - 1)  # no narrower than the stride, so it sees every pixel: 3, 3, 7 at 1, 2, 4
        self.stem = nn.Sequential(nn.Conv2d(3, w0, k, cfg.stem_stride, k // 2, bias=False), _norm(w0, cfg.groups),
                                  nn.ReLU())
        blocks, cin = [], w0
        for i, w in enumerate(cfg.widths):
            for j in range(cfg.blocks):
                blocks.append(BasicBlock(cin, w, 2 if i > 0 and j == 0 else 1, cfg.groups))
                cin = w
        self.blocks = nn.Sequential(*blocks)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.blocks(self.stem(x))


def spatial_softmax(features: torch.Tensor, temperature: float = 1.0) -> torch.Tensor:
    """robomimic's ``SpatialSoftmax``: ``[B, K, H, W] -> [B, K, 2]``, each map's expected ``(x, y)`` under the
    softmax of ``features / temperature`` over its ``H × W`` positions; x runs over the columns, y over the rows,
    both from -1 (first) to 1 (last), as ``np.meshgrid(np.linspace(-1, 1, W), np.linspace(-1, 1, H))`` there."""
    b, k, h, w = features.shape
    attention = F.softmax(features.reshape(b, k, h * w) / temperature, dim=-1)
    ys, xs = torch.meshgrid(torch.linspace(-1.0, 1.0, h, device=features.device, dtype=attention.dtype),
                            torch.linspace(-1.0, 1.0, w, device=features.device, dtype=attention.dtype),
                            indexing="ij")
    x = (attention * xs.reshape(1, 1, -1)).sum(-1)
    y = (attention * ys.reshape(1, 1, -1)).sum(-1)
    return torch.stack([x, y], dim=-1)


class KeypointTokens(nn.Module):
    """K keypoints ``[B, K, 2]`` -> K tokens ``[B, K, D]``: token k = ``p_k W_k + b_k``, a linear map of its own.

    robomimic flattens the keypoints and applies one linear layer (``[B, 2K] -> [B, D]``): that layer is the sum
    of these K tokens. Keeping them apart lets the perceiver attend to each keypoint; the per-keypoint map and
    bias tell it which keypoint a token is (cross-attention alone is blind to the order of its inputs)."""

    def __init__(self, keypoints: int, dim: int) -> None:
        super().__init__()
        self.weight = nn.Parameter(torch.randn(keypoints, 2, dim) / math.sqrt(2.0))
        self.bias = nn.Parameter(torch.randn(keypoints, dim) * 0.02)

    def forward(self, points: torch.Tensor) -> torch.Tensor:
        return torch.einsum("bkc,kcd->bkd", points, self.weight) + self.bias


class CNNEncoder(FreezableEncoder):
    """The ``vit`` slot's CNN: ``forward(images [*B, 3, S, S]) -> tokens [*B, N, width]``, float32 (N: the last
    map's positions, ``resnet``; the keypoints, ``spatial_softmax``)."""

    def __init__(self, cfg: CNNConfig, *, image_size: int, width: int, freeze: bool = False) -> None:
        super().__init__()
        if image_size % cfg.stride:
            raise ConfigError(f"vit.image_size = {image_size} is not a multiple of the CNN's stride {cfg.stride} "
                              f"({WHERE}.stem_stride = {cfg.stem_stride} × 2 per stage after the first of "
                              f"{WHERE}.widths = {list(cfg.widths)})")
        self.cfg, self.image_size, self.width = cfg, image_size, width
        self.trunk = Trunk(cfg)
        side = image_size // cfg.stride
        if cfg.form == "resnet":
            self.num_tokens = side * side
            self.proj = nn.Linear(cfg.widths[-1], width)
            self.pos = nn.Parameter(torch.randn(self.num_tokens, width) * 0.02)
            self.norm = nn.LayerNorm(width)
        else:
            self.num_tokens = cfg.keypoints
            self.keypoint_maps = nn.Conv2d(cfg.widths[-1], cfg.keypoints, 1)  # robomimic's num_kp projection
            self.tokens = KeypointTokens(cfg.keypoints, width)
        if freeze:
            self.freeze()

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        s = self.image_size
        check_last_dims(images, (3, s, s), "CNN encoder input image (vit slot, components.vit = cnn)")
        if not images.is_floating_point():
            raise ValueError(f"CNN encoder input image: expected a normalised float image, got dtype {images.dtype}")
        x, lead = flatten_batch(images.float(), 3)
        feats = self.trunk(x)
        if self.cfg.form == "resnet":
            tokens = self.norm(self.proj(feats.flatten(2).transpose(1, 2)) + self.pos)
        else:
            tokens = self.tokens(spatial_softmax(self.keypoint_maps(feats), self.cfg.temperature))
        return tokens.reshape(*lead, self.num_tokens, self.width)

    def extra_repr(self) -> str:
        # part of the feature cache's key (with the class and the weights)
        c = self.cfg
        return f"form={c.form}, widths={list(c.widths)}, blocks={c.blocks}, tokens={self.num_tokens}"


def cnn_component(cfg: Any, **args: Any) -> CNNEncoder:
    """The ``vit`` slot's ``cnn`` (``cfg``: the ModelConfig; ``args``: the :class:`CNNConfig` keys of the mapping
    form). A seeded random init (``vit.init_seed``), so that a run and a later image-fed policy build the same
    encoder, or the tensors of ``vit.weights`` (a safetensors file of this encoder's state)."""
    ccfg = CNNConfig.from_dict(args, source=WHERE, prefix=WHERE)
    v = cfg.vit
    with torch.random.fork_rng(devices=[]):  # the other modules' initialisation does not depend on this one's
        torch.manual_seed(v.init_seed)
        enc = CNNEncoder(ccfg, image_size=v.image_size, width=v.width, freeze=False)
    if v.weights:
        _load_weights(enc, v.weights)
    if v.freeze:
        enc.freeze()
    return enc


def _load_weights(enc: CNNEncoder, path: str | Path) -> None:
    from di2_trl.tensors import load_into, parse_tensors  # noqa: PLC0415 - only with vit.weights

    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"vit.weights: CNN encoder weights not found: {path}")
    load_into(enc, parse_tensors(path.read_bytes(), path), source=path,
              what=f"the CNN encoder ({WHERE} = {enc.cfg.to_dict()})", error=ValueError)


__all__ = ["BasicBlock", "CNNConfig", "CNNEncoder", "KeypointTokens", "Trunk", "cnn_component", "spatial_softmax"]
