"""Hugging Face vision transformers (CLIP, SigLIP, DINOv2) from a local directory as the ``vit`` slot.

The paper's policy sits on OpenCLIP's ViT-L/14; ``transformers`` ships the same architecture as
``CLIPVisionModel``. Nothing is downloaded: the directory is one written by ``save_pretrained`` (or a
hub snapshot the user copied there), read with ``local_files_only=True``. The slot's contract is the
project's own ViT's: images ``[..., 3, S, S]``, already normalised with ``ModelConfig.preprocess``'s
mean/std, in; patch tokens ``[..., N, width]`` out, without the CLS or register tokens.
"""

from __future__ import annotations

import json
import math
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


def _require(ok: bool, f: Path, key: str, value: Any, want: str) -> None:
    if not ok:
        raise BackboneError(f"{f}: '{key}' is {value!r}; {want}")


def read_backbone_config(path: str | Path) -> dict[str, Any]:
    """``config.json`` of a backbone directory, checked to name a supported vision model with a consistent
    architecture (nothing is imported or run: it is plain JSON)."""
    path = Path(path)
    if not path.is_dir():
        raise BackboneError(f"vision backbone directory not found: {path}")
    f = path / "config.json"
    if not f.is_file():
        raise BackboneError(f"{path}: no config.json (not a Hugging Face model directory written by save_pretrained)")
    try:
        raw = json.loads(f.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as err:
        raise BackboneError(f"{f}: not valid JSON ({err})") from err
    kind = raw.get("model_type") if isinstance(raw, dict) else None
    if kind not in SUPPORTED:
        raise BackboneError(f"{f}: model_type {kind!r} is not a supported vision model; supported: {sorted(SUPPORTED)}")
    vc = raw.get("vision_config") if isinstance(raw.get("vision_config"), dict) else raw
    where = "vision_config." if vc is not raw else ""
    for key in ("hidden_size", "num_attention_heads", "num_hidden_layers", "image_size", "patch_size",
                "intermediate_size", "num_channels"):
        if key in vc:
            v = vc[key]
            _require(isinstance(v, int) and not isinstance(v, bool) and v >= 1, f, where + key, v,
                     "expected a positive integer")
    hidden, heads = vc.get("hidden_size"), vc.get("num_attention_heads")
    if isinstance(hidden, int) and isinstance(heads, int) and hidden % heads:
        raise BackboneError(f"{f}: '{where}hidden_size' {hidden} is not a multiple of '{where}num_attention_heads' "
                            f"{heads}")
    size, patch = vc.get("image_size"), vc.get("patch_size")
    if isinstance(size, int) and isinstance(patch, int) and size % patch:
        raise BackboneError(f"{f}: '{where}image_size' {size} is not a multiple of '{where}patch_size' {patch}")
    return raw


def read_preprocessor_stats(path: str | Path) -> tuple[tuple[float, ...], tuple[float, ...]] | None:
    """``(image_mean, image_std)`` from a backbone directory's ``preprocessor_config.json`` (None: no such
    file, or it names no statistics); ``do_normalize: false`` is mean 0, std 1."""
    f = Path(path) / "preprocessor_config.json"
    if not f.is_file():
        return None
    try:
        pre = json.loads(f.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as err:
        raise BackboneError(f"{f}: not valid JSON ({err})") from err
    if not isinstance(pre, dict):
        raise BackboneError(f"{f}: not a JSON object")
    if pre.get("do_normalize") is False:
        return (0.0, 0.0, 0.0), (1.0, 1.0, 1.0)
    if "image_mean" not in pre and "image_std" not in pre:
        return None
    out = []
    for key in ("image_mean", "image_std"):
        v = pre.get(key)
        v = [v] * 3 if isinstance(v, int | float) and not isinstance(v, bool) else v
        ok = (isinstance(v, list) and len(v) == 3
              and all(isinstance(x, int | float) and not isinstance(x, bool) and math.isfinite(x) for x in v))
        _require(ok, f, key, pre.get(key), "expected 3 finite numbers (one per RGB channel)")
        out.append(tuple(float(x) for x in v))
    _require(all(x > 0 for x in out[1]), f, "image_std", list(out[1]), "expected every value > 0")
    return out[0], out[1]


HF_ARGS = ("path",)  # the keys of {target: hf, ...} besides target


def hf_component(cfg: Any, **args: Any) -> HFVisionBackbone:
    """The ``vit`` slot's ``{target: hf, path: DIR}`` (``cfg``: the ModelConfig): its ``vit.*`` sizes are checked
    against the model's, and images normalised with ``cfg.preprocess`` are converted to the statistics of the
    model's own ``preprocessor_config.json`` when it has them."""
    unknown = sorted(set(args) - set(HF_ARGS))
    if unknown:
        raise BackboneError(f"components.vit: unknown key(s) {unknown} for target 'hf'; accepted: {list(HF_ARGS)}")
    if "path" not in args:
        raise BackboneError("components.vit: {target: hf} needs 'path', the model directory written by "
                            "save_pretrained: {target: hf, path: DIR}")
    path = args["path"]
    if not isinstance(path, str | Path) or not str(path):
        raise BackboneError(f"components.vit.path: expected a directory, got {path!r}")
    v = cfg.vit
    return HFVisionBackbone(path, image_size=v.image_size, width=v.width, patch=v.patch, depth=v.depth,
                            heads=v.heads, freeze=v.freeze, mean=cfg.preprocess.mean, std=cfg.preprocess.std,
                            match_preprocessor=True)


class HFVisionBackbone(FreezableEncoder):
    """A frozen (or trainable) Hugging Face vision transformer with the ``vit`` slot's contract.

    ``patch``, ``depth``, ``heads`` (the ``vit.*`` sizes; None: not compared) must be the model's. Images come
    normalised with ``mean``/``std``; a ``preprocessor_config.json`` with other statistics is refused, unless
    ``match_preprocessor``: then the images are converted to its statistics (exactly: an affine map)."""

    def __init__(self, path: str | Path, *, image_size: int, width: int, freeze: bool = True,
                 mean: tuple[float, ...] | None = None, std: tuple[float, ...] | None = None,
                 patch: int | None = None, depth: int | None = None, heads: int | None = None,
                 match_preprocessor: bool = False) -> None:
        super().__init__()
        import transformers  # noqa: PLC0415 - an optional, heavy dependency

        path = Path(path)
        kind = read_backbone_config(path)["model_type"]
        cls_name, prefix = SUPPORTED[kind]
        cls = getattr(transformers, cls_name)
        try:
            config = cls.config_class.from_pretrained(str(path), local_files_only=True)
        except Exception as err:  # transformers' own validators raise assorted types
            msg = " ".join(str(err).split())
            raise BackboneError(f"{path / 'config.json'}: transformers rejects it "
                                f"({type(err).__name__}: {msg})") from err
        act = getattr(_vision_config(config), "hidden_act", None)
        if isinstance(act, str) and act not in transformers.activations.ACT2FN:
            raise BackboneError(f"{path / 'config.json'}: 'hidden_act' is {act!r}, not an activation transformers "
                                f"knows: {sorted(transformers.activations.ACT2FN)}")
        try:
            # safetensors only: a pickled pytorch_model.bin would run code while loading
            self.model = cls.from_pretrained(str(path), config=config, local_files_only=True, use_safetensors=True)
        except Exception as err:
            msg = " ".join(str(err).split())
            raise BackboneError(f"{path}: cannot load {cls_name} ({type(err).__name__}: {msg})") from err
        vc = _vision_config(self.model.config)
        # our vit.* field -> the model config's key
        fields = {"image_size": "image_size", "width": "hidden_size", "patch": "patch_size",
                  "depth": "num_hidden_layers", "heads": "num_attention_heads"}
        want = {"image_size": image_size, "width": width, "patch": patch, "depth": depth, "heads": heads}
        got = {k: int(getattr(vc, f)) for k, f in fields.items()}
        bad = [f"vit.{k} = {want[k]} but the model has {got[k]} ({fields[k]})"
               for k in fields if want[k] is not None and want[k] != got[k]]
        if bad:
            raise BackboneError(f"{path}: the backbone does not fit the model config: " + "; ".join(bad))
        self.path = str(path)
        self.kind = kind
        self.prefix = prefix if prefix is not None else 1 + int(getattr(vc, "num_register_tokens", 0))
        self.image_size = image_size
        self.num_patches = (image_size // int(vc.patch_size)) ** 2
        stats = read_preprocessor_stats(path)
        self.stats = stats
        scale, shift = torch.ones(3), torch.zeros(3)
        if stats is not None and mean is not None and std is not None:
            theirs_mean, theirs_std = (torch.tensor(x, dtype=torch.float64) for x in stats)
            ours_mean, ours_std = torch.tensor(mean, dtype=torch.float64), torch.tensor(std, dtype=torch.float64)
            same = torch.allclose(theirs_mean, ours_mean, atol=1e-4) and torch.allclose(theirs_std, ours_std, atol=1e-4)
            if not same and not match_preprocessor:
                name = "image_mean" if not torch.allclose(theirs_mean, ours_mean, atol=1e-4) else "image_std"
                theirs = list(stats[0] if name == "image_mean" else stats[1])
                ours = mean if name == "image_mean" else std
                raise BackboneError(f"{path / 'preprocessor_config.json'}: {name} {theirs} differs from the model "
                                    f"config's preprocess {list(ours)}; set preprocess.{name.split('_')[1]} to the "
                                    "backbone's values")
            if not same:
                # x = (raw - ours_mean) / ours_std; the model wants (raw - theirs_mean) / theirs_std
                scale = (ours_std / theirs_std).float()
                shift = ((ours_mean - theirs_mean) / theirs_std).float()
        self.register_buffer("in_scale", scale.view(3, 1, 1), persistent=False)
        self.register_buffer("in_shift", shift.view(3, 1, 1), persistent=False)
        if freeze:
            self.freeze()

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        s = self.image_size
        check_last_dims(images, (3, s, s), "vision backbone input image")
        x, lead = flatten_batch(images, 3)
        x = x * self.in_scale + self.in_shift
        tokens = self.model(pixel_values=x).last_hidden_state[:, self.prefix:]
        return tokens.reshape(*lead, self.num_patches, tokens.shape[-1])

    def extra_repr(self) -> str:
        # the statistics the images are converted to: part of the feature cache's key
        conv = "" if bool((self.in_scale == 1).all() and (self.in_shift == 0).all()) else \
            f", inputs converted to mean {list(self.stats[0])} std {list(self.stats[1])}"
        return f"{self.kind} from {self.path}{conv}"
