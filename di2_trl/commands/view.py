"""``di2 view``: an episode as MP4 (or one frame as PNG): RGB beside depth per camera, actions below."""

from __future__ import annotations

import argparse

HELP = "write an episode video (MP4) or one frame (PNG) of a dataset"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("dir", help="dataset directory")
    p.add_argument("--episode", type=int, default=0)
    p.add_argument("--frame", type=int, default=None, help="write this step as a PNG instead of a video")
    p.add_argument("--out", required=True, help="output file (.mp4, or .png with --frame)")
    p.add_argument("--fps", type=int, default=20)
    p.add_argument("--overwrite", action="store_true", help="replace a video or PNG that is already there")


PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
MP4_MAGIC = b"ftyp"  # an ISO media file's first box, at byte 4


def run(args: argparse.Namespace) -> int:
    from pathlib import Path

    from di2_trl.data.storage import open_dataset
    from di2_trl.data.viewer import write_episode_video, write_frame_png
    from di2_trl.outfile import check_output_file, starts_with

    want = ".png" if args.frame is not None else ".mp4"
    if Path(args.out).suffix.lower() != want:
        raise ValueError(f"--out {args.out}: {'a frame (--frame)' if want == '.png' else 'a video'} is written "
                         f"as {want}, name the file so")
    ds = open_dataset(args.dir, verify="size")
    n = ds.num_episodes
    if not 0 <= args.episode < n:  # a bad index is named before any output rule
        raise ValueError(f"{ds.root}: episode {args.episode} out of range (dataset has {n})")
    length = ds.manifest["episodes"][args.episode]["length"]
    if args.frame is not None and not 0 <= args.frame < length:
        raise ValueError(f"{ds.root}: frame {args.frame} out of range for episode {args.episode} ({length} steps)")
    own = starts_with(PNG_MAGIC) if want == ".png" else starts_with(MP4_MAGIC, offset=4)
    check_output_file(args.out, kind="PNG" if want == ".png" else "video", is_own=own, overwrite=args.overwrite)
    if args.frame is not None:
        path = write_frame_png(ds, args.episode, args.frame, args.out)
    else:
        path = write_episode_video(ds, args.episode, args.out, fps=args.fps)
    print(path)
    return 0
