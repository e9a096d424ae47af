"""``di2 train STAGE --config FILE [--resume] [--trust-code] [key=value ...]``: run one training recipe;
``--preset small|paper|quickstart``: the stage's training as that study (or the quickstart) runs it."""

from __future__ import annotations

import argparse
from typing import Any

HELP = ("train the shared ViT (encoder), a stage (pretrain, warmup, align, codebook, finetune), a baseline, "
        "or the whole pipeline")



def choices() -> tuple[str, ...]:
    """'encoder' (the ViT's masked-autoencoder pre-training), the stages, the baseline names (each = stage
    'baseline' with that variant) and 'pipeline'."""
    from di2_trl.policies import BASELINE_VARIANTS, STAGES

    return ("encoder", *STAGES, *BASELINE_VARIANTS, "pipeline")


def add_arguments(p: argparse.ArgumentParser) -> None:
    stages = choices()
    p.add_argument("stage", choices=stages, metavar="STAGE",
                   help=f"one of {', '.join(stages)} (a baseline name = stage 'baseline' with that variant)")
    p.add_argument("--config", default=None, help="YAML config (default: the stage's recipes/configs/<stage>.yaml)")
    p.add_argument("--resume", action="store_true", help="continue from the last checkpoint in out_dir")
    p.add_argument("--overwrite", action="store_true", help="replace the run already in out_dir")
    p.add_argument("--print-config", action="store_true", help="print the resolved config and exit")
    p.add_argument("--preset", default=None, metavar="NAME",
                   help="small, paper (the study's scales) or quickstart: start from the config that preset "
                        "trains this stage with (its YAML but for what the preset states); the overrides apply "
                        "over it. With --print-config: exactly what the study runs")
    p.add_argument("--trust-code", action="store_true",
                   help="import the components that the init_from checkpoint's config names by import path "
                        "(pkg.mod:Obj); without it they are refused. Paths in your own config/overrides need no flag")
    # REMAINDER: options may come before or after the overrides (split again in _split)
    p.add_argument("overrides", nargs=argparse.REMAINDER, metavar="key=value",
                   help="config overrides, e.g. train.steps=100")


def _split(args: argparse.Namespace) -> None:
    """Move --resume / --overwrite / --print-config / --trust-code / --config FILE / --preset NAME / --help given
    among the overrides to their attributes."""
    rest, items = [], list(args.overrides)
    while items:
        item = items.pop(0)
        if item == "--resume":
            args.resume = True
        elif item == "--overwrite":
            args.overwrite = True
        elif item == "--print-config":
            args.print_config = True
        elif item == "--trust-code":
            args.trust_code = True
        elif item in ("-h", "--help"):  # after STAGE argparse passes it on: show that stage's config keys
            args.stage_help = True
        elif item in ("--config", "--preset"):
            if not items:
                raise ValueError(f"{item} needs a value")
            setattr(args, item[2:], items.pop(0))
        elif item.startswith(("--config=", "--preset=")):
            name, value = item[2:].split("=", 1)
            setattr(args, name, value)
        elif item.startswith("-"):
            raise ValueError(f"unknown option {item!r} (overrides are key=value)")
        else:
            rest.append(item)
    args.overrides = rest


def run(args: argparse.Namespace) -> int:
    import yaml

    from di2_trl.config import load_yaml

    _split(args)
    if getattr(args, "stage_help", False):
        print(f"usage: di2 train {args.stage} [--config FILE | --preset NAME] [--resume] [--overwrite] "
              "[--print-config] [--trust-code] [key=value ...]\n\n"
              "The options are those of `di2 train --help`. Every key of the config below (from --config, "
              "--preset's study or recipes/configs/<stage>.yaml, with the overrides given) can be overridden as "
              "key=value, a nested one by its dotted path (train.steps=100, 'window.random_shift={front: 4}').\n")
        args.print_config = True
    if getattr(args, "preset", None) and (args.stage in ("pipeline", "encoder", "pretrain") or args.config):
        raise ValueError(f"--preset {args.preset}: a preset gives the config of a stage it trains (warmup, align, "
                         "codebook, finetune, baseline or a baseline's name), without --config")
    if args.stage == "pipeline":
        from di2_trl.recipes import pipeline
        from di2_trl.recipes.common import CONFIG_DIR

        pcfg = load_yaml(pipeline.PipelineConfig, args.config or CONFIG_DIR / "pipeline.yaml", args.overrides)
        if args.print_config:
            print(yaml.safe_dump(pcfg.to_dict(), sort_keys=False), end="")
            return 0
        for name, path in pipeline.main(pcfg, resume=args.resume, overwrite=args.overwrite,
                                        trust_code=args.trust_code).items():
            print(f"{name}: {path}")
        return 0

    if args.stage == "encoder":
        from di2_trl.recipes import encoder

        ecfg = encoder.load_config(args.config, args.overrides)
        if args.print_config:
            print(yaml.safe_dump(ecfg.to_dict(), sort_keys=False), end="")
            return 0
        if args.trust_code:
            raise ValueError("--trust-code: the encoder stage imports no component")
        print(encoder.main(ecfg, resume=args.resume, overwrite=args.overwrite))
        return 0

    from di2_trl.policies import BASELINE_VARIANTS
    from di2_trl.recipes.common import load_run_config
    from di2_trl.recipes.train_stage import run_stage

    if getattr(args, "preset", None):
        cfg = _preset_config(args)
    elif args.stage in BASELINE_VARIANTS:
        over = [f"variant={args.stage}", f"out_dir=runs/baselines/{args.stage}", *args.overrides]
        cfg = load_run_config(args.config, over, stage="baseline")
    else:
        cfg = load_run_config(args.config, list(args.overrides), stage=args.stage)
    if args.print_config:
        print(yaml.safe_dump(cfg.to_dict(), sort_keys=False), end="")
        return 0
    print(run_stage(cfg, resume=args.resume, overwrite=args.overwrite, trust_code=args.trust_code))
    return 0


def _preset_config(args: argparse.Namespace) -> Any:
    """The RunConfig preset ``args.preset`` trains ``args.stage`` with (the variant: ``variant=`` among the
    overrides, else the stage's YAML's), the overrides over it."""
    from di2_trl.policies import BASELINE_VARIANTS
    from di2_trl.recipes.common import load_run_config
    from di2_trl.study.presets import check_preset, stage_config

    check_preset(args.preset)
    stage = "baseline" if args.stage in BASELINE_VARIANTS else args.stage
    named = [o.split("=", 1)[1] for o in args.overrides if o.startswith("variant=")]
    variant = args.stage if args.stage in BASELINE_VARIANTS else named[-1] if named else \
        load_run_config(None, stage=stage).variant
    return stage_config(args.preset, stage, variant).with_overrides(args.overrides, source=f"--preset {args.preset}")
