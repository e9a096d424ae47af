"""Checkpoints: weights in safetensors + a JSON header (format version, variant, config, tensor shapes).

Loading never unpickles: safetensors holds plain tensors and the header is JSON. Loading into a
different variant or config raises :class:`CheckpointError` listing what differs. Files are written
atomically; ``checkpoint.json`` is written last, so a directory with it is complete.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import torch
from safetensors.torch import load as st_load
from safetensors.torch import save as st_save

from di2_trl.io import atomic_write_bytes, atomic_write_json, read_json, sha256_bytes
from di2_trl.modules.config import ModelConfig
from di2_trl.policies import PolicyChains, build_policy

FORMAT_VERSION = 1
WEIGHTS = "weights.safetensors"
HEADER = "checkpoint.json"


class CheckpointError(ValueError):
    """A checkpoint is missing, malformed, or does not match the model it is loaded into."""


def save_checkpoint(path: str | Path, chains: PolicyChains, *, extra: dict[str, Any] | None = None) -> Path:
    """Write ``path/weights.safetensors`` and ``path/checkpoint.json``; return ``path``."""
    path = Path(path)
    state = {k: v.detach().cpu().contiguous() for k, v in chains.modules.state_dict().items()}
    blob = st_save(state, metadata={"format_version": str(FORMAT_VERSION), "variant": chains.variant})
    atomic_write_bytes(path / WEIGHTS, blob)
    atomic_write_json(path / HEADER, {
        "format_version": FORMAT_VERSION,
        "variant": chains.variant,
        "from_cache": chains.from_cache,
        "config": chains.cfg.to_dict(),
        "tensors": {k: [list(v.shape), str(v.dtype).removeprefix("torch.")] for k, v in state.items()},
        "weights_sha256": sha256_bytes(blob),
        "extra": extra or {},
    })
    return path


def read_header(path: str | Path) -> dict[str, Any]:
    path = Path(path)
    try:
        header = read_json(path / HEADER, "checkpoint header")
    except (FileNotFoundError, ValueError) as err:
        raise CheckpointError(str(err)) from err
    for field in ("format_version", "variant", "config", "tensors"):
        if field not in header:
            raise CheckpointError(f"{path / HEADER}: missing field '{field}'")
    if header["format_version"] != FORMAT_VERSION:
        raise CheckpointError(f"{path / HEADER}: format_version {header['format_version']} "
                              f"is not supported (this code reads {FORMAT_VERSION})")
    return header


def _read_state(path: Path, header: dict[str, Any]) -> dict[str, torch.Tensor]:
    f = path / WEIGHTS
    if not f.is_file():
        raise CheckpointError(f"checkpoint weights not found: {f}")
    blob = f.read_bytes()
    if "weights_sha256" in header and sha256_bytes(blob) != header["weights_sha256"]:
        raise CheckpointError(f"{f}: checksum does not match {path / HEADER} (truncated or replaced file)")
    return st_load(blob)


def load_checkpoint(path: str | Path, *, variant: str | None = None, cfg: ModelConfig | None = None,
                    from_cache: bool | None = None) -> PolicyChains:
    """Build the saved variant from the saved config and load its weights.

    ``variant``/``cfg``, when given, must equal the saved ones (a clear error lists the differences).
    """
    path = Path(path)
    header = read_header(path)
    saved_cfg = _config(header, path)
    _check_match(path, header, saved_cfg, variant, cfg)
    fc = header.get("from_cache", False) if from_cache is None else from_cache
    chains = build_policy(header["variant"], saved_cfg, from_cache=fc)
    _load_state(chains, _read_state(path, header), path, allow_missing_vit=fc != header.get("from_cache", False))
    return chains


def load_weights(chains: PolicyChains, path: str | Path) -> PolicyChains:
    """Load a checkpoint into existing chains; the variant and config must match."""
    path = Path(path)
    header = read_header(path)
    _check_match(path, header, _config(header, path), chains.variant, chains.cfg)
    _load_state(chains, _read_state(path, header), path, allow_missing_vit=True)
    return chains


def _config(header: dict[str, Any], path: Path) -> ModelConfig:
    try:
        return ModelConfig.from_dict(header["config"], source=str(path / HEADER))
    except ValueError as err:
        raise CheckpointError(f"{path / HEADER}: config cannot be read by this version: {err}") from err


def _check_match(path: Path, header: dict[str, Any], saved: ModelConfig, variant: str | None,
                 cfg: ModelConfig | None) -> None:
    problems = []
    if variant is not None and variant != header["variant"]:
        problems.append(f"variant: checkpoint '{header['variant']}' != requested '{variant}'")
    if cfg is not None:
        problems += [f"config {line}  (checkpoint != requested)" for line in saved.diff(cfg)]
    if problems:
        raise CheckpointError(f"{path}: checkpoint does not match the model:\n  " + "\n  ".join(problems))


def _load_state(chains: PolicyChains, state: dict[str, torch.Tensor], path: Path, allow_missing_vit: bool) -> None:
    own = chains.modules.state_dict()
    # a cache-fed policy has no ViT; one built on images may take a cache-trained checkpoint's weights
    skip = {k for k in set(state) ^ set(own) if k.startswith("vit.")} if allow_missing_vit else set()
    missing = sorted(set(own) - set(state) - skip)
    unexpected = sorted(set(state) - set(own) - skip)
    shapes = [f"{k}: checkpoint {list(state[k].shape)} != model {list(own[k].shape)}"
              for k in sorted(set(own) & set(state)) if state[k].shape != own[k].shape]
    if missing or unexpected or shapes:
        lines = [f"missing: {k}" for k in missing] + [f"unexpected: {k}" for k in unexpected] + shapes
        raise CheckpointError(f"{path}: weights do not match variant '{chains.variant}':\n  " + "\n  ".join(lines))
    chains.modules.load_state_dict({k: v for k, v in state.items() if k in own}, strict=False)


def dumps_header(path: str | Path) -> str:
    return json.dumps(read_header(path), indent=2)
