"""``di2 cache``: compute a frozen encoder's features for every frame of a dataset, once."""

from __future__ import annotations

import argparse
import importlib

HELP = "build (or list) the frozen-feature cache of a dataset"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("dir", help="dataset directory")
    p.add_argument("--encoder", default=None,
                   help="'package.module:factory' returning the frozen TensorDictModule "
                   "(called with --config if given)")
    p.add_argument("--config", default=None, help="YAML file passed to the encoder factory")
    p.add_argument("--batch-size", type=int, default=64)
    p.add_argument("--device", default="cpu")
    p.add_argument("--list", action="store_true", help="list the caches present and exit")


def load_factory(spec: str):  # noqa: ANN201 - any callable returning a TensorDictModule
    if ":" not in spec:
        raise ValueError(f"--encoder must be 'package.module:factory', got {spec!r}")
    mod_name, attr = spec.split(":", 1)
    try:
        factory = getattr(importlib.import_module(mod_name), attr)
    except (ImportError, AttributeError) as err:
        raise ValueError(f"--encoder {spec!r}: cannot import ({err})") from err
    return factory


def run(args: argparse.Namespace) -> int:
    from di2_trl.data.cache import build_feature_cache, list_caches
    from di2_trl.data.storage import open_dataset

    ds = open_dataset(args.dir)
    if args.list or args.encoder is None:
        caches = list_caches(ds)
        for c in caches:
            print(f"{c['key'][:16]}  {c['encoder']}  {c['dtype']}  {c['num_frames']} frames  -> {c['out_keys']}")
        if not caches:
            print(f"{ds.root}: no feature caches")
        return 0
    factory = load_factory(args.encoder)
    encoder = factory(args.config) if args.config else factory()
    path = build_feature_cache(ds, encoder, batch_size=args.batch_size, device=args.device)
    print(path)
    return 0
