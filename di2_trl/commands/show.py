"""``di2 show SUITE/TASK --out DIR``: first frame of each camera (RGB beside depth) and an expert video."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

HELP = "write the initial camera frames (PNG) and an MP4 of the expert solving a task"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("task", help="suite/task (see `di2 tasks`)")
    parser.add_argument("--out", required=True, help="output directory")
    parser.add_argument("--seed-index", type=int, default=0, help="which of the task's 50 evaluation initial states")
    parser.add_argument("--size", type=int, default=128, help="image height and width")
    parser.add_argument("--fps", type=int, default=20)
    parser.add_argument("--no-video", action="store_true", help="only the PNGs")


def side_by_side(td, cams, depth_range: tuple[float, float], min_size: int = 160) -> Any:
    """A video frame: per camera RGB beside depth (upscaled to at least ``min_size`` px, labelled), cameras side by
    side, then a metre colour bar for the fixed ``depth_range``: [S, 2*S*len(cams) + bar, 3] BGR."""
    import cv2  # noqa: PLC0415 - keep `di2 --help` fast
    import numpy as np  # noqa: PLC0415

    from di2_trl.media import depth_bgr, depth_colorbar, put_label  # noqa: PLC0415

    lo, hi = depth_range
    tiles = []
    for c in cams:
        rgb = td["rgb", c].numpy().transpose(1, 2, 0)
        pair = np.concatenate([rgb[..., ::-1], depth_bgr(td["depth", c].numpy()[0], lo, hi)], axis=1)
        scale = max(1, -(-min_size // pair.shape[0]))
        pair = cv2.resize(pair, None, fx=scale, fy=scale, interpolation=cv2.INTER_NEAREST)
        put_label(pair, c, (4, 14))
        tiles.append(pair)
    body = np.concatenate(tiles, axis=1)
    return np.concatenate([body, depth_colorbar(body.shape[0], lo, hi)], axis=1)


def run(args: argparse.Namespace) -> int:
    import numpy as np  # noqa: PLC0415
    from tqdm import tqdm  # noqa: PLC0415

    from di2_trl import envs  # noqa: PLC0415
    from di2_trl.io import atomic_write_json  # noqa: PLC0415
    from di2_trl.media import depth_bgr, write_mp4, write_png  # noqa: PLC0415

    task = envs.get_task(args.task)
    if not 0 <= args.seed_index < len(task.eval_seeds):
        raise ValueError(f"--seed-index must be in [0, {len(task.eval_seeds)}), got {args.seed_index}")
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    cfg = envs.EnvConfig(height=args.size, width=args.size)
    env = envs.make_env(task.name, cfg, init_seeds=[task.eval_seeds[args.seed_index]], expert=True)
    td = env.reset()
    stem = task.name.replace("/", "__")
    written = []
    depth_range = (cfg.depth_near, cfg.depth_far)
    for c in cfg.cameras:
        rgb = td["rgb", c].numpy().transpose(1, 2, 0)
        dep = td["depth", c].numpy()[0]
        # native pixels, depth over the env's fixed clip range (the video carries the metre colour bar)
        path = write_png(np.concatenate([rgb[..., ::-1], depth_bgr(dep, *depth_range)], axis=1),
                         out / f"{stem}__{c}.png")
        written.append(str(path))
    success = None
    steps = 0
    if not args.no_video:
        frames = [side_by_side(td, cfg.cameras, depth_range)]
        for _ in tqdm(range(env.max_steps), desc=task.name, leave=False):
            td["action"] = td["expert_action"]
            td = env.step(td)["next"]
            steps += 1
            frames.append(side_by_side(td, cfg.cameras, depth_range))
            if td["done"].item():
                break
        written.append(str(write_mp4(frames, out / f"{stem}__expert.mp4", fps=args.fps)))
        success = bool(td["success"].item())
    atomic_write_json(out / f"{stem}__show.json", {
        "task": task.name, "instruction": task.instruction, "init_seed": task.eval_seeds[args.seed_index],
        "expert_success": success, "steps": steps, "files": written,
    })
    env.close()
    for w in written:
        print(w)
    if success is not None:
        print(f"expert {'succeeded' if success else 'FAILED'} in {steps} steps")
    return 0
