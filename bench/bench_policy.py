"""Control-step latency of the deployment chains at batch 1 with the rolling history (default CPU size).

    python bench/bench_policy.py [--threads 2] [--steps 200] [--variants rgb di2]
"""

from __future__ import annotations

import argparse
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

    def __init__(self, variant: str, cfg: ModelConfig) -> None:
        self.chains = build_policy(variant, cfg)
        self.chains.deploy.eval()
        self.cfg = cfg
        self.td = frame(cfg)
        self.times: list[float] = []

    @torch.no_grad()
    def step(self, record: bool) -> None:
        t0 = time.perf_counter()
        out = self.chains.deploy(self.td)
        dt = time.perf_counter() - t0
        # carry the rolling history to the next step, as step_mdp would
        nxt = frame(self.cfg)
        nxt.set(keys.HISTORY_FEATURES, out.get(("next", *keys.HISTORY_FEATURES)))
        nxt.set(keys.HISTORY_LEN, out.get(("next", *keys.HISTORY_LEN)))
        self.td = nxt
        if record:
            self.times.append(dt * 1e3)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--steps", type=int, default=200)
    ap.add_argument("--variants", nargs="+", default=["rgb", "di2", "di2_no_dac", "rgbd"])
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    cfg = ModelConfig()
    print(f"machine: {platform.processor() or platform.machine()}, torch {torch.__version__}, "
          f"threads {args.threads}, steps {args.steps}")
    runners = {v: Runner(v, cfg) for v in args.variants}
    # interleave the variants step by step so that they all see the same machine load
    for i in range(args.steps + 20):
        for r in runners.values():
            r.step(record=i >= 20)
    res = {}
    for v, r in runners.items():
        t = sorted(r.times)
        res[v] = statistics.median(t)
        print(f"{v:12s} median {res[v]:6.2f} ms  min {t[0]:6.2f} ms  p90 {t[int(0.9 * len(t))]:6.2f} ms  "
              f"params {count_parameters(r.chains.modules) / 1e6:.2f} M")
    if "rgb" in res and "di2" in res:
        print(f"di2 overhead over rgb: {100 * (res['di2'] / res['rgb'] - 1):+.1f} %")


if __name__ == "__main__":
    main()
