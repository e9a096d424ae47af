"""Checkpoints: weights in safetensors + a JSON header (format version, variant, config, tensor shapes).

Loading never unpickles: safetensors holds plain tensors and the header is JSON. Loading into a
different variant or config raises :class:`CheckpointError` listing what differs. Files are written
atomically; ``checkpoint.json`` is written last, so a directory with it is complete.

Every tensor file this project reads (a checkpoint's weights, the trainer's resume state) is read
through :func:`read_tensor_file`, which verifies the checksums recorded beside it and turns any parse
error into a :class:`CheckpointError` naming the file. A checkpoint's weights: :func:`read_weights`.
Two checksums are recorded: ``weights_sha256`` over the file's bytes (written deterministically: the
safetensors metadata is a single key, whose order cannot vary) and ``tensors_sha256`` over the
tensors themselves (:func:`tensors_sha256`: names, dtypes, shapes and raw bytes, sorted by name),
which identifies the weights whatever file holds them.

A config naming code by import path is only built with ``trust_code=True`` (see
:class:`di2_trl.policies.UntrustedCodeError`).
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import torch
from safetensors import SafetensorError
from safetensors.torch import load as st_load
from safetensors.torch import save as st_save

from di2_trl.io import atomic_write_bytes, atomic_write_json, read_json, sha256_bytes
from di2_trl.modules.config import ModelConfig
from di2_trl.policies import PolicyChains, build_policy, check_trusted

FORMAT_VERSION = 1
WEIGHTS = "weights.safetensors"
HEADER = "checkpoint.json"
METADATA_KEY = "di2"  # the one safetensors metadata key: several would be written in a random order


class CheckpointError(ValueError):
    """A checkpoint is missing, malformed, or does not match the model it is loaded into."""


# --- verified tensor files -------------------------------------------------------------------------
def tensors_sha256(state: Mapping[str, torch.Tensor]) -> str:
    """sha256 over the tensors sorted by name: each one's name, dtype and shape (a JSON line), then its raw
    bytes. Independent of the file that holds them (metadata, key order), so identical weights hash alike."""
    h = hashlib.sha256()
    for name in sorted(state):
        t = state[name].detach().cpu().contiguous()
        h.update((json.dumps([name, str(t.dtype).removeprefix("torch."), list(t.shape)]) + "\n").encode())
        h.update(t.reshape(-1).view(torch.uint8).numpy().tobytes())
    return h.hexdigest()


def encode_tensors(state: Mapping[str, torch.Tensor], metadata: Mapping[str, Any] | None = None) -> bytes:
    """safetensors bytes of ``state``; the same tensors and metadata always give the same bytes."""
    meta = {METADATA_KEY: json.dumps(dict(metadata), sort_keys=True)} if metadata else None
    return st_save({k: v.detach().cpu().contiguous() for k, v in state.items()}, metadata=meta)


def write_tensor_file(path: str | Path, state: Mapping[str, torch.Tensor],
                      metadata: Mapping[str, Any] | None = None) -> dict[str, str]:
    """Write ``state`` atomically as safetensors; returns the checksums to record beside it
    (``{"sha256": of the file's bytes, "tensors_sha256": of the tensors}``) for :func:`read_tensor_file`."""
    blob = encode_tensors(state, metadata)
    atomic_write_bytes(path, blob)
    return {"sha256": sha256_bytes(blob), "tensors_sha256": tensors_sha256(state)}


def parse_tensors(blob: bytes, path: str | Path) -> dict[str, torch.Tensor]:
    """The tensors of safetensors ``blob`` read from ``path``; anything else is a :class:`CheckpointError`."""
    try:
        return st_load(blob)
    except (SafetensorError, ValueError, TypeError, RuntimeError, OverflowError) as err:
        raise CheckpointError(f"{path}: not a readable safetensors file ({err})") from err


def read_tensor_file(path: str | Path, checksums: Mapping[str, Any], *, recorded_in: str | Path,
                     what: str = "tensor file") -> dict[str, torch.Tensor]:
    """Read safetensors ``path`` and verify it against ``checksums`` recorded in ``recorded_in``:
    ``sha256`` (the file's bytes) and/or ``tensors_sha256`` (:func:`tensors_sha256`); at least one is
    required. Any mismatch or parse error is a :class:`CheckpointError` naming the file."""
    path = Path(path)
    file_sum, tensor_sum = checksums.get("sha256"), checksums.get("tensors_sha256")
    if not path.is_file():
        raise CheckpointError(f"{what} not found: {path}")
    if not file_sum and not tensor_sum:
        raise CheckpointError(f"{recorded_in}: records no checksum for {path}; refusing to read unverified tensors")
    blob = path.read_bytes()
    if file_sum and sha256_bytes(blob) != file_sum:
        raise CheckpointError(f"{path}: checksum does not match the one recorded in {recorded_in} "
                              "(corrupted, truncated or replaced file)")
    state = parse_tensors(blob, path)
    if tensor_sum and tensors_sha256(state) != tensor_sum:
        raise CheckpointError(f"{path}: its tensors do not match the tensors_sha256 recorded in {recorded_in} "
                              "(corrupted or replaced file)")
    return state


def checkpoint_dir(path: str | Path) -> Path:
    """``path`` as a checkpoint directory; a file given instead (its weights or header) is a clear error."""
    path = Path(path)
    if path.is_file():
        raise CheckpointError(f"{path} is a file; a checkpoint is a directory ({HEADER} + {WEIGHTS}): "
                              f"pass its directory {path.parent}")
    return path


# --- checkpoints -----------------------------------------------------------------------------------
def save_checkpoint(path: str | Path, chains: PolicyChains, *, extra: dict[str, Any] | None = None) -> Path:
    """Write ``path/weights.safetensors`` and ``path/checkpoint.json``; return ``path``."""
    path = Path(path)
    state = {k: v.detach().cpu().contiguous() for k, v in chains.modules.state_dict().items()}
    sums = write_tensor_file(path / WEIGHTS, state, {"format_version": FORMAT_VERSION, "variant": chains.variant})
    atomic_write_json(path / HEADER, {
        "format_version": FORMAT_VERSION,
        "variant": chains.variant,
        # the chains always hold their ViT, so a checkpoint runs on images (the chains it is loaded into start
        # from cached features only when load_checkpoint is asked to); checkpoints written before could lack it
        "from_cache": False,
        "config": portable_config(chains.cfg).to_dict(),
        **({"vit_weights_from": chains.cfg.vit.weights} if chains.cfg.vit.weights else {}),
        "tensors": {k: [list(v.shape), str(v.dtype).removeprefix("torch.")] for k, v in state.items()},
        "weights_sha256": sums["sha256"],
        "tensors_sha256": sums["tensors_sha256"],
        "extra": extra or {},
    })
    return path


def portable_config(cfg: ModelConfig) -> ModelConfig:
    """``cfg`` as a checkpoint records it: without ``vit.weights``, the file the ViT was initialised from —
    the checkpoint holds the ViT's weights, and that file need not exist where it is loaded."""
    return cfg.replace(vit=cfg.vit.replace(weights=None)) if cfg.vit.weights else cfg


def read_header(path: str | Path) -> dict[str, Any]:
    path = checkpoint_dir(path)
    try:
        header = read_json(path / HEADER, "checkpoint header")
    except (FileNotFoundError, ValueError) as err:
        raise CheckpointError(str(err)) from err
    if not isinstance(header, dict):
        raise CheckpointError(f"{path / HEADER}: not a checkpoint header (a JSON object)")
    for field in ("format_version", "variant", "config", "tensors"):
        if field not in header:
            raise CheckpointError(f"{path / HEADER}: missing field '{field}'")
    if header["format_version"] != FORMAT_VERSION:
        raise CheckpointError(f"{path / HEADER}: format_version {header['format_version']} "
                              f"is not supported (this code reads {FORMAT_VERSION})")
    return header


def _read_state(path: Path, header: dict[str, Any]) -> dict[str, torch.Tensor]:
    sums = {"sha256": header.get("weights_sha256"), "tensors_sha256": header.get("tensors_sha256")}
    return read_tensor_file(path / WEIGHTS, sums, recorded_in=path / HEADER, what="checkpoint weights")


def read_weights(path: str | Path) -> dict[str, torch.Tensor]:
    """The tensors of checkpoint directory ``path``, verified against the checksums of its header.

    The one way this project reads a checkpoint's weights: a corrupted, truncated, replaced or
    non-safetensors file is a :class:`CheckpointError` naming it."""
    path = checkpoint_dir(path)
    return _read_state(path, read_header(path))


def load_checkpoint(path: str | Path, *, variant: str | None = None, cfg: ModelConfig | None = None,
                    from_cache: bool | None = None, trust_code: bool = False) -> PolicyChains:
    """Build the saved variant from the saved config and load its weights.

    ``variant``/``cfg``, when given, must equal the saved ones (a clear error lists the differences).
    Components the saved config names by import path are imported only with ``trust_code=True``: a
    checkpoint is a file, and importing a path from it runs whatever code it names.
    """
    path = checkpoint_dir(path)
    header = read_header(path)
    saved_cfg = _config(header, path)
    _check_match(path, header, saved_cfg, variant, cfg)
    check_trusted(saved_cfg, trust_code, source=str(path / HEADER))
    state = _read_state(path, header)
    fc = header.get("from_cache", False) if from_cache is None else from_cache
    chains = build_policy(header["variant"], saved_cfg, from_cache=fc, trust_code=trust_code)
    _load_state(chains, state, path, allow_missing_vit=fc != header.get("from_cache", False))
    return chains


def load_weights(chains: PolicyChains, path: str | Path) -> PolicyChains:
    """Load a checkpoint into existing chains; the variant and config must match."""
    path = checkpoint_dir(path)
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
        problems += [f"config {line}  (checkpoint != requested)" for line in saved.diff(portable_config(cfg))]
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
