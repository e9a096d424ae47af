"""``di2 reproduce --scale small|paper [key=value ...]``: the paper's study (:mod:`di2_trl.study`)."""

from __future__ import annotations

import argparse

HELP = "reproduce the paper's experiments on the project's suites (resumable: rerun the same command)"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--scale", choices=("small", "paper"), default="small",
                   help="small: a few tasks, runs here in under 90 min; paper: the full protocol")
    p.add_argument("--seeds", type=int, default=None, metavar="N",
                   help="fine-tuning seeds seed … seed+N-1 over the same pre-trained policy and data, each a whole "
                        "study in out_dir/seed<k>/, pooled at the top (the same as seeds=N)")
    p.add_argument("--print-config", action="store_true", help="print the resolved config and exit")
    p.add_argument("--publish", default=None, metavar="FILE.md",
                   help="after the study, write FILE.md from its RESULTS.md, with the figures and result files "
                        "copied into results/ beside it (e.g. docs/RESULTS.md)")
    p.add_argument("--notes", default=None, metavar="NOTES.md", help="Markdown appended to the published file")
    p.add_argument("--probe-budget", type=int, default=0, metavar="K",
                   help="after the study: DI² and RGB-RF again with K times every step budget (probe.json)")
    p.add_argument("--plan", action="store_true",
                   help="print what the study costs (episodes, training steps, core-hours from the measured rates) "
                        "and write plan.json / plan.md into out_dir; runs nothing")
    p.add_argument("--rates", default=None, metavar="FILE",
                   help="the measured rates for --plan (default: docs/rates.json)")
    p.add_argument("--backend", choices=("local", "ray"), default="local",
                   help="local: every phase here, in order; ray: the phases as Ray tasks over a shared out_dir "
                        "(pip install 'di2-trl[ray]')")
    p.add_argument("--address", default=None, metavar="ADDR",
                   help="--backend ray: the cluster to join (e.g. 10.0.0.1:6379 or ray://host:10001); "
                        "default: start a local Ray instance")
    p.add_argument("--max-retries", type=int, default=2, metavar="N",
                   help="--backend ray: retries of a failed phase before the run stops naming it")
    p.add_argument("--train-cpus", type=int, default=None, metavar="N",
                   help="--backend ray: CPUs and torch threads of each training phase (default: workers=), for "
                        "machines where one training does not scale to workers threads")
    p.add_argument("--no-progress", action="store_true")
    p.add_argument("overrides", nargs="*", metavar="key=value", help="config overrides, e.g. trials=30")


def run(args: argparse.Namespace) -> int:
    import json

    from di2_trl.study.config import load_config
    from di2_trl.study.report import publish
    from di2_trl.study.reproduce import run as run_study

    overrides = list(args.overrides) + ([f"seeds={args.seeds}"] if args.seeds is not None else [])
    cfg = load_config(args.scale, overrides)
    if args.print_config:
        print(json.dumps(cfg.to_dict(), indent=2))
        return 0
    if args.plan:
        from di2_trl.study.plan import RATES, load_rates, make_plan, plan_markdown, write_plan

        plan = make_plan(cfg, load_rates(args.rates or RATES), args.probe_budget)
        print(plan_markdown(plan))
        print("wrote " + ", ".join(map(str, write_plan(plan, cfg.out_dir))))
        return 0
    if args.publish:  # refused before the study runs, not after it
        from di2_trl.outfile import check_output_file, starts_with
        from di2_trl.study.report import PUBLISHED_TITLE

        # a published study is replaced by the next publication (the documented use); anything else is refused
        check_output_file(args.publish, kind="published study", is_own=starts_with(PUBLISHED_TITLE.encode()),
                          overwrite=True, flag="--publish")
    if args.train_cpus is not None and args.backend != "ray":
        raise ValueError("--train-cpus is for --backend ray (the local run trains one run at a time)")
    if args.train_cpus is not None and args.train_cpus < 1:
        raise ValueError(f"--train-cpus must be >= 1, got {args.train_cpus}")
    if args.backend == "ray":
        import sys

        from di2_trl.study.ray_backend import PhaseFailedError, run_ray

        try:
            path = run_ray(cfg, address=args.address, probe_budget=args.probe_budget, max_retries=args.max_retries,
                           train_cpus=args.train_cpus, log=print)
        except (PhaseFailedError, ModuleNotFoundError) as err:
            print(f"di2 reproduce: {err}", file=sys.stderr)
            return 1
    else:
        path = run_study(cfg, progress=not args.no_progress, log=print, probe_budget=args.probe_budget)
    print(f"wrote {path}")
    if args.publish:
        print(f"published {publish(cfg.out_dir, args.publish, args.notes)}")
    return 0
