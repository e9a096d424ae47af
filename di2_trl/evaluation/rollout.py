"""Evaluation rollouts through a TorchRL ``Collector`` over one env or a ``ParallelEnv`` of workers.

Each worker env takes its share of the task's evaluation initial states as its ``init_seeds`` queue;
the collector yields complete trajectories one at a time (``trajs_per_batch=1, traj_format="cat"``)
so that each finished episode can be saved at once.
"""

from __future__ import annotations

import functools
from collections.abc import Callable, Iterator, Sequence
from typing import Any

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase, TensorDictSequential
from torchrl.collectors import Collector
from torchrl.envs import (
    Compose,
    EnvBase,
    ExcludeTransform,
    InitTracker,
    ParallelEnv,
    RemoveEmptySpecs,
    TensorDictPrimer,
    TransformedEnv,
)
from torchrl.envs.utils import ExplorationType

from di2_trl import keys

# what the policy keeps in the collected data: the action, its rolling history (carried by step_mdp)
_KEEP = [keys.ACTION, ("next", *keys.HISTORY_FEATURES), ("next", *keys.HISTORY_LEN)]
# depth tokens a video can show, in order of preference (the ones the fusion sees come first)
VIDEO_TOKEN_KEYS = (keys.depth_q_tokens, keys.depth_pred_tokens, keys.depth_tokens)


class DeployedPolicy(TensorDictModuleBase):
    """Runs a deployment chain on a shallow copy and writes back only ``out_keys``, so the collected
    trajectories do not carry every intermediate feature (normalised images, ViT patches, ...)."""

    def __init__(self, chain: TensorDictSequential, keep: Sequence[Any] = ()) -> None:
        super().__init__()
        self.chain = chain
        self.in_keys = [k for k in chain.in_keys if not (isinstance(k, tuple) and k[0] == "next")]
        self.out_keys = list(_KEEP) + list(keep)

    @torch.no_grad()
    def forward(self, td: TensorDictBase) -> TensorDictBase:
        out = self.chain(td.copy())
        for k in self.out_keys:
            v = out.get(k, None)
            if v is not None:
                td.set(k, v)
        return td


def video_token_keys(chain: TensorDictSequential, cams: Sequence[str]) -> list[tuple]:
    """The depth tokens the chain computes that a video shows (one key per camera), if any."""
    outs = {tuple(k) if not isinstance(k, str) else (k,) for k in chain.out_keys}
    for fn in VIDEO_TOKEN_KEYS:
        ks = [fn(c) for c in cams]
        if all(k in outs for k in ks):
            return ks
    return []


def make_worker_env(task: str, env_cfg: dict[str, Any], init_seeds: Sequence[int], modality: str,
                    depth_noise: float, noise_seed: int, threads: int = 1) -> EnvBase:
    """One evaluation env (picklable through functools.partial, for ParallelEnv workers)."""
    import envs

    torch.set_num_threads(threads)
    cfg = envs.EnvConfig.from_dict(env_cfg, source="eval env config")
    env = envs.make_env(task, cfg, init_seeds=list(init_seeds))
    depth_keys = [keys.depth(c) for c in cfg.cameras]
    if modality == "rgb":
        # the policy cannot see what the env does not output (the emptied "depth" entry goes too)
        return TransformedEnv(env, Compose(ExcludeTransform(*depth_keys), RemoveEmptySpecs()))
    if depth_noise > 0:
        from di2_trl.data.noise import DepthNoise

        return TransformedEnv(env, DepthNoise(depth_keys, severity=depth_noise, seed=noise_seed))
    return env


def split_seeds(seeds: Sequence[int], workers: int, pad: int) -> list[list[int]]:
    """Round-robin shares of ``seeds``; each share is padded with repeats of its last seed so that a
    worker that finishes first keeps resetting (those extra episodes are discarded) instead of
    exhausting its queue while the others finish."""
    workers = max(1, min(workers, len(seeds)))
    shares = [list(seeds[w::workers]) for w in range(workers)]
    return [s + [s[-1]] * pad for s in shares]


def collect_episodes(
    task: str,
    seeds: Sequence[int],
    chains_primer: Any,
    policy: DeployedPolicy,
    *,
    env_cfg: dict[str, Any],
    max_steps: int,
    modality: str,
    depth_noise: float,
    noise_seed: int,
    workers: int = 1,
    env_factory: Callable[..., EnvBase] = make_worker_env,
) -> Iterator[TensorDictBase]:
    """Yield one complete trajectory per seed in ``seeds`` (in completion order, each exactly once)."""
    pending = set(int(s) for s in seeds)
    if not pending:
        return
    # a worker that runs out of real episodes may at most do one-step episodes while the others finish
    pad = len(pending) * max_steps + 2
    shares = split_seeds(list(seeds), workers, pad)
    fns = [functools.partial(env_factory, task, env_cfg, share, modality, depth_noise, noise_seed + w)
           for w, share in enumerate(shares)]
    base: EnvBase = fns[0]() if len(fns) == 1 else ParallelEnv(len(fns), fns, mp_start_method="spawn")
    # the primer is shared by every task's env: each gets its own copy (a transform has one parent)
    primer = TensorDictPrimer(chains_primer.primers.clone(), default_value=0.0, expand_specs=True)
    extra = [InitTracker(), primer]
    if isinstance(base, TransformedEnv):
        for t in extra:
            base.append_transform(t)
        env = base
    else:
        env = TransformedEnv(base, Compose(*extra))
    per_batch = len(fns) * min(16, max_steps)
    collector = Collector(env, policy, frames_per_batch=per_batch, total_frames=-1, trajs_per_batch=1,
                          traj_format="cat", exploration_type=ExplorationType.DETERMINISTIC)
    try:
        for traj in collector:
            seed = int(traj.get(keys.INIT_SEED)[0])
            if seed not in pending:
                continue  # a padding repeat
            pending.discard(seed)
            yield traj
            if not pending:
                break
    finally:
        collector.shutdown()
        if not env.is_closed:
            env.close()
