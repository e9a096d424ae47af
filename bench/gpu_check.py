"""GPU check (run it where the `device` tool lends a machine): one stage's training steps on CUDA in fp32 and
bf16, a feature-cache build on CUDA, and a short evaluation whose policy runs on CUDA while MuJoCo renders
through EGL. Prints one JSON object with the figures and the card; writes nothing outside a temp dir.

    MUJOCO_GL=egl python bench/gpu_check.py [--size 128] [--steps 200] [--demos 4]
"""

from __future__ import annotations

import argparse
import json
import os
import tempfile
import time
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")

import torch  # noqa: E402

from di2_trl.data.collect import CollectConfig, collect  # noqa: E402
from di2_trl.recipes.common import RunConfig  # noqa: E402
from di2_trl.recipes.train_stage import run_stage  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--size", type=int, default=128)
    ap.add_argument("--steps", type=int, default=200)
    ap.add_argument("--demos", type=int, default=4)
    args = ap.parse_args()
    if not torch.cuda.is_available():
        raise SystemExit("gpu_check: no CUDA device here (torch.cuda.is_available() is False)")
    tmp = Path(tempfile.mkdtemp(prefix="gpu_check_"))
    out: dict = {"card": torch.cuda.get_device_name(0), "torch": torch.__version__, "size": args.size}
    t0 = time.perf_counter()
    data = collect(CollectConfig(suite="goal", tasks=["open_drawer", "close_drawer"], demos=args.demos,
                                 size=args.size), tmp / "data", workers=8, progress=False)
    out["collect_s"] = time.perf_counter() - t0
    base = {"stage": "warmup", "variant": "di2", "datasets": [str(data)], "init_from": "",
            "model_overrides": [f"vit.image_size={args.size}"],
            "train": {"steps": args.steps, "batch_size": 32, "ckpt_every": args.steps, "val_every": args.steps,
                      "log_every": 50, "device": "cuda"}}
    for use_cache in (True, False):
        for precision in ("fp32", "bf16"):
            cfg = RunConfig.from_dict({**base, "use_cache": use_cache,
                                       "out_dir": str(tmp / f"run_{use_cache}_{precision}"),
                                       "train": {**base["train"], "precision": precision}})
            torch.cuda.synchronize()
            t0 = time.perf_counter()
            model = run_stage(cfg)
            torch.cuda.synchronize()
            dt = time.perf_counter() - t0
            summary = json.loads((Path(cfg.out_dir) / "summary.json").read_text())
            out[f"warmup_{'cached' if use_cache else 'images'}_{precision}"] = {
                "wall_s": dt, "steps_per_s_incl_setup": args.steps / dt, "final_loss": summary.get("final_loss")}
    # the cache was built on CUDA by the first run: time a rebuild of it
    from di2_trl.data.cache import build_feature_cache
    from di2_trl.data.storage import open_dataset
    from di2_trl.policies import build_vit_encoder

    ds = open_dataset(data)
    enc = build_vit_encoder(RunConfig.from_dict(base).model.with_overrides(base["model_overrides"]))
    torch.cuda.synchronize()
    t0 = time.perf_counter()
    build_feature_cache(ds, enc.to("cuda"), device="cuda", progress=False)
    torch.cuda.synchronize()
    out["cache_build_frames_per_s"] = ds.num_steps / (time.perf_counter() - t0)
    from di2_trl.evaluation.runner import EvalConfig, evaluate

    t0 = time.perf_counter()
    res = evaluate(model, ["goal/open_drawer", "goal/close_drawer"], tmp / "eval",
                   EvalConfig(trials=5, workers=4, envs_per_worker=2, device="cuda", progress=False))
    out["eval"] = {"episodes": len(res.episodes), "wall_s": time.perf_counter() - t0,
                   "successes": sum(e.success for e in res.episodes)}
    print(json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
