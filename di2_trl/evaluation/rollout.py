"""Evaluation rollouts: the task envs as the policy sees them, the deployed policy, and
:func:`collect_episodes`, which runs them through the shared rollout driver
(:func:`di2_trl.evaluation.driver.run_episodes`: a TorchRL ``Collector`` over one env or a ``ParallelEnv`` of
workers, the driver demonstration collection uses too).

Each worker env (a :class:`TaskQueueEnv`) takes a share of the ``(task, initial state)`` episodes and
runs them one per reset, switching task envs as it goes, so workers start once per evaluation; the
collector yields complete trajectories one at a time so that each finished episode can be saved at once.
"""

from __future__ import annotations

import functools
from collections.abc import Callable, Iterator, Sequence
from typing import Any

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase, TensorDictSequential
from torchrl.envs import (
    Compose,
    EnvBase,
    InitTracker,
    TensorDictPrimer,
    TransformedEnv,
)

from di2_trl import keys
from di2_trl.envs.queue import EpisodeQueueEnv
from di2_trl.evaluation.driver import run_episodes, traj_task  # noqa: F401 - traj_task: re-exported

# what the policy keeps in the collected data: the action and its recurrent state (carried by step_mdp): every
# ("next", "history", ...) key the chain writes — the rolling window, and a chunk head's chunks and age
_KEEP = [keys.ACTION]
# depth tokens a video can show, in order of preference (the ones the fusion sees come first)
VIDEO_TOKEN_KEYS = (keys.depth_q_tokens, keys.depth_pred_tokens, keys.depth_tokens)


class DeployedPolicy(TensorDictModuleBase):
    """Runs a deployment chain on a shallow copy and writes back only ``out_keys``, so the collected
    trajectories do not carry every intermediate feature (normalised images, ViT patches, ...)."""

    def __init__(self, chain: TensorDictSequential, keep: Sequence[Any] = (), device: str | torch.device = "cpu"
                 ) -> None:
        super().__init__()
        self.device = torch.device(device)
        self.chain = chain.to(self.device)
        self.in_keys = [k for k in chain.in_keys if not (isinstance(k, tuple) and k[0] == "next")]
        state = [k for k in chain.out_keys if isinstance(k, tuple) and k[:2] == ("next", keys.HISTORY)]
        self.out_keys = [*_KEEP, *state, *keep]
        self._depth_in = [k for k in self.in_keys if isinstance(k, tuple) and k[0] == keys.DEPTH]
        self._checked = not self._depth_in

    def _check_depth(self, td: TensorDictBase) -> None:
        """A chain that reads depth, on observations without it: said once, naming the keys and the setting."""
        missing = [k for k in self._depth_in if k not in td.keys(include_nested=True)]
        if missing:
            raise ValueError(f"the policy reads {missing}, which the env's observations lack: an env made with "
                             "make_env(..., depth=False) renders no depth; evaluate a depth-reading chain with "
                             "modality 'rgbd' (its env keeps depth=True)")
        self._checked = True

    @torch.no_grad()
    def forward(self, td: TensorDictBase) -> TensorDictBase:
        if not self._checked:
            self._check_depth(td)
        # the chain's modules expect one batch dim; a ParallelEnv of VectorEnvs gives [workers, envs]
        shape = td.batch_size
        inp = td.reshape(-1).copy() if len(shape) > 1 else td.copy()
        on_device = self.device.type != "cpu"
        out = self.chain(inp.to(self.device) if on_device else inp)  # the env's observations stay on the CPU
        for k in self.out_keys:
            v = out.get(k, None)
            if v is not None:
                v = v.cpu() if on_device else v
                td.set(k, v.reshape(*shape, *v.shape[1:]) if len(shape) > 1 else v)
        return td


def video_token_keys(chain: TensorDictSequential, cams: Sequence[str]) -> list[tuple]:
    """The depth tokens the chain computes that a video shows (one key per camera), if any."""
    outs = {tuple(k) if not isinstance(k, str) else (k,) for k in chain.out_keys}
    for fn in VIDEO_TOKEN_KEYS:
        ks = [fn(c) for c in cams]
        if all(k in outs for k in ks):
            return ks
    return []


