"""A compressed dataset layout (zstd by default, or zlib) against the raw one: bytes per frame, conversion time, window
sampling (images), feature-cache build and cached sampling — measured in interleaved rounds on the
same dataset, reported as ratios; and the paper-scale dataset size it implies.

    python bench/bench_frames.py [--dataset DIR | --size 128 --demos 4 --task goal/open_drawer ...] [--rounds 3]
                                 [--layout zstd|zlib] [--cold]

``--cold`` empties the page cache (as root: ``/proc/sys/vm/drop_caches``) before each feature-cache build, as
a build meets a dataset larger than memory: every frame then comes from the disk.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import statistics
import tempfile
import time
from pathlib import Path

import torch

from di2_trl.data.cache import build_feature_cache, load_feature_cache
from di2_trl.data.collect import CollectConfig, collect
from di2_trl.data.combine import combine_datasets
from di2_trl.data.storage import open_dataset
from di2_trl.data.windows import WindowConfig, make_window_buffer
from di2_trl.modules.config import ModelConfig, ViTConfig
from di2_trl.policies import build_vit_encoder

# the paper's protocol: 40 tasks x 50 demonstrations; mean expert episode length over the four
# target suites (docs/EXPERTS.json)
PAPER_EPISODES = 40 * 50


def _mean_expert_steps() -> float:
    rows = json.loads((Path(__file__).resolve().parents[1] / "docs" / "EXPERTS.json").read_text())["rows"]
    rows = [r for r in rows if r["suite"] != "base"]
    return sum(r["mean_steps"] for r in rows) / len(rows)


def _time(fn, n: int) -> float:
    t0 = time.perf_counter()
    for _ in range(n):
        fn()
    return (time.perf_counter() - t0) / n


def _drop_page_cache() -> None:
    os.sync()
    try:
        Path("/proc/sys/vm/drop_caches").write_text("1\n")
    except OSError as err:
        raise SystemExit(f"--cold needs root to write /proc/sys/vm/drop_caches ({err})") from err


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--dataset", default=None, help="a raw dataset (default: collect one)")
    ap.add_argument("--size", type=int, default=128)
    ap.add_argument("--demos", type=int, default=4)
    ap.add_argument("--task", action="append", default=[])
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--layout", choices=("zstd", "zlib"), default="zstd")
    ap.add_argument("--batches", type=int, default=20)
    ap.add_argument("--cold", action="store_true", help="empty the page cache before each cache build (root)")
    args = ap.parse_args()
    torch.set_num_threads(2)
    tmp = Path(tempfile.mkdtemp(prefix="bench_frames_"))
    if args.dataset is None:
        tasks = args.task or ["goal/open_drawer", "goal/red_cube_on_plate"]
        cfg = CollectConfig(suite="goal", tasks=[t.split("/")[1] for t in tasks], demos=args.demos, size=args.size)
        args.dataset = collect(cfg, tmp / "raw", workers=2, progress=False)
    raw = open_dataset(args.dataset)
    t0 = time.perf_counter()
    z = combine_datasets([raw], tmp / args.layout, layout=args.layout)
    convert_s = time.perf_counter() - t0
    per_frame = {d.layout: sum(a["bytes"] for a in d.manifest["arrays"].values()) / d.num_steps for d in (raw, z)}
    size = raw.manifest["cameras"][raw.cameras[0]]["height"]
    enc = build_vit_encoder(ModelConfig(vit=ViTConfig(image_size=size, patch=16, width=64, depth=2, heads=2)))
    wcfg = WindowConfig(batch_size=16)
    rows = []
    for r in range(args.rounds):
        row = {}
        for d in (raw, z):
            buf = make_window_buffer(d, cfg=wcfg.replace(sample_seed=r))
            row[f"sample_images_ms_{d.layout}"] = 1000 * _time(buf.sample, args.batches)
            pbuf = make_window_buffer(d, cfg=wcfg.replace(sample_seed=r, prefetch=2))
            pbuf.sample()  # starts the prefetch threads
            row[f"sample_images_prefetch2_ms_{d.layout}"] = 1000 * _time(pbuf.sample, args.batches)
            cache_root = d.root / "cache"
            # overlap=True: the reader thread every build used before session 8 (the raw baseline of the issue)
            for overlap, tag in ((None, ""), *(((True, "_overlap"),) if d.layout == "raw" else ())):
                if cache_root.exists():
                    shutil.rmtree(cache_root)
                if args.cold:
                    _drop_page_cache()
                t0 = time.perf_counter()
                build_feature_cache(d, enc, progress=False, overlap=overlap)
                row[f"cache_build_s_{d.layout}{tag}"] = time.perf_counter() - t0
            fbuf = make_window_buffer(d, cfg=wcfg.replace(sample_seed=r), features=load_feature_cache(d, enc))
            row[f"sample_cached_ms_{d.layout}"] = 1000 * _time(fbuf.sample, args.batches)
        rows.append(row)

    def med(k: str) -> float:
        return statistics.median(r[k] for r in rows)

    steps = _mean_expert_steps()
    out = {
        "machine": f"{platform.node()} {platform.processor() or platform.machine()}, torch threads 2",
        "dataset": str(args.dataset), "cold_page_cache": args.cold, "frames": raw.num_steps, "image_size": size,
        "bytes_per_frame": per_frame, "bytes_ratio_raw_over_compressed": per_frame["raw"] / per_frame[z.layout],
        "convert_s": convert_s,
        "median_over_rounds": {k: med(k) for k in rows[0]},
        "ratios_compressed_over_raw": {
            "sample_images": med(f"sample_images_ms_{z.layout}") / med("sample_images_ms_raw"),
            "sample_images_prefetch2": med(f"sample_images_prefetch2_ms_{z.layout}")
            / med("sample_images_prefetch2_ms_raw"),
            "cache_build": med(f"cache_build_s_{z.layout}") / med("cache_build_s_raw"),
            "cache_build_vs_raw_overlap": med(f"cache_build_s_{z.layout}") / med("cache_build_s_raw_overlap"),
            "sample_cached": med(f"sample_cached_ms_{z.layout}") / med("sample_cached_ms_raw"),
        },
        "paper_scale_GB": {lay: per_frame[lay] * PAPER_EPISODES * steps / 1e9 for lay in per_frame},
        "paper_scale_assumption": f"{PAPER_EPISODES} episodes x {steps:.1f} steps (mean expert length, 4 suites)",
        "rounds": rows,
    }
    print(json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
