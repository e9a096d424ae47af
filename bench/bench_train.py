"""Training throughput of every stage: windows per second with the frozen-feature cache and without
(images through the frozen ViT every step), and the share of a step spent waiting for data.

    python bench/bench_train.py                       # a synthetic 64 px dataset, the shipped model size
    python bench/bench_train.py --data runs/data/base_64 --steps 10
    python bench/bench_train.py --only pretrain --peer --steps 30 --batch-size 16   # + the CNN peer (cnn_peer.yaml)

Prints a Markdown table (the one in docs/BENCHMARKS.md, "## Training"). Measures, never asserts.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import torch

from di2_trl.config import load_yaml
from di2_trl.recipes.common import CONFIG_DIR, RunConfig
from di2_trl.recipes.train_stage import run_stage, stage_parts
from di2_trl.stages import STAGES as TABLE
from di2_trl.train.distributed import DistInfo
from di2_trl.train.loop import total_loss

# every stage of the table, with the variant it is timed on (the baselines: plain and with a distillation term)
STAGES = [(name, {"rgb": "rgb", "di2": "di2"}.get(stage.family, "rgb")) for name, stage in TABLE.items()]
STAGES.append(("baseline", "cmkd"))


def time_stage(cfg: RunConfig, steps: int) -> dict[str, float]:
    run = stage_parts(cfg, DistInfo())  # the loop's own setup: model, data, trainable set, loss
    data, loss_module, params = run.data, run.loss, run.params
    opt = torch.optim.AdamW(params, lr=1e-4)
    loss_module.train()
    wait = busy = 0.0
    parts = {"forward": 0.0, "backward": 0.0, "optimizer": 0.0}
    for i in range(steps + 1):  # the first step warms up allocators: not counted
        t0 = time.perf_counter()
        batch = data.train.sample()
        t1 = time.perf_counter()
        loss = total_loss(loss_module(batch))
        tf = time.perf_counter()
        opt.zero_grad(set_to_none=True)
        loss.backward()
        tb = time.perf_counter()
        opt.step()
        t2 = time.perf_counter()
        if i:
            wait, busy = wait + t1 - t0, busy + t2 - t1
            for k, dt in (("forward", tf - t1), ("backward", tb - tf), ("optimizer", t2 - tb)):
                parts[k] += dt
    windows = steps * cfg.train.batch_size
    return {"windows_per_s": windows / (wait + busy), "data_wait_frac": wait / (wait + busy),
            "step_s": (wait + busy) / steps, **{f"{k}_ms": 1000 * v / steps for k, v in parts.items()},
            "trainable": sum(p.numel() for p in params)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", default=None, help="dataset dir (default: a synthetic 64 px dataset)")
    ap.add_argument("--steps", type=int, default=5)
    ap.add_argument("--batch-size", type=int, default=8)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--size", type=int, default=64, help="image size of the synthetic dataset")
    ap.add_argument("--model", action="append", default=[], metavar="KEY=VALUE",
                    help="model config override of the (fresh) pre-trained policy, e.g. vit.depth=4")
    ap.add_argument("--only", action="append", default=[], help="stage(s) to time (default: all)")
    ap.add_argument("--peer", action="store_true",
                    help="also time recipes/configs/cnn_peer.yaml: pre-training a CNN end to end on images")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    tmp = Path(tempfile.mkdtemp(prefix="bench_train_"))
    data = args.data
    if data is None:
        from di2_trl.data.synthetic import make_synthetic_dataset

        data = str(make_synthetic_dataset(tmp / "data", episodes_per_task=4, tasks=2, lengths=(60, 80), size=args.size))
    common = [f"datasets=[{data}]", f"train.batch_size={args.batch_size}", "train.steps=1", "train.logger=none"]
    # a (1-step) pre-trained policy of the shipped size to start the later stages from
    model = [f"model.{m}" for m in args.model]
    pre = run_stage(load_yaml(RunConfig, CONFIG_DIR / "pretrain.yaml", [*common, *model, f"out_dir={tmp / 'pre'}"]))
    warm = run_stage(load_yaml(RunConfig, CONFIG_DIR / "warmup.yaml",
                               [*common, f"init_from={pre}", f"out_dir={tmp / 'warm'}"]))
    rows = []
    for stage, variant in STAGES:
        if args.only and stage not in args.only:
            continue
        file = "baseline" if stage == "baseline" else stage
        over = [*common, f"variant={variant}", f"out_dir={tmp / stage}"]
        over.append(f"init_from={pre if stage in ('pretrain', 'warmup', 'baseline') else warm}")
        if stage == "pretrain":
            over += ["init_from=", *model]
        if variant == "cmkd":
            over.append(f"teacher_from={warm}")
        res = {}
        for cache in (True, False):
            cfg = load_yaml(RunConfig, CONFIG_DIR / f"{file}.yaml", [*over, f"use_cache={str(cache).lower()}"])
            res[cache] = time_stage(cfg, args.steps)
        rows.append((f"{stage} ({variant})", res))
        c, n = res[True], res[False]
        print(f"{stage:9s} {variant:5s} cache {c['windows_per_s']:8.1f} win/s (wait {100 * c['data_wait_frac']:.1f}%)"
              f"  images {n['windows_per_s']:7.1f} win/s (wait {100 * n['data_wait_frac']:.1f}%)"
              f"  speed-up {c['windows_per_s'] / n['windows_per_s']:.1f}x", flush=True)
    if args.peer:  # the CNN trains, so it has no cached row: images only
        cfg = load_yaml(RunConfig, CONFIG_DIR / "cnn_peer.yaml", [*common, f"out_dir={tmp / 'peer'}"])
        n = time_stage(cfg, args.steps)
        print(f"pretrain  cnn peer (images, CNN trained) {n['windows_per_s']:7.1f} win/s "
              f"({1 / n['step_s']:.2f} steps/s at batch {cfg.train.batch_size}, wait {100 * n['data_wait_frac']:.1f}%; "
              f"forward {n['forward_ms']:.0f} ms, backward {n['backward_ms']:.0f} ms; {n['trainable']:,} trainable)",
              flush=True)
    print("\n| stage | windows/s, cache | windows/s, images | speed-up | data wait, cache | data wait, images |")
    print("|---|---|---|---|---|---|")
    for name, res in rows:
        c, n = res[True], res[False]
        print(f"| {name} | {c['windows_per_s']:.1f} | {n['windows_per_s']:.1f} | "
              f"{c['windows_per_s'] / n['windows_per_s']:.1f}× | {100 * c['data_wait_frac']:.1f}% | "
              f"{100 * n['data_wait_frac']:.1f}% |")
    print("\nWhere a cached step goes (ms per step; trainable parameters):\n")
    print("| stage | forward | backward | optimizer | trainable parameters |")
    print("|---|---|---|---|---|")
    for name, res in rows:
        c = res[True]
        print(f"| {name} | {c['forward_ms']:.1f} | {c['backward_ms']:.1f} | {c['optimizer_ms']:.1f} | "
              f"{c['trainable']:,} |")


if __name__ == "__main__":
    main()