def make_task_env(task: str, env_cfg: dict[str, Any], init_seeds: Sequence[int], modality: str,
                  depth_noise: float, noise_seed: int, *, repeat_init_seeds: bool = False) -> EnvBase:
    """The env of one task as the policy sees it: no depth for ``rgb`` (the env renders none:
    ``make_env(..., depth=False)``), noisy depth if asked; a NaN/inf action ends the episode (``nonfinite_action``)
    rather than raising. ``repeat_init_seeds``: the initial states start again from the first once used up
    (see :class:`~envs.env.TabletopEnv`)."""
    from di2_trl import envs
    cfg = envs.EnvConfig.from_dict(env_cfg, source="eval env config")
    # a NaN/inf action from the policy fails its episode (failure "non-finite action") instead of the evaluation;
    # the policy cannot see what the env does not output: an RGB-only one gets an env without depth keys
    env = envs.make_env(task, cfg, init_seeds=list(init_seeds), nonfinite_action="fail",
                        repeat_init_seeds=repeat_init_seeds, depth=modality != "rgb")
    if depth_noise > 0 and modality != "rgb":
        from di2_trl.data.noise import DepthNoise

        return TransformedEnv(env, DepthNoise([keys.depth(c) for c in cfg.cameras], severity=depth_noise,
                                              seed=noise_seed))
    return env


class TaskQueueEnv(EpisodeQueueEnv):
    """An :class:`~envs.queue.EpisodeQueueEnv` of task envs as the policy sees them (:func:`make_task_env`)."""

    def __init__(self, queue: Sequence[tuple[str, int]], env_cfg: dict[str, Any], modality: str,
                 depth_noise: float = 0.0, noise_seed: int = 0, threads: int | None = None) -> None:
        factory = functools.partial(_task_env, env_cfg, modality, depth_noise, noise_seed)
        super().__init__(queue, factory, threads=threads)


def _task_env(env_cfg: dict[str, Any], modality: str, depth_noise: float, noise_seed: int, task: str,
              init_seeds: Sequence[int]) -> EnvBase:
    return make_task_env(task, env_cfg, init_seeds, modality, depth_noise, noise_seed)


def collect_episodes(
    items: Sequence[tuple[str, int]],
    chains_primer: Any,
    policy: DeployedPolicy,
    *,
    env_cfg: dict[str, Any],
    max_steps: int,
    modality: str,
    depth_noise: float,
    noise_seed: int,
    workers: int = 1,
    backend: str = "process",
    policy_factory: Callable[[], Any] | None = None,
    envs_per_worker: int = 1,
) -> Iterator[TensorDictBase]:
    """Yield one complete trajectory per ``(task, init_seed)`` in ``items`` (in completion order, each
    exactly once); the trajectory's ``task_name`` and ``init_seed`` say which it is. The episodes run
    through the shared rollout driver, :func:`di2_trl.evaluation.driver.run_episodes` (the one demonstration
    collection uses too). Each worker steps up to ``envs_per_worker`` envs (a ``VectorEnv``; the ray
    backend one), so the policy runs on batches of ``workers * envs_per_worker`` here (``parallel_env``) or
    of ``envs_per_worker`` in each worker (``process``)."""
    primer_spec = chains_primer.primers.clone()
    # a fresh primer per env (a transform has one parent); over the env the policy runs on, expanded to its
    # batch (the process and ray backends' workers put one on each of their unbatched envs)
    expand = (backend == "parallel_env" or min(workers, len(items)) <= 1
              or (backend == "process" and envs_per_worker > 1))
    transform = functools.partial(_history_transform, primer_spec, expand)
    slots = functools.partial(_slot_factory, env_cfg, modality, depth_noise, noise_seed)
    episodes = run_episodes(items, slots, policy, workers=workers, envs_per_worker=envs_per_worker,
                            transform=transform, steps_per_batch=min(16, max_steps), backend=backend,  # type: ignore[arg-type]
                            policy_factory=policy_factory)
    try:
        for _, traj in episodes:
            yield traj
    finally:
        episodes.close()


def _history_transform(primer_spec: Any, expand: bool) -> Compose:
    """``InitTracker`` (the policy's window restarts where ``is_init`` is set) + the zero history primer."""
    primer = (TensorDictPrimer(primer_spec, default_value=0.0, expand_specs=True) if expand
              else TensorDictPrimer(primer_spec, default_value=0.0))
    return Compose(InitTracker(), primer)


def _slot_factory(env_cfg: dict[str, Any], modality: str, depth_noise: float, noise_seed: int,
                  slot: int) -> Callable[[str, Sequence[int]], EnvBase]:
    """The task envs of queue env ``slot``: its depth noise is seeded per slot."""
    return functools.partial(_task_env, env_cfg, modality, depth_noise, noise_seed + 7919 * slot)
