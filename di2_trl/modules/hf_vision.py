"""Hugging Face vision transformers (CLIP, SigLIP, DINOv2) from a local directory as the ``vit`` slot.

The paper's policy sits on OpenCLIP's ViT-L/14; ``transformers`` ships the same architecture as
``CLIPVisionModel``. Nothing is downloaded: the directory is one written by ``save_pretrained`` (or a
hub snapshot the user copied there), read with ``local_files_only=True``. The slot's contract is the
project's own ViT's: images ``[..., 3, S, S]``, already normalised with ``ModelConfig.preprocess``'s
mean/std, in; patch tokens ``[..., N, width]`` out, without the CLS or register tokens.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import torch

from di2_trl.modules.common import FreezableEncoder, check_last_dims, flatten_batch

# model_type -> (transformers class name, tokens before the patch tokens)
SUPPORTED: dict[str, tuple[str, int | None]] = {
    "clip": ("CLIPVisionModel", 1),
    "clip_vision_model": ("CLIPVisionModel", 1),
    "siglip": ("SiglipVisionModel", 0),
    "siglip_vision_model": ("SiglipVisionModel", 0),
    "dinov2": ("Dinov2Model", 1),
    "dinov2_with_registers": ("Dinov2WithRegistersModel", None),  # 1 + num_register_tokens
}


class BackboneError(ValueError):
    """A backbone directory that is missing, not a supported vision model, or does not fit the config."""


def _vision_config(cfg: Any) -> Any:
    return getattr(cfg, "vision_config", None) or cfg


def read_backbone_config(path: str | Path) -> dict[str, Any]:
    """``config.json`` of a backbone directory, checked to name a supported vision model (nothing is imported
    or run: it is plain JSON)."""
    path = Path(path)
    if not path.is_dir():
        raise BackboneError(f"vision backbone directory not found: {path}")
    f = path / "config.json"
    if not f.is_file():
        raise BackboneError(f"{path}: no config.json (not a Hugging Face model directory written by save_pretrained)")
    try:
        raw = json.loads(f.read_text())
    except json.JSONDecodeError as err:
        raise BackboneError(f"{f}: not valid JSON ({err})") from err
    kind = raw.get("model_type") if isinstance(raw, dict) else None
    if kind not in SUPPORTED:
        raise BackboneError(f"{f}: model_type {kind!r} is not a supported vision model; supported: {sorted(SUPPORTED)}")
    return raw


class HFVisionBackbone(FreezableEncoder):
    """A frozen (or trainable) Hugging Face vision transformer with the ``vit`` slot's contract."""

    def __init__(self, path: str | Path, *, image_size: int, width: int, freeze: bool = True,
                 mean: tuple[float, ...] | None = None, std: tuple[float, ...] | None = None) -> None:
        super().__init__()
        import transformers  # noqa: PLC0415 - an optional, heavy dependency

        path = Path(path)
        kind = read_backbone_config(path)["model_type"]
        cls_name, prefix = SUPPORTED[kind]
        try:
            # safetensors only: a pickled pytorch_model.bin would run code while loading
            self.model = getattr(transformers, cls_name).from_pretrained(str(path), local_files_only=True,
                                                                        use_safetensors=True)
        except (OSError, ValueError) as err:
            raise BackboneError(f"{path}: cannot load {cls_name} ({err})") from err
        vc = _vision_config(self.model.config)
        got = {"image_size": int(vc.image_size), "width": int(vc.hidden_size)}
        want = {"image_size": image_size, "width": width}
        bad = [f"vit.{k} = {want[k]} but the model has {got[k]}" for k in want if want[k] != got[k]]
        if bad:
            raise BackboneError(f"{path}: the backbone does not fit the model config: " + "; ".join(bad))
        self.path = str(path)
        self.kind = kind
        self.prefix = prefix if prefix is not None else 1 + int(getattr(vc, "num_register_tokens", 0))
        self.image_size = image_size
        self.num_patches = (image_size // int(vc.patch_size)) ** 2
        self._check_normalisation(path, mean, std)
        if freeze:
            self.freeze()

    @staticmethod
    def _check_normalisation(path: Path, mean: tuple[float, ...] | None, std: tuple[float, ...] | None) -> None:
        """The pipeline normalises images before the slot: refuse a model trained with other statistics."""
        f = path / "preprocessor_config.json"
        if mean is None or std is None or not f.is_file():
            return
        pre = json.loads(f.read_text())
        for name, ours in (("image_mean", mean), ("image_std", std)):
            theirs = pre.get(name)
            if theirs is not None and not torch.allclose(torch.tensor(theirs, dtype=torch.float64),
                                                         torch.tensor(ours, dtype=torch.float64), atol=1e-4):
                raise BackboneError(f"{f}: {name} {theirs} differs from the model config's preprocess "
                                    f"{list(ours)}; set preprocess.{name.split('_')[1]} to the backbone's values")

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        s = self.image_size
        check_last_dims(images, (3, s, s), "vision backbone input image")
        x, lead = flatten_batch(images, 3)
        tokens = self.model(pixel_values=x).last_hidden_state[:, self.prefix:]
        return tokens.reshape(*lead, self.num_patches, tokens.shape[-1])

    def extra_repr(self) -> str:
        return f"{self.kind} from {self.path}"
