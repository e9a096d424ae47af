"""``di2 info``: print a dataset's manifest summary (and check it)."""

from __future__ import annotations

import argparse
import json

HELP = "print a dataset's manifest summary"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("dir", help="dataset directory")
    p.add_argument("--verify", choices=("auto", "size", "full"), default="auto",
                   help="checks of the dataset and its feature caches: sizes only, full (every sha256, frame "
                        "and value), or auto (default: full once, then sizes while nothing changed)")
    p.add_argument("--json", action="store_true", help="print the whole manifest as JSON")


def run(args: argparse.Namespace) -> int:
    from di2_trl.data.cache import list_caches, verify_caches
    from di2_trl.data.storage import describe, open_dataset

    ds = open_dataset(args.dir, verify=args.verify)
    verify_caches(ds, args.verify)  # sizes always, contents with --verify full (and once after a build)
    if args.json:
        print(json.dumps(ds.manifest, indent=2))
        return 0
    print(describe(ds.manifest))
    for c in list_caches(ds):
        print(f"cache       {c['key'][:16]} {c['encoder']} {c['dtype']} -> {c['out_keys']}")
    return 0
