"""Demonstration datasets on disk (TED memmap + manifest), history-window replay buffers, the
frozen-feature cache, the depth codec and the depth-noise sensor model.

The simulator is imported only by :mod:`di2_trl.data.collect`; everything else reads datasets.
"""

from di2_trl.data.cache import (
    FeatureCacheMissing,
    build_feature_cache,
    encoder_key,
    list_caches,
    load_feature_cache,
)
from di2_trl.data.combine import combine_datasets
from di2_trl.data.depth_codec import decode_depth, encode_depth
from di2_trl.data.manifest import DatasetError
from di2_trl.data.noise import DepthNoise, SensorModel, depth_noise
from di2_trl.data.storage import Dataset, describe, episode_to_steps, open_dataset, write_dataset
from di2_trl.data.transforms import DecodeFrames
from di2_trl.data.windows import (
    WindowConfig,
    WindowReplayBuffer,
    WindowSampler,
    make_window_buffer,
    make_window_buffers,
    split_episodes,
    window_table,
)

__all__ = [
    "Dataset",
    "DatasetError",
    "DecodeFrames",
    "DepthNoise",
    "FeatureCacheMissing",
    "SensorModel",
    "WindowConfig",
    "WindowReplayBuffer",
    "WindowSampler",
    "build_feature_cache",
    "combine_datasets",
    "decode_depth",
    "depth_noise",
    "describe",
    "encode_depth",
    "encoder_key",
    "episode_to_steps",
    "list_caches",
    "load_feature_cache",
    "make_window_buffer",
    "make_window_buffers",
    "open_dataset",
    "split_episodes",
    "window_table",
    "write_dataset",
]
