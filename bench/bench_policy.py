"""Control-step latency of the deployment chains at batch 1 with the rolling history (default CPU size, or the
shipped policy's with ``--shipped``), for the LSTM head and the chunk head with temporal ensembling (``--heads``).

    python bench/bench_policy.py [--threads 2] [--steps 200] [--variants rgb di2] [--shipped] [--heads lstm chunk]
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import time

import torch
from tensordict import TensorDict

from di2_trl import keys
from di2_trl.modules.config import ModelConfig
from di2_trl.policies import build_policy, count_parameters


def frame(cfg: ModelConfig, size: int = 128) -> TensorDict:
    td = TensorDict({}, batch_size=[1])
    for c in cfg.cameras:
        td[keys.rgb(c)] = torch.randint(0, 256, (1, 3, size, size), dtype=torch.uint8)
    td[keys.PROPRIO] = torch.randn(1, 15)
    td[keys.IS_INIT] = torch.zeros(1, 1, dtype=torch.bool)
    td.set_non_tensor(keys.INSTRUCTION, "put the red block in the bowl")
    return td


class Runner:
    """One variant's deployment chain, stepping with its own rolling history."""

    def __init__(self, variant: str, cfg: ModelConfig, size: int = 128) -> None:
        self.chains = build_policy(variant, cfg)
        self.size = size
        self.chains.deploy.eval()
        self.cfg = cfg
        self.td = frame(cfg, size)
        self.times: list[float] = []
        self.cpu: list[float] = []

    @torch.no_grad()
    def step(self, record: bool) -> None:
        c0, t0 = time.process_time(), time.perf_counter()
        out = self.chains.deploy(self.td)
        dt, dc = time.perf_counter() - t0, time.process_time() - c0
        # carry the recurrent state (rolling window; a chunk head's chunks and age) to the next step, as step_mdp would
        nxt = frame(self.cfg, self.size)
        nxt.set(keys.HISTORY, out.get(("next", keys.HISTORY)))
        self.td = nxt
        if record:
            self.times.append(dt * 1e3)
            self.cpu.append(dc * 1e3)


def train_step_ms(variant: str, stage: str, cfg: ModelConfig, batch: int, steps: int = 5) -> float:
    """Median forward + backward + AdamW step on cached ViT features, [batch, T] windows."""
    from di2_trl.objectives import make_loss, total_loss
    from di2_trl.policies import set_trainable

    chains = build_policy(variant, cfg, from_cache=True)
    chains.train.train()
    opt = torch.optim.AdamW(set_trainable(chains, stage), lr=1e-4)
    loss_fn = make_loss(variant, stage, chains)
    T, n = cfg.head.window, (cfg.vit.image_size // cfg.vit.patch) ** 2
    td = TensorDict({}, batch_size=[batch, T])
    for c in cfg.cameras:
        td[keys.vit_rgb(c)] = torch.randn(batch, T, n, cfg.vit.width).half()
        td[keys.vit_depth(c)] = torch.randn(batch, T, n, cfg.vit.width).half()
    td[keys.ACTION] = torch.rand(batch, T, 7) * 2 - 1
    td[keys.MASK] = torch.ones(batch, T, dtype=torch.bool)
    td.set_non_tensor(keys.INSTRUCTION, "put the red block in the bowl")
    times = []
    for _ in range(steps + 1):
        t0 = time.perf_counter()
        loss = total_loss(loss_fn(td.clone()))
        opt.zero_grad()
        loss.backward()
        opt.step()
        times.append((time.perf_counter() - t0) * 1e3)
    return statistics.median(times[1:])


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--steps", type=int, default=200)
    ap.add_argument("--variants", nargs="+", default=["rgb", "di2", "di2_no_dac", "rgbd"])
    ap.add_argument("--train-batch", type=int, default=0, help="also time a training step on [B, 12] windows")
    ap.add_argument("--shipped", action="store_true", help="the shipped policy's size (its checkpoint's config)")
    ap.add_argument("--heads", nargs="+", default=["lstm"], choices=["lstm", "chunk"],
                    help="chunk: the chunk head (head.chunk) with ACT's temporal ensembling")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    cfg, size = ModelConfig(), 128
    if args.shipped:
        from di2_trl.checkpoint import read_header
        from di2_trl.recipes.weights import SHIPPED_DIR

        cfg = ModelConfig.from_dict(read_header(SHIPPED_DIR)["config"], source=str(SHIPPED_DIR))
        size = cfg.vit.image_size
    print(f"machine: {platform.processor() or platform.machine()}, {os.cpu_count()} cores, load "
          f"{os.getloadavg()[0]:.1f}, torch {torch.__version__}, threads {args.threads}, steps {args.steps}")
    runners = {(v if h == "lstm" else f"{v}+chunk{cfg.head.chunk}"): Runner(
        v, cfg if h == "lstm" else cfg.replace(components={**cfg.components, "head": "chunk"}), size)
        for v in args.variants for h in args.heads}
    # interleave the variants step by step so that they all see the same machine load
    for i in range(args.steps + 20):
        for r in runners.values():
            r.step(record=i >= 20)
    res = {}
    for v, r in runners.items():
        t = sorted(r.times)
        res[v] = statistics.median(t)
        cpu = statistics.median(r.cpu)
        print(f"{v:18s} wall median {res[v]:6.2f} ms  min {t[0]:6.2f}  p90 {t[int(0.9 * len(t))]:6.2f}  "
              f"| process CPU median {cpu:6.2f} ms  | params {count_parameters(r.chains.modules) / 1e6:.2f} M")
    if "rgb" in res and "di2" in res:
        print(f"di2 (DCM + DAC) overhead over rgb: {100 * (res['di2'] / res['rgb'] - 1):+.1f} % (wall median)")
    if args.train_batch:
        for variant, stage in [("rgb", "pretrain"), ("di2", "warmup"), ("di2", "align"), ("di2", "codebook"),
                               ("di2", "finetune")]:
            ms = train_step_ms(variant, stage, cfg, args.train_batch)
            shape = f"[{args.train_batch}, {cfg.head.window}]"
            print(f"train step {variant}/{stage}, cached features, {shape}: {ms:.0f} ms")


if __name__ == "__main__":
    main()
