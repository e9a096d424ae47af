"""``make_eval_env``: a task's TorchRL env as a checkpoint's policy sees it in evaluation, for stock TorchRL
(``env.rollout(policy=...)``, a ``Collector``, ``check_env_specs``) without hand wiring."""

from __future__ import annotations

from pathlib import Path

from torchrl.envs import Compose, InitTracker, TransformedEnv

from di2_trl.evaluation.loading import LoadedPolicy, load_for_eval, make_env_config
from di2_trl.evaluation.rollout import make_task_env
from di2_trl.evaluation.runner import MAX_TRIALS


def make_eval_env(
    checkpoint: str | Path | LoadedPolicy,
    task: str,
    *,
    modality: str = "rgb",
    trials: int = MAX_TRIALS,
    height: int | None = None,
    width: int | None = None,
    max_steps: int | None = None,
    depth_noise: float = 0.0,
    noise_seed: int = 0,
    trust_code: bool = False,
) -> TransformedEnv:
    """The env of ``task`` (``suite/task``) with every transform the checkpoint's deployment chain needs.

    ``checkpoint``: ``"shipped"``, a checkpoint directory, a run directory (its final ``model/``) or what
    :func:`~di2_trl.evaluation.loading.load_for_eval` returned (then ``modality`` and ``trust_code`` are
    its own). The env is built from the env config the checkpoint was trained in (``extra["env"]`` of its
    header: image size, cameras, control, placement), with ``max_steps`` overriding the step limit; a task
    the checkpoint was not trained on gets that same config. On top: no depth for ``modality="rgb"`` (the env
    renders none, ``make_env(..., depth=False)``: the policy cannot see depth), ``depth_noise`` on it for
    ``"rgbd"``, ``InitTracker`` (``is_init``, where the policy's history restarts) and the policy's zero-history
    primer. Resets run the first ``trials`` of the task's fixed evaluation initial states in order, then start
    again from the first, so that a rollout, ``check_env_specs`` or a collector never runs out of them.

    ``height`` / ``width``: only the size the policy was trained at is taken; another is refused, since the
    policy would see frames resized to its ViT, unlike any it was trained on."""
    loaded = checkpoint if isinstance(checkpoint, LoadedPolicy) else load_for_eval(
        checkpoint, modality, trust_code=trust_code)
    if not 1 <= trials <= MAX_TRIALS:
        raise ValueError(f"trials must be in [1, {MAX_TRIALS}] (the fixed evaluation initial states), got {trials}")
    if depth_noise < 0 or (depth_noise > 0 and loaded.modality == "rgb"):
        raise ValueError(f"depth_noise must be >= 0 and needs modality 'rgbd' (the RGB-only policy sees no depth), "
                         f"got {depth_noise} with modality {loaded.modality!r}")
    from di2_trl import envs

    spec = envs.get_task(task)  # ValueError listing the valid tasks
    cfg = make_env_config(loaded.env, max_steps=max_steps, cameras=tuple(loaded.chains.cfg.cameras),
                          source=str(loaded.path))
    want = (cfg.height, cfg.width)
    got = (height or cfg.height, width or cfg.width)
    if got != want:
        where = "its env config (extra['env'])" if loaded.env_recorded else "its ViT's image size"
        raise ValueError(f"{loaded.path}: the policy takes {want[0]}x{want[1]} frames ({where}); "
                         f"{got[0]}x{got[1]} is refused (they would reach its ViT resized to "
                         f"{loaded.chains.cfg.vit.image_size} px, unlike any frame it was trained on)")
    env = make_task_env(spec.name, cfg.to_dict(), list(spec.eval_seeds[:trials]), loaded.modality, depth_noise,
                        noise_seed, repeat_init_seeds=True)
    if not isinstance(env, TransformedEnv):
        return TransformedEnv(env, Compose(InitTracker(), loaded.chains.make_tensordict_primer()))
    # one flat TransformedEnv (TorchRL would unwrap a nested one, with a warning)
    env.append_transform(InitTracker())
    env.append_transform(loaded.chains.make_tensordict_primer())
    return env
