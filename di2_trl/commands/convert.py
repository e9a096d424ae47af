"""``di2 convert SRC --out DST --layout raw|zstd|zlib``: rewrite a dataset in another image storage layout."""

from __future__ import annotations

import argparse

HELP = "rewrite a dataset with its images stored raw or compressed (lossless; the frames read back identical)"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("src", help="dataset directory")
    p.add_argument("--out", required=True, help="new dataset directory")
    p.add_argument("--layout", choices=("raw", "zstd", "zlib"), default="zstd", help="image storage of the new dataset")
    p.add_argument("--chunk", type=int, default=None, help="frames per compressed blob (compressed layouts; default 8)")


def run(args: argparse.Namespace) -> int:
    from di2_trl.data.combine import combine_datasets
    from di2_trl.data.frames import DEFAULT_CHUNK
    from di2_trl.data.storage import describe

    chunk = DEFAULT_CHUNK if args.chunk is None else args.chunk  # 0 is refused, not the default
    ds = combine_datasets([args.src], args.out, layout=args.layout, chunk=chunk)
    print(describe(ds.manifest))
    return 0
