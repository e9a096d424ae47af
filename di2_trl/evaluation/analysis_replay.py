"""Replaying held-out demonstration episodes through deployment chains (open loop: every chain sees
the recorded frames, each keeps its own rolling history), and the checks that the data fit the model."""

from __future__ import annotations

import warnings
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictSequential

from di2_trl import keys
from di2_trl.checkpoint import load_checkpoint
from di2_trl.data.manifest import MANIFEST
from di2_trl.evaluation.loading import check_checkpoint
from di2_trl.io import sha256_file
from di2_trl.policies import VARIANTS, PolicyChains

COMPLETION_VARIANTS = tuple(v for v, spec in VARIANTS.items() if spec.completion)  # a depth-completion module
BYPASS_VARIANT = "di2_no_dac"  # its deployment chain is "DCM alone": the DI² chain without the codebook
_HISTORY = [keys.HISTORY_FEATURES, keys.HISTORY_LEN]


def _env_norm(env: Mapping[str, Any], source: str) -> dict[str, Any]:
    from di2_trl.envs import EnvConfig

    try:
        d = EnvConfig.from_dict(dict(env), source=source).to_dict()
    except ValueError as err:
        raise ValueError(f"{source}: unreadable env config: {err}") from err
    d.pop("max_steps", None)  # an evaluation-time limit, not a property of the frames
    return d


def check_dataset_env(ds: Any, header: Mapping[str, Any], ckpt: Path) -> None:
    """The dataset's frames must come from the env config the checkpoint was trained on."""
    man_env = ds.manifest.get("env")
    if not isinstance(man_env, dict):
        raise ValueError(f"{ds.root}: the dataset records no env config (manifest 'env'); cannot check that it "
                         f"matches the checkpoint {ckpt}")
    ck_env = (header.get("extra") or {}).get("env")
    if not isinstance(ck_env, dict) or not ck_env:
        warnings.warn(f"{ckpt}: the checkpoint records no env config (extra['env']); not checking the dataset "
                      f"{ds.root} against it", stacklevel=2)
        return
    a = _env_norm(man_env, f"{ds.root} manifest")
    b = _env_norm(ck_env, f"{ckpt} extra['env']")
    diff = [f"{k}: dataset {a.get(k)!r} != checkpoint {b.get(k)!r}" for k in sorted(set(a) | set(b))
            if a.get(k) != b.get(k)]
    if diff:
        raise ValueError(f"{ds.root}: the dataset comes from another env config than the checkpoint {ckpt}:\n  "
                         + "\n  ".join(diff))


def load_completion_checkpoint(path: str | Path, what: str, *,
                               trust_code: bool = False) -> tuple[PolicyChains, dict[str, Any]]:
    """A checkpoint with a depth-completion module (DI² and its ablations), loaded for analysis
    (weights verified; ``trust_code``: import the components its config names by import path)."""
    path = Path(path)
    header = check_checkpoint(path, "rgbd")
    if header["variant"] not in COMPLETION_VARIANTS:
        raise ValueError(f"{path}: variant '{header['variant']}' predicts no depth; {what} needs one of "
                         f"{list(COMPLETION_VARIANTS)}")
    chains = load_checkpoint(path, from_cache=False, trust_code=trust_code)
    chains.modules.eval()
    return chains, header


def codebook_bypass_chain(chains: PolicyChains) -> TensorDictSequential | None:
    """DCM alone: the RGB-only chain fusing the DCM's tokens without the codebook (None without one).

    That chain is the deployment chain of ``di2_no_dac`` (DCM, no codebook) over this model's modules: it is
    built with the public :func:`~di2_trl.policies.build_policy` and given these chains' weights (shared,
    not copied), so it needs nothing private of the policy builder."""
    if not (chains.spec.codebook and chains.spec.completion):
        return None
    from di2_trl.policies import build_policy, component_choice

    cfg = chains.cfg
    # di2_mlp: the variant, not the config, says MLP; the twin must build the same DCM
    name, args = component_choice("dcm", cfg, chains.spec)
    if component_choice("dcm", cfg, VARIANTS[BYPASS_VARIANT]) != (name, args):
        cfg = cfg.replace(components={**cfg.components, "dcm": {"target": name, **args} if args else name})
    with torch.random.fork_rng(devices=[]):  # a fresh init must not move the caller's RNG
        # the import paths of cfg were already imported (or refused) when ``chains`` were built
        twin = build_policy(BYPASS_VARIANT, cfg, from_cache=chains.from_cache, trust_code=True)
    state = {k: v for k, v in chains.modules.state_dict().items() if not k.startswith("codebook.")}
    twin.modules.load_state_dict(state, strict=True, assign=True)
    twin.modules.eval()
    return twin.deploy


