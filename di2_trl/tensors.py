"""The tensor codec and the one weights loader, on the bottom floor (no import of the project's models).

Every tensor file this project reads (a checkpoint's weights, a step's training state, an encoder's ViT) is
safetensors read through :func:`read_tensor_file`, which verifies the checksums recorded beside it and turns any
parse error into a :class:`CheckpointError` naming the file. Two checksums are recorded: ``sha256`` over the file's
bytes (written deterministically: the safetensors metadata is a single key, whose order cannot vary) and
``tensors_sha256`` over the tensors themselves (:func:`tensors_sha256`), which identifies the weights whatever file
holds them.

Every module this project loads weights into goes through :func:`load_into` — checkpoints, the init of a stage from
another run (``init_from``, ``teacher_from``), resume, and the ViT's own weights — so missing, unexpected and
misshapen tensors are checked, and named, one way.
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Callable, Iterable, Mapping
from pathlib import Path
from typing import Any

import torch
from safetensors import SafetensorError
from safetensors.torch import load as st_load
from safetensors.torch import save as st_save
from torch import nn

from di2_trl.io import atomic_write_bytes, sha256_bytes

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


def read_metadata(blob: bytes) -> dict[str, Any]:
    """The project's metadata (:func:`encode_tensors`) of safetensors ``blob``; {} when it has none."""
    try:
        size = int.from_bytes(blob[:8], "little")
        meta = json.loads(blob[8:8 + size]).get("__metadata__") or {}
        return json.loads(meta[METADATA_KEY]) if METADATA_KEY in meta else {}
    except (ValueError, KeyError, TypeError) as err:
        raise CheckpointError(f"unreadable safetensors metadata ({err})") from err


# --- the one weights loader ------------------------------------------------------------------------
Adapt = Callable[[str, torch.Tensor, torch.Tensor], torch.Tensor]  # (key, saved, own) -> the tensor to load


def _top(key: str) -> str:
    return key.split(".", 1)[0]


def load_into(module: nn.Module, state: Mapping[str, torch.Tensor], *, source: str | Path, what: str,
              only: Iterable[str] | None = None, partial: bool = False, adapt: Adapt | None = None,
              may_lack: Callable[[str], bool] | None = None, may_drop: Callable[[str], bool] | None = None,
              error: type[Exception] = CheckpointError) -> list[str]:
    """Load ``state`` into ``module`` after checking it against the module's own tensors; returns the names of the
    top-level parts (the first component of each key: ``"proj_rgb"``, ``"head"``...) it loaded.

    ``only``: load these parts only (the rest of ``state`` is ignored). ``partial``: a part that ``state`` lacks
    entirely keeps its own (fresh) tensors — how a stage starts from a checkpoint without its new modules — and a
    part of ``state`` that the module lacks is ignored; a part it loads must still be complete. ``adapt``: a known
    conversion of a saved tensor before its shape is checked. ``may_lack`` / ``may_drop``: keys the state may lack
    / the module may lack (a cache-fed policy has no ViT). Anything else missing, unexpected or misshapen is an
    ``error`` naming ``source``, ``what`` and every key at fault."""
    own = module.state_dict()
    parts = set(only) if only is not None else None
    have = {_top(k) for k in own}
    take: dict[str, torch.Tensor] = {}
    unexpected, shapes = [], []
    for key, value in state.items():
        top = _top(key)
        if (parts is not None and top not in parts) or (partial and top not in have):
            continue
        if key not in own:
            if not (may_drop and may_drop(key)):
                unexpected.append(key)
            continue
        if adapt is not None:
            value = adapt(key, value, own[key])
        if value.shape != own[key].shape:
            shapes.append(f"shape mismatch {key}: file {list(value.shape)} != model {list(own[key].shape)}")
            continue
        take[key] = value
    loaded = {_top(k) for k in take} | {_top(k) for k in unexpected}
    expected = [k for k in own if (parts is None or _top(k) in parts) and (not partial or _top(k) in loaded)]
    missing = [k for k in expected if k not in state and not (may_lack and may_lack(k))]
    if missing or unexpected or shapes:
        lines = [f"missing: {k}" for k in missing] + [f"unexpected: {k}" for k in unexpected] + shapes
        raise error(f"{source}: weights do not match {what}:\n  " + "\n  ".join(lines))
    module.load_state_dict(take, strict=False)
    return sorted({_top(k) for k in take})
