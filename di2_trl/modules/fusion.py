"""Flamingo-style fusion: text tokens attend to the visual tokens through tanh-gated cross-attention.

Also the visual-token assembly ([rgb per camera, depth per camera] + a learned embedding per slot,
MM Prompt's prompt tokens) and the modality dropout of Data Aug / MM Prompt.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModule, TensorDictModuleBase
from torch import nn

from di2_trl import keys
from di2_trl.modules.common import Attention, FeedForward, check_last_dims, flatten_batch
from di2_trl.modules.config import FusionConfig

RGB_ONLY, DEPTH_ONLY, RGBD = 0, 1, 2


class VisualTokens(nn.Module):
    """Concatenate the token groups of each slot, add a learned slot embedding, prepend a prompt.

    Slots are fixed by the config (``rgb/<cam>``, ``depth/<cam>``) so a deployment chain that feeds
    fewer groups (RGB only) or a different depth source (DCM+DAC) uses the same embeddings.
    """

    def __init__(self, slots: Sequence[str], width: int, prompts: bool = False) -> None:
        super().__init__()
        self.slots = list(slots)
        self.slot_embed = nn.Parameter(torch.randn(len(self.slots), width) * 0.02)
        # MM Prompt: one prompt token per modality case (RGB, D, RGB-D)
        self.prompts = nn.Parameter(torch.randn(3, 1, width) * 0.02) if prompts else None

    def forward(
        self, slots: Sequence[str], groups: Sequence[torch.Tensor], modality: torch.Tensor | None,
        default_modality: int,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        parts, masks = [], []
        lead = groups[0].shape[:-2]
        for name, g in zip(slots, groups, strict=True):
            parts.append(g.float() + self.slot_embed[self.slots.index(name)])
            keep = torch.ones(*lead, g.shape[-2], dtype=torch.bool, device=g.device)
            if modality is not None:
                is_rgb = name.startswith("rgb/")
                drop = (modality == (DEPTH_ONLY if is_rgb else RGB_ONLY)).reshape(*lead, 1)
                keep = keep & ~drop
            masks.append(keep)
        if self.prompts is not None:
            if modality is None:
                mod = torch.full(lead, default_modality, dtype=torch.long, device=groups[0].device)
            else:
                mod = modality.reshape(lead)
            parts.insert(0, self.prompts[mod])
            masks.insert(0, torch.ones(*lead, 1, dtype=torch.bool, device=groups[0].device))
        return torch.cat(parts, -2), torch.cat(masks, -1)


class VisualTokensModule(TensorDictModuleBase):
    """Reads the token groups (+ the modality of the dropout, if any) and writes the visual tokens + mask."""

    def __init__(
        self, core: VisualTokens, sources: dict[str, tuple], use_modality: bool = False,
        default_modality: int = RGB_ONLY,
    ) -> None:
        super().__init__()
        self.core = core
        self.sources = dict(sources)
        self.use_modality = use_modality
        self.default_modality = default_modality
        self.in_keys = list(self.sources.values()) + ([keys.MODALITY] if use_modality else [])
        self.out_keys = [keys.VISUAL_TOKENS, keys.VISUAL_MASK]

    def forward(self, td: TensorDictBase) -> TensorDictBase:
        groups = []
        for name, key in self.sources.items():
            if key not in td.keys(include_nested=True):
                raise KeyError(f"visual tokens: missing input key {key!r} (slot {name})")
            groups.append(td.get(key))
        modality = td.get(keys.MODALITY) if self.use_modality else None
        tok, mask = self.core(list(self.sources), groups, modality, self.default_modality)
        td.set(keys.VISUAL_TOKENS, tok)
        td.set(keys.VISUAL_MASK, mask)
        return td


class ModalityDropout(TensorDictModuleBase):
    """Per sample u ~ U(0,1): u < p_rgb → RGB only, u < p_rgb + p_depth → depth only, else both.

    Only active in training mode; in eval mode every sample is RGB-D. With ``[B, T]`` inputs one
    draw per window (leading dim) keeps the modality constant over the LSTM's history.
    """

    def __init__(self, p_rgb: float = 0.3, p_depth: float = 0.3, like: tuple = keys.rgb_tokens("front")) -> None:
        super().__init__()
        self.p_rgb, self.p_depth = p_rgb, p_depth
        self.like = like
        self.in_keys = [like]
        self.out_keys = [keys.MODALITY]

    def forward(self, td: TensorDictBase) -> TensorDictBase:
        shape = td.batch_size
        dev = td.get(self.like).device
        if self.training:
            u = torch.rand(shape[:1], device=dev)
            mod = torch.full_like(u, RGBD, dtype=torch.long)
            mod[u < self.p_rgb + self.p_depth] = DEPTH_ONLY
            mod[u < self.p_rgb] = RGB_ONLY
            mod = mod.reshape(*shape[:1], *([1] * (len(shape) - 1))).expand(shape).clone()
        else:
            mod = torch.full(shape, RGBD, dtype=torch.long, device=dev)
        td.set(keys.MODALITY, mod)
        return td


class GatedCrossAttentionBlock(nn.Module):
    """Flamingo's GATED XATTN-DENSE: tanh-gated cross-attention + FFN.

    Flamingo opens the gates at 0 so that a pre-trained LM starts unchanged. Here the "LM" is trained
    from scratch too, and a closed gate starves the visual path: with Adam the gate moves ~lr per
    step, so after 600 steps at 3e-4 it was still at 0.05 and the actions ignored the images.
    ``gate_init`` sets the starting value (0 reproduces Flamingo).
    """

    def __init__(self, dim: int, heads: int, dim_head: int, ff_mult: int, gate_init: float = 0.0) -> None:
        super().__init__()
        self.norm = nn.LayerNorm(dim)
        self.attn = Attention(dim, heads, dim_head)
        self.attn_gate = nn.Parameter(torch.full((1,), float(gate_init)))
        self.ff = FeedForward(dim, ff_mult)
        self.ff_gate = nn.Parameter(torch.full((1,), float(gate_init)))

    def forward(self, x: torch.Tensor, media: torch.Tensor, media_mask: torch.Tensor | None) -> torch.Tensor:
        x = x + self.attn(self.norm(x), media, media_mask) * self.attn_gate.tanh()
        return x + self.ff(x) * self.ff_gate.tanh()


class LMBlock(nn.Module):
    """A pre-LN self-attention + FFN block over the text: stands in for one layer of the frozen LM."""

    def __init__(self, dim: int, heads: int, dim_head: int, ff_mult: int) -> None:
        super().__init__()
        self.norm = nn.LayerNorm(dim)
        self.attn = Attention(dim, heads, dim_head)
        self.ff = FeedForward(dim, ff_mult)

    def forward(self, x: torch.Tensor, mask: torch.Tensor | None) -> torch.Tensor:
        h = self.norm(x)
        x = x + self.attn(h, h, mask)
        return x + self.ff(x)


class GatedFusion(nn.Module):
    """(text [..., L, D], mask [..., L], visual [..., M, D], visual mask [..., M]) → hidden [..., L, D].

    ``lm`` (the self-attention blocks) and ``norm`` (the final norm) stand for the pre-trained LM, frozen
    after pre-training as the release keeps MPT (``LM_PARTS``); ``xattn`` is the gated cross-attention,
    the only part the release applies weight decay to (``XATTN``)."""

    LM_PARTS: tuple[str, ...] = ("lm", "norm")
    XATTN: str = "xattn"

    def __init__(self, cfg: FusionConfig, width: int) -> None:
        super().__init__()
        self.width = width
        self.xattn = nn.ModuleList(
            GatedCrossAttentionBlock(width, cfg.heads, cfg.dim_head, cfg.ff_mult, cfg.gate_init)
            for _ in range(cfg.layers)
        )
        self.lm = nn.ModuleList(LMBlock(width, cfg.heads, cfg.dim_head, cfg.ff_mult) for _ in range(cfg.layers))
        self.norm = nn.LayerNorm(width)

    def forward(
        self, text: torch.Tensor, text_mask: torch.Tensor, visual: torch.Tensor, visual_mask: torch.Tensor
    ) -> torch.Tensor:
        check_last_dims(text, (None, self.width), "fusion text tokens")
        check_last_dims(visual, (None, self.width), "fusion visual tokens")
        x, lead = flatten_batch(text.float(), 2)
        tm = text_mask.reshape(-1, text_mask.shape[-1])
        v = visual.reshape(-1, *visual.shape[-2:])
        vm = visual_mask.reshape(-1, visual_mask.shape[-1])
        # a row with no visible token would give NaN attention weights; such a row sees all tokens
        vm = vm | ~vm.any(-1, keepdim=True)
        for xa, lm in zip(self.xattn, self.lm, strict=True):
            x = xa(x, v, vm)
            x = lm(x, tm)
        return self.norm(x).reshape(*lead, *x.shape[1:])


def fusion_module(core: nn.Module) -> TensorDictModule:
    return TensorDictModule(
        core,
        in_keys=[keys.TEXT_TOKENS, keys.TEXT_MASK, keys.VISUAL_TOKENS, keys.VISUAL_MASK],
        out_keys=[keys.LM_HIDDEN],
    )