# ------------------------------------------------------------------------------- held-out episodes
SPLIT_KEY = "split"  # checkpoint.json extra[SPLIT_KEY]: written by recipes.common.checkpoint_extra


@dataclass(frozen=True)
class HeldOutSplit:
    """The validation split a training run held out, as its checkpoint records it (``extra["split"]``):
    ``di2_trl.data.windows.split_episodes(ds, val_fraction, split_seed)`` of the dataset whose
    ``manifest.json`` has sha256 ``dataset_sha256``, which gave ``episodes``."""

    val_fraction: float = 0.1
    split_seed: int = 0
    dataset_sha256: str = ""
    episodes: tuple[int, ...] = ()

    @property
    def key(self) -> tuple[float, int]:
        return self.val_fraction, self.split_seed


def training_split(header: Mapping[str, Any], source: str = "checkpoint") -> HeldOutSplit:
    """The held-out split recorded in a checkpoint's header (``extra["split"]``).

    Checkpoints written before that record existed fall back, with a ``FutureWarning``, to the training
    run's config embedded in the header (``extra["run_config"]["window"]``, else ``WindowConfig``'s
    defaults: 10 %, seed 0); that fallback is deprecated and will go."""
    extra = header.get("extra") or {}
    rec = extra.get(SPLIT_KEY)
    if isinstance(rec, Mapping):
        try:
            return HeldOutSplit(float(rec["val_fraction"]), int(rec["split_seed"]), str(rec.get("dataset_sha256", "")),
                                tuple(int(e) for e in rec.get("heldout_episodes", ())))
        except (KeyError, TypeError, ValueError) as err:
            raise ValueError(f"{source}: unreadable extra['{SPLIT_KEY}'] {dict(rec)!r}: {err}") from None
    warnings.warn(f"{source}: the checkpoint records no held-out split (extra['{SPLIT_KEY}'], written since this "
                  "release); recomputing it from the training run's config in extra['run_config'] — deprecated, "
                  "retrain or pass --episodes", FutureWarning, stacklevel=2)
    window = (extra.get("run_config") or {}).get("window") or {}
    return HeldOutSplit(float(window.get("val_fraction", 0.1)), int(window.get("split_seed", 0)))


def heldout_episodes(ds: Any, episodes: Sequence[int] | None, max_episodes: int,
                     split: HeldOutSplit | None = None) -> list[int]:
    """``episodes`` if given, else the split's held-out episodes: those it recorded when ``ds`` is the
    dataset it was drawn from (same ``manifest.json``), else ``split_episodes`` with its fraction and seed."""
    if episodes:
        bad = [e for e in episodes if not 0 <= e < ds.num_episodes]
        if bad:
            raise ValueError(f"{ds.root}: episodes {bad} out of range (dataset has {ds.num_episodes})")
        return list(episodes)[:max_episodes] if max_episodes else list(episodes)
    split = split or HeldOutSplit()
    if split.dataset_sha256 and split.dataset_sha256 == sha256_file(Path(ds.root) / MANIFEST):
        val = list(split.episodes)
    else:
        from di2_trl.data.windows import split_episodes

        _, val = split_episodes(ds, split.val_fraction, split.split_seed)
    if not val:
        raise ValueError(f"{ds.root}: no held-out episodes (validation split of {split.val_fraction} is empty); "
                         "pass episode indices")
    return val[:max_episodes] if max_episodes else val


def episode_frames(ds: Any, index: int) -> tuple[TensorDict, str]:
    ep = ds.episode(index)
    task_index = int(ep.get(keys.TASK_INDEX)[0])
    return ep, ds.instructions[task_index]


@torch.no_grad()
def replay(chains: Mapping[str, TensorDictSequential], ep: TensorDictBase, instruction: str,
           record: Mapping[str, Sequence[Any]]) -> dict[str, TensorDict]:
    """Run every chain over the episode's frames; returns per chain the ``record`` keys stacked ``[L]``."""
    obs_keys = [k for k in ep.keys(True, True) if isinstance(k, tuple) and k[0] in (keys.RGB, keys.DEPTH)]
    obs_keys.append(keys.PROPRIO)
    n = ep.shape[0]
    out: dict[str, list[TensorDict]] = {name: [] for name in chains}
    state: dict[str, TensorDict | None] = {name: None for name in chains}
    for t in range(n):
        frame = ep[t : t + 1].select(*obs_keys, strict=False)
        frame.set_non_tensor(keys.INSTRUCTION, instruction)
        for name, chain in chains.items():
            td = frame.copy()
            td.set(keys.IS_INIT, torch.tensor([[t == 0]]))
            if state[name] is not None:
                td.update(state[name])
            td = chain(td)
            state[name] = td.get("next").select(*_HISTORY)
            out[name].append(td.select(*record[name], strict=False))
    return {name: torch.cat(v, 0) for name, v in out.items()}
