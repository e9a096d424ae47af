"""Data-layer benchmark: collection frames/s (2 workers of ``--envs-per-worker`` envs each), stored
bytes per frame, and window sampling rate from the replay buffer with and without the frozen-feature
cache.

    python bench/bench_data.py [--size 128] [--demos 4] [--task goal/red_cube_on_plate ...] [--dataset DIR]
                               [--envs-per-worker 1 4 1 4]

Several ``--task`` run in one collection (one set of workers for all of them, as `di2 collect` does).
"""

from __future__ import annotations

import argparse
import os
import platform
import tempfile
import time
from pathlib import Path

import torch
from tensordict.nn import TensorDictModule
from torch import nn

from di2_trl import keys
from di2_trl.data.cache import build_feature_cache, load_feature_cache
from di2_trl.data.collect import CollectConfig, collect
from di2_trl.data.storage import open_dataset
from di2_trl.data.windows import WindowConfig, make_window_buffer

STEP_WINDOWS_PER_S = 32 / 0.5  # what a CPU training step consumes: batch 32 per ~0.5 s


class FrozenEncoder(nn.Module):
    """The project's ViT (di2_trl.modules.vit) on normalised RGB and preprocessed depth."""

    def __init__(self, size: int) -> None:
        super().__init__()
        from di2_trl.modules.config import PreprocessConfig, ViTConfig
        from di2_trl.modules.depth_preprocess import DepthPreprocess
        from di2_trl.modules.vit import make_vit

        pre = PreprocessConfig()
        self.vit = make_vit(ViTConfig(image_size=size)).eval()
        self.depth_pre = DepthPreprocess(pre, size)
        self.register_buffer("mean", torch.tensor(pre.mean).view(3, 1, 1))
        self.register_buffer("std", torch.tensor(pre.std).view(3, 1, 1))

    def forward(self, rf: torch.Tensor, rw: torch.Tensor, df: torch.Tensor, dw: torch.Tensor) -> tuple:
        def rgb(x: torch.Tensor) -> torch.Tensor:
            return self.vit((x - self.mean) / self.std)

        def dep(x: torch.Tensor) -> torch.Tensor:
            return self.vit(self.depth_pre(x))

        return rgb(rf), rgb(rw), dep(df), dep(dw)


def sample_rate(rb, seconds: float) -> tuple[float, float]:  # noqa: ANN001
    """(windows per wall second, windows per process-CPU second): the second one is what the buffer
    costs, independent of how loaded a shared machine is."""
    rb.sample()
    n, t0, c0 = 0, time.perf_counter(), time.process_time()
    while time.perf_counter() - t0 < seconds:
        rb.sample()
        n += rb.windows_per_batch
    return n / (time.perf_counter() - t0), n / max(time.process_time() - c0, 1e-9)


def report(name: str, rates: tuple[float, float]) -> None:
    wall, cpu = rates
    print(f"windows/s (B=32, T=12) {name}: {wall:.0f} wall ({wall / STEP_WINDOWS_PER_S:.1f}x a training step), "
          f"{cpu:.0f} per CPU-second")


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--size", type=int, default=128)
    ap.add_argument("--demos", type=int, default=4)
    ap.add_argument("--task", nargs="+", default=["goal/red_cube_on_plate"], help="suite/task ...")
    ap.add_argument("--dataset", default=None, help="reuse an existing dataset (skips the collection timing)")
    ap.add_argument("--seconds", type=float, default=5.0)
    ap.add_argument("--envs-per-worker", type=int, nargs="+", default=[4],
                    help="one collection per value, in turn (e.g. 1 4 1 4 to compare them in one run)")
    args = ap.parse_args()
    torch.set_num_threads(2)
    tmp = Path(tempfile.mkdtemp(prefix="bench_data_"))
    print(f"machine: {platform.processor() or platform.machine()}, {torch.get_num_threads()} torch threads, "
          f"torch {torch.__version__}")
    if args.dataset is None:
        cfg = CollectConfig(suite=args.task[0].split("/", 1)[0], tasks=args.task, demos=args.demos, size=args.size,
                            seed=0)
        print(f"load average before collection: {os.getloadavg()[0]:.1f} on {os.cpu_count()} CPUs")
        for i, k in enumerate(args.envs_per_worker):
            t0 = time.perf_counter()
            root = collect(cfg, tmp / f"ds{i}", workers=2, envs_per_worker=k, progress=False)
            dt = time.perf_counter() - t0
            n = open_dataset(root).num_steps
            print(f"collection: {n} frames of {len(args.task)} task(s) in {dt:.1f} s with 2 workers x {k} envs = "
                  f"{n / dt:.1f} frames/s ({args.size}x{args.size}, 2 cameras, incl. worker start-up)")
    else:
        root = Path(args.dataset)
    ds = open_dataset(root)
    h = ds.manifest["cameras"][ds.cameras[0]]["height"]
    w = ds.manifest["cameras"][ds.cameras[0]]["width"]
    total = sum(int(a["bytes"]) for a in ds.manifest["arrays"].values())
    raw = len(ds.cameras) * (3 * h * w + 2 * h * w)
    img = sum(int(a["bytes"]) for k, a in ds.manifest["arrays"].items() if k.startswith("data:rgb")
              or k.startswith("data:depth"))
    print(f"stored: {total / ds.num_steps:.0f} bytes/frame (images {img / ds.num_steps:.0f}); raw uint8 RGB + "
          f"uint16 depth = {raw} bytes/frame -> ratio {total / ds.num_steps / raw:.4f}")
    enc = TensorDictModule(
        FrozenEncoder(h),
        in_keys=[keys.rgb(c) for c in ds.cameras] + [keys.depth(c) for c in ds.cameras],
        out_keys=[keys.vit_rgb(c) for c in ds.cameras] + [keys.vit_depth(c) for c in ds.cameras],
    )
    t0 = time.perf_counter()
    build_feature_cache(ds, enc, progress=False)
    dt = time.perf_counter() - t0
    feats = load_feature_cache(ds, enc)
    fb = sum(t.numel() * t.element_size() for t in feats.values(True, True)) / ds.num_steps
    print(f"feature cache: {ds.num_steps} frames in {dt:.1f} s ({ds.num_steps / dt:.1f} frames/s), "
          f"{fb:.0f} bytes/frame fp16")
    # sampling as a data loader does it: one intra-op thread (on a loaded 2-core machine, OpenMP
    # threads in the main thread cost more than they bring; prefetch threads overlap the copies)
    torch.set_num_threads(1)
    cfg = WindowConfig(batch_size=32)
    variants = {
        "images, RGB+depth -> float32": cfg,
        "images, + depth preprocessing": cfg.replace(depth_preprocess=True),
        "images, RGB left uint8, depth -> float32": cfg.replace(rgb_float=False),
        "images, RGB+depth -> float32, prefetch 2": cfg.replace(prefetch=2),
        "images, RGB left uint8, prefetch 2": cfg.replace(rgb_float=False, prefetch=2),
        # what image-fed pre-training of the RGB policy reads (recipes/data.make_data)
        "images, RGB uint8 only (no depth)": cfg.replace(rgb_float=False, depth=False),
        "images, RGB uint8 only, prefetch 2": cfg.replace(rgb_float=False, depth=False, prefetch=2),
    }
    for name, c in variants.items():
        report(name, sample_rate(make_window_buffer(ds, cfg=c), args.seconds))
    for name, c in {"cached features": cfg, "cached features, prefetch 2": cfg.replace(prefetch=2)}.items():
        report(name, sample_rate(make_window_buffer(ds, cfg=c, features=feats), args.seconds))


if __name__ == "__main__":
    main()
