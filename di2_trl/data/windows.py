"""History windows over a dataset: a TorchRL replay buffer whose sampler draws whole windows of
T steps (default 12, window starts every 6 steps, as in the authors' release) and returns ``[B, T]``
batches with episode-start padding marked by ``"mask"``."""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any, ClassVar

import torch
from tensordict import NonTensorData, NonTensorStack, TensorDict, TensorDictBase
from torchrl.data import TensorDictReplayBuffer, TensorStorage
from torchrl.data.replay_buffers.samplers import Sampler
from torchrl.envs.transforms import Compose, Transform

from di2_trl import keys
from di2_trl.config import Config
from di2_trl.data.frames import FrameStore
from di2_trl.data.storage import Dataset
from di2_trl.data.transforms import DecodeFrames, RandomShift
from di2_trl.io import atomic_write_json, read_json

_SAMPLER_FILE = "window_sampler.json"


@dataclasses.dataclass
class WindowConfig(Config):
    BOUNDS: ClassVar[dict[str, str]] = {
        "pad": "[0, inf)",
        "val_fraction": "[0, 1)",
        "depth_noise": "[0, 10]",
        "prefetch": "[0, 64]",
    }
    window: int = 12  # T: steps per window
    stride: int = 6  # steps between successive window starts (release: starts 0, 6, 12, ...)
    pad: int = 11  # episode-start padding: extra windows start at -stride, -2*stride, ... >= -pad
    include_last: bool = True  # also the window ending at the episode's last step (the release drops it)
    frame_skip: int = 1  # spacing of the steps inside a window
    batch_size: int = 32  # windows per batch
    val_fraction: float = 0.1  # episodes held out per task
    split_seed: int = 0
    sample_seed: int = 0
    depth_preprocess: bool = False  # add keys.depth_in(cam) (ViT-ready depth) on the buffer side
    depth_noise: float = 0.0  # severity of the simulated sensor noise (0 = exact depth)
    instruction: bool = True  # attach the instruction strings (NonTensor [B, T])
    rgb_float: bool = True  # False: RGB stays uint8 (convert on the accelerator; 4x less host traffic)
    depth: bool = True  # False: leave the depth images out (a policy that reads none)
    prefetch: int = 0  # batches sampled ahead in background threads (torchrl ReplayBuffer prefetch)
    # training-only random-shift augmentation, pixels per camera (release: {front: 10, wrist: 4}); RGB and
    # depth of a frame shift together; needs images (not the feature cache)
    random_shift: dict[str, int] = dataclasses.field(default_factory=dict)

    def __post_init__(self) -> None:
        super().__post_init__()
        for name in ("window", "stride", "frame_skip", "batch_size"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        if self.pad < 0:
            raise ValueError(f"pad must be >= 0, got {self.pad}")
        if not 0.0 <= self.val_fraction < 1.0:
            raise ValueError(f"val_fraction must be in [0, 1), got {self.val_fraction}")
        bad = {c: p for c, p in self.random_shift.items() if c not in keys.CAMERAS or not 0 <= p <= 64}
        if bad:
            raise ValueError(f"random_shift takes {{camera: pixels in [0, 64]}} for cameras {list(keys.CAMERAS)}, "
                             f"got {bad}")


def window_table(
    starts: torch.Tensor, lengths: torch.Tensor, episodes: Sequence[int], cfg: WindowConfig
) -> tuple[torch.Tensor, torch.Tensor]:
    """Flat row indices ``[W, T]`` and validity mask ``[W, T]`` of every window of ``episodes``.

    As the authors' release (``range(0, L - T, 6)``), windows start every ``stride`` steps from the
    episode's first frame; with ``pad`` > 0 windows also start up to ``pad`` steps before it (on the
    same grid), and with ``include_last`` the window ending at the last step is added. Positions
    before the episode start repeat its first frame with mask False. ``pad=0, include_last=False``
    reproduces the release (which also drops the start ``L - T``)."""
    t, skip = cfg.window, cfg.frame_skip
    span = (t - 1) * skip + 1
    offsets = torch.arange(t, dtype=torch.int64) * skip
    idx, mask = [], []
    for e in episodes:
        s0, n = int(starts[e]), int(lengths[e])
        first = -(cfg.pad // cfg.stride) * cfg.stride
        win = torch.arange(first, max(first, n - span + 1), cfg.stride, dtype=torch.int64)
        last = n - span  # negative for an episode shorter than a window: padded
        if (cfg.include_last or win.numel() == 0) and (win.numel() == 0 or int(win[-1]) != last):
            win = torch.cat([win, torch.tensor([last])])
        pos = win[:, None] + offsets[None, :]
        mask.append(pos >= 0)
        idx.append(pos.clamp_min(0) + s0)
    if not idx:
        return torch.empty(0, t, dtype=torch.int64), torch.empty(0, t, dtype=torch.bool)
    return torch.cat(idx), torch.cat(mask)


class WindowSampler(Sampler):
    """Samples windows (uniformly with replacement, or in order for evaluation passes) and returns
    their ``B*T`` flat row indices; ``info["mask"]`` flags the padded rows."""

    def __init__(self, index: torch.Tensor, mask: torch.Tensor, *, shuffle: bool = True, seed: int = 0):
        if index.numel() == 0:
            raise ValueError("WindowSampler: no windows (empty episode selection)")
        self.index, self.mask, self.shuffle, self.seed = index, mask, shuffle, seed
        self._gen = torch.Generator().manual_seed(seed)
        self._cursor = 0

    @property
    def window(self) -> int:
        return self.index.shape[1]

    @property
    def num_windows(self) -> int:
        return self.index.shape[0]

    def sample(self, storage: Any, batch_size: int) -> tuple[torch.Tensor, dict]:
        if batch_size % self.window:
            raise ValueError(f"batch_size {batch_size} is not a multiple of the window length {self.window}")
        b = batch_size // self.window
        if self.shuffle:
            w = torch.randint(self.num_windows, (b,), generator=self._gen)
        else:
            w = (torch.arange(b) + self._cursor) % self.num_windows
            self._cursor = (self._cursor + b) % self.num_windows
        return self.index[w].reshape(-1), {keys.MASK: self.mask[w].reshape(-1)}

    def _empty(self) -> None:
        self._cursor = 0

    def state_dict(self) -> dict[str, Any]:
        return {"rng": self._gen.get_state(), "cursor": self._cursor}

    def load_state_dict(self, state_dict: dict[str, Any]) -> None:
        self._gen.set_state(state_dict["rng"])
        self._cursor = int(state_dict["cursor"])

    # ReplayBuffer.dumps/loads: the window table is rebuilt from the dataset, so the state is the order's
    # generator and cursor, stored as JSON (loading it runs no code)
    def dumps(self, path: Any) -> None:
        path = Path(path)
        path.mkdir(parents=True, exist_ok=True)
        atomic_write_json(path / _SAMPLER_FILE, {"windows": self.num_windows, "cursor": self._cursor,
                                                 "rng": self._gen.get_state().tolist()})

    def loads(self, path: Any) -> None:
        file = Path(path) / _SAMPLER_FILE
        state = read_json(file, "sampler state")
        if not isinstance(state, dict) or state.get("windows") != self.num_windows:
            got = state.get("windows") if isinstance(state, dict) else state
            raise ValueError(f"{file}: saved for {got!r} windows, this sampler has {self.num_windows}")
        try:
            self.load_state_dict({"rng": torch.tensor(state["rng"], dtype=torch.uint8), "cursor": state["cursor"]})
        except (KeyError, TypeError, ValueError, RuntimeError) as err:
            raise ValueError(f"{file}: not a window sampler's state ({type(err).__name__}: {err})") from err

    def __repr__(self) -> str:
        return f"WindowSampler(windows={self.num_windows}, T={self.window}, shuffle={self.shuffle})"


class RowStorage(TensorStorage):
    """A read-only ``TensorStorage`` whose image columns come from a compressed :class:`FrameStore`:
    ``get(index)`` returns the memory-mapped columns of those rows plus their decoded frames. With
    ``depth_rows`` (``[N]``), the columns ``remapped`` (depth) of row ``i`` are read from row ``depth_rows[i]``
    (the shuffled-depth control, :mod:`di2_trl.data.depth_controls`)."""

    def __init__(self, data: TensorDictBase, frames: FrameStore | None, frame_keys: Sequence[Any],
                 depth_rows: torch.Tensor | None = None, remapped: Sequence[Any] = ()) -> None:
        super().__init__(data)
        self.frames, self.frame_keys = frames, list(frame_keys)
        self.depth_rows, self.remapped = depth_rows, list(remapped) if depth_rows is not None else []

    def get(self, index: Any) -> TensorDictBase:
        td = super().get(index)
        rows = torch.as_tensor(index).reshape(-1) if not isinstance(index, slice) else \
            torch.arange(len(self))[index]
        moved = self.depth_rows[rows] if self.depth_rows is not None else rows
        for k in self.frame_keys:
            src = moved if k in self.remapped else rows
            td.set(k, self.frames.get(k, src).reshape(*td.batch_size, *self.frames.shape(k)))  # type: ignore[union-attr]
        for k in self.remapped:
            if k not in self.frame_keys:
                col = self._storage.get(k)
                td.set(k, torch.as_tensor(col[moved]).reshape(*td.batch_size, *col.shape[1:]))
        return td

    def set(self, *args: Any, **kwargs: Any) -> None:
        raise RuntimeError("a dataset's window storage is read-only")


class WindowReplayBuffer(TensorDictReplayBuffer):
    """``sample(B)`` -> ``[B, T]`` windows. Keys: the stored ones (RGB float32 [0,1] ``[B,T,3,H,W]``,
    depth float32 metres ``[B,T,1,H,W]``, or cached features), ``"action"`` ``[B,T,7]``,
    ``"proprio"``, ``"mask"`` bool ``[B,T]``, ``"instruction"`` NonTensor ``[B,T]``, ``("next", flags)``."""

    def __init__(
        self,
        *,
        storage: TensorStorage,
        sampler: WindowSampler,
        batch_size: int,
        transform: Transform,
        prefetch: int = 0,
        instructions: Sequence[str] | None = None,
    ):
        self.window = sampler.window
        self.windows_per_batch = batch_size
        self.instructions = list(instructions) if instructions is not None else None
        super().__init__(storage=storage, sampler=sampler, transform=transform, batch_size=batch_size * self.window,
                         prefetch=prefetch or None)

    def sample(self, batch_size: int | None = None, return_info: bool = False, **kwargs: Any) -> Any:
        b = batch_size if batch_size is not None else self.windows_per_batch
        data, info = super().sample(b * self.window, return_info=True, **kwargs)
        data = data.reshape(b, self.window)
        if self.instructions is not None:
            # a window never leaves its episode, so one string object per window (not per frame)
            tasks = data.get(keys.TASK_INDEX)[:, -1].tolist()
            per_window = [NonTensorData(self.instructions[t], batch_size=[self.window]) for t in tasks]
            data.set(keys.INSTRUCTION, NonTensorStack(*per_window, stack_dim=0))
        return (data, info) if return_info else data

    def __len__(self) -> int:
        return self._sampler.num_windows

    @property
    def num_windows(self) -> int:
        return self._sampler.num_windows


def split_episodes(ds: Dataset, val_fraction: float = 0.1, seed: int = 0) -> tuple[list[int], list[int]]:
    """Train / validation episode indices, split per task (deterministic in ``seed``). A task with a
    single episode keeps it in training."""
    tasks = ds.episode_tasks()
    gen = torch.Generator().manual_seed(seed)
    train, val = [], []
    for t in sorted(set(tasks.tolist())):
        eps = torch.nonzero(tasks == t).flatten()
        eps = eps[torch.randperm(len(eps), generator=gen)].tolist()
        k = round(val_fraction * len(eps)) if len(eps) > 1 else 0
        k = max(k, 1) if val_fraction > 0 and len(eps) > 1 else k
        val += eps[:k]
        train += eps[k:]
    return sorted(train), sorted(val)


def action_chunks(labels: torch.Tensor, starts: torch.Tensor, lengths: torch.Tensor,
                  k: int) -> tuple[torch.Tensor, torch.Tensor]:
    """``[N, k, 7]`` labels of each row and the ``k − 1`` rows after it in its episode, and the ``[N, k]`` mask that
    is False past the episode's end (those entries repeat the episode's last label: masked in the loss)."""
    n = labels.shape[0]
    row = torch.arange(n, dtype=torch.int64)
    end = torch.empty(n, dtype=torch.int64)  # the last row of each row's episode
    for s0, length in zip(starts.tolist(), lengths.tolist(), strict=True):
        end[s0: s0 + length] = s0 + length - 1
    ahead = row[:, None] + torch.arange(k, dtype=torch.int64)[None, :]
    mask = ahead <= end[:, None]
    return labels[torch.minimum(ahead, end[:, None])], mask


def make_window_buffer(
    ds: Dataset,
    episodes: Sequence[int] | None = None,
    cfg: WindowConfig | None = None,
    *,
    features: TensorDictBase | None = None,
    images: bool | None = None,
    shuffle: bool = True,
    augment: bool = True,
    extra_transforms: Sequence[Transform] = (),
    action_chunk: int = 1,
    depth_rows: torch.Tensor | None = None,
    depth_values: Mapping[Any, torch.Tensor] | None = None,
) -> WindowReplayBuffer:
    """A window buffer over ``episodes`` of ``ds`` (all by default). With ``features`` (a feature
    cache, [N] rows aligned with the dataset) the batches carry the cached keys; images are then
    left out unless ``images=True``. ``action_chunk`` = k > 1: each frame also carries the label of the next
    k − 1 steps (``"action_chunk"`` ``[k, 7]``, ``"action_chunk_mask"`` ``[k]``, :func:`action_chunks`) for a chunk
    head; the label is the expert's action where the data has it, else the executed one. The depth controls
    (:mod:`di2_trl.data.depth_controls`): ``depth_rows`` ``[N]``, the row each row reads its depth from;
    ``depth_values``, a constant per depth key of the cached features (every row reads it)."""
    cfg = cfg or WindowConfig()
    episodes = list(range(ds.num_episodes)) if episodes is None else list(episodes)
    starts, lengths = ds.episode_bounds()
    index, mask = window_table(starts, lengths, episodes, cfg)
    data: TensorDictBase = ds.data
    # compressed images (ds.frames) are decoded per batch by a RowStorage; raw ones are columns of data
    frame_keys = [k for k in (ds.frames.keys if ds.frames is not None else ()) if cfg.depth or k[0] != keys.DEPTH]
    if features is not None:
        if features.shape[0] != ds.num_steps:
            raise ValueError(f"feature cache has {features.shape[0]} rows, dataset {ds.root} has {ds.num_steps}")
        if not (images if images is not None else False):
            data = data.exclude(*[k for cam in ds.cameras for k in (keys.rgb(cam), keys.depth(cam))])
            frame_keys = []
        data = TensorDict({}, data.batch_size).update(data).update(features)
    if not cfg.depth:
        data = data.exclude(*[keys.depth(cam) for cam in ds.cameras])
    if depth_values:
        present = set(data.keys(True, True))
        absent = [k for k in depth_values if k not in present]
        if absent:
            raise ValueError(f"depth_values: the batches of dataset {ds.root} carry no {absent} (a constant depth "
                             "input replaces cached depth features)")
        data = TensorDict({}, data.batch_size).update(data)
        for k, v in depth_values.items():  # one stored value, broadcast over the rows (no copy per row)
            data.set(k, v.to(data.get(k).dtype).expand(data.batch_size[0], *v.shape))
    remapped: list[Any] = []
    if depth_rows is not None:
        from di2_trl.data.depth_controls import depth_keys

        if depth_rows.shape != (ds.num_steps,):
            raise ValueError(f"depth_rows has shape {tuple(depth_rows.shape)}, dataset {ds.root} has "
                             f"{ds.num_steps} rows")
        present = set(data.keys(True, True)) | set(frame_keys)
        remapped = [k for k in depth_keys(ds.cameras) if k in present]
    if action_chunk > 1:
        label = keys.EXPERT_ACTION if keys.EXPERT_ACTION in ds.data.keys() else keys.ACTION
        chunk, chunk_mask = action_chunks(torch.as_tensor(ds.data.get(label)).float(), starts, lengths, action_chunk)
        data = TensorDict({}, data.batch_size).update(data).update({keys.ACTION_CHUNK: chunk,
                                                                     keys.ACTION_CHUNK_MASK: chunk_mask})
    with_images = keys.rgb(ds.cameras[0]) in data.keys(True) or keys.rgb(ds.cameras[0]) in frame_keys
    tfs: list[Transform] = []
    if with_images:
        tfs.append(DecodeFrames(ds.cameras, rgb=cfg.rgb_float))
        if cfg.depth_noise > 0:
            from di2_trl.data.noise import DepthNoise

            tfs.append(DepthNoise([keys.depth(c) for c in ds.cameras], severity=cfg.depth_noise, seed=cfg.sample_seed))
        if augment and cfg.random_shift:
            tfs.append(RandomShift(cfg.random_shift, seed=cfg.sample_seed))
        if cfg.depth_preprocess:  # the model's own depth preprocessing (default PreprocessConfig), at the frame size
            from torchrl.envs.transforms import ModuleTransform

            from di2_trl.modules.config import PreprocessConfig
            from di2_trl.modules.depth_preprocess import depth_preprocess_module

            size = int(ds.manifest["cameras"][ds.cameras[0]]["height"])
            tfs.append(ModuleTransform(module=depth_preprocess_module(PreprocessConfig(), size, ds.cameras)))
    elif augment and cfg.random_shift:
        raise ValueError(f"window.random_shift {cfg.random_shift} needs images, but the batches carry cached "
                         "features (use_cache=false to train on images with augmentation)")
    tfs += list(extra_transforms)
    sampler = WindowSampler(index, mask, shuffle=shuffle, seed=cfg.sample_seed)
    storage = (RowStorage(data, ds.frames, frame_keys, depth_rows, remapped) if frame_keys or remapped
               else TensorStorage(data))
    return WindowReplayBuffer(
        storage=storage, sampler=sampler, batch_size=cfg.batch_size, transform=Compose(*tfs),
        prefetch=cfg.prefetch,
        instructions=ds.instructions if cfg.instruction else None,
    )


def make_window_buffers(
    ds: Dataset, cfg: WindowConfig | None = None, *, features: TensorDictBase | None = None
) -> tuple[WindowReplayBuffer, WindowReplayBuffer | None]:
    """(train, validation) window buffers split by episode; validation is sequential (None if empty)."""
    cfg = cfg or WindowConfig()
    train, val = split_episodes(ds, cfg.val_fraction, cfg.split_seed)
    tr = make_window_buffer(ds, train, cfg, features=features)
    va = make_window_buffer(ds, val, cfg, features=features, shuffle=False, augment=False) if val else None
    return tr, va
