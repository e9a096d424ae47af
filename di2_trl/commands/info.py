"""``di2 info``: print a dataset's manifest summary (and check it)."""

from __future__ import annotations

import argparse
import json

HELP = "print a dataset's manifest summary"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("dir", help="dataset directory")
    p.add_argument("--verify", choices=("auto", "size", "full"), default="auto",
                   help="array checks: sizes only, every sha256, or full below 1 GiB (default)")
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
