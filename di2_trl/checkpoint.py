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

from pathlib import Path
from typing import Any

import torch

from di2_trl.io import atomic_write_json, read_json
from di2_trl.modules.config import ModelConfig
from di2_trl.policies import PolicyChains, build_policy, check_trusted
from di2_trl.tensors import (  # noqa: F401 - re-exported: the codec checkpoints are written with
    CheckpointError,
    encode_tensors,
    load_into,
    parse_tensors,
    read_tensor_file,
    tensors_sha256,
    write_tensor_file,
)

FORMAT_VERSION = 1
WEIGHTS = "weights.safetensors"
HEADER = "checkpoint.json"




def checkpoint_dir(path: str | Path) -> Path:
    """``path`` as a checkpoint directory; a file given instead (its weights or header) is a clear error."""
    path = Path(path)
    if path.is_file():
        raise CheckpointError(f"{path} is a file; a checkpoint is a directory ({HEADER} + {WEIGHTS}): "
                              f"pass its directory {path.parent}")
    return path


# --- where a named checkpoint is --------------------------------------------------------------------
ASSETS = Path(__file__).resolve().parent / "assets"
SHIPPED = "shipped"  # the name (init_from, di2 eval) of the packaged pre-trained RGB policy
SHIPPED_DIR = ASSETS / "pretrained_rgb"
MODEL_DIR = "model"  # <out_dir>/model: the run's final checkpoint, what the next stage starts from


def resolve_checkpoint(spec: str, what: str = "init_from") -> Path:
    """A checkpoint directory from ``spec``: "shipped", a checkpoint dir, or a run dir (its model/)."""
    path = SHIPPED_DIR if spec == SHIPPED else Path(spec)
    try:
        checkpoint_dir(path)
    except ValueError as err:
        raise ValueError(f"{what} = '{spec}': {err}") from err
    for cand in (path, path / MODEL_DIR):
        if (cand / HEADER).is_file():
            return cand
    if (path / "checkpoints" / "latest.json").is_file():
        latest = read_json(path / "checkpoints" / "latest.json", "checkpoint pointer")
        return path / "checkpoints" / latest["path"]
    hint = " (the shipped policy is missing: see di2_trl/assets/pretrained_rgb/MODEL_CARD.md)" * (spec == SHIPPED)
    raise FileNotFoundError(f"{what} = '{spec}': no checkpoint at {path} (no {HEADER} there nor in {path / MODEL_DIR})"
                            f"{hint}")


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
    # a cache-fed policy has no ViT; one built on images may take a cache-trained checkpoint's weights
    vit = (lambda k: k.startswith("vit.")) if allow_missing_vit else None
    load_into(chains.modules, state, source=path, what=f"variant '{chains.variant}'", may_lack=vit, may_drop=vit)
