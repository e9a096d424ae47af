"""``di2 analyze``: the paper's analyses and beyond (action error, depth features, depth-noise robustness)."""

from __future__ import annotations

import argparse

HELP = ("analyses: action-prediction error (Fig. 4) open and closed loop, depth-feature fidelity, robustness to "
        "depth noise")


def add_arguments(p: argparse.ArgumentParser) -> None:
    sub = p.add_subparsers(dest="analysis", metavar="ANALYSIS")
    sub.required = True

    a = sub.add_parser("actions", help="action error from predicted vs real depth on held-out demonstrations")
    a.add_argument("checkpoints", nargs="+", help="checkpoints with a depth-completion module (di2, ablations)")
    _data_args(a)

    c = sub.add_parser("closed-loop", help="action error of the executed RGB-only path vs the real-depth path "
                                           "along the policy's own rollouts")
    c.add_argument("checkpoints", nargs="+", help="checkpoints with a depth-completion module (di2, ablations)")
    c.add_argument("--suite", default=None)
    c.add_argument("--task", action="append", default=[], help="suite/task (repeat); default: all of --suite")
    c.add_argument("--trials", type=int, default=5, help="evaluation initial states per task (the first N)")
    c.add_argument("--workers", type=int, default=1)
    c.add_argument("--envs-per-worker", type=int, default=1)
    c.add_argument("--max-steps", type=int, default=None)
    c.add_argument("--out", required=True, help="output directory (closed_loop.png, .json, .md)")
    c.add_argument("--no-progress", action="store_true")
    _trust_arg(c)

    f = sub.add_parser("features", help="predicted vs real depth tokens (MSE, cosine) and codebook usage")
    f.add_argument("checkpoint", help="checkpoint with a depth-completion module")
    _data_args(f)

    n = sub.add_parser("noise", help="plot success against depth-noise severity from eval run directories")
    n.add_argument("runs", nargs="+", help="eval run directories (di2 eval ... --depth-noise S)")
    n.add_argument("--out", required=True, help="output directory (noise.png, noise.json, noise.md)")

    s = sub.add_parser("noise-sweep", help="evaluate checkpoints at several depth-noise severities, then plot")
    s.add_argument("checkpoints", nargs="+", help="checkpoint dirs, optionally PATH@rgb or PATH@rgbd")
    s.add_argument("--suite", required=True)
    s.add_argument("--task", action="append", default=[])
    s.add_argument("--severity", type=float, nargs="+", default=[0.0, 0.5, 1.0, 2.0, 4.0])
    s.add_argument("--trials", type=int, default=50)
    s.add_argument("--workers", type=int, default=1)
    s.add_argument("--max-steps", type=int, default=None)
    s.add_argument("--seed", type=int, default=0)
    s.add_argument("--out", required=True, help="output directory (one eval run per checkpoint and severity)")
    s.add_argument("--no-progress", action="store_true")
    _trust_arg(s)


def _data_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--data", required=True, help="demonstration dataset (from the same env config)")
    p.add_argument("--episodes", type=int, nargs="*", default=None,
                   help="episode indices (default: the held-out validation split, 10%% per task)")
    p.add_argument("--max-episodes", type=int, default=10)
    p.add_argument("--out", required=True, help="output directory")
    p.add_argument("--no-progress", action="store_true")
    _trust_arg(p)


def _trust_arg(p: argparse.ArgumentParser) -> None:
    p.add_argument("--trust-code", action="store_true",
                   help="import the components that the checkpoints' configs name by import path (pkg.mod:Obj); "
                        "refused without it")


def run(args: argparse.Namespace) -> int:
    if args.analysis == "actions":
        from di2_trl.evaluation.analysis_actions import action_error

        r = action_error(args.checkpoints, args.data, args.out, episodes=args.episodes,
                         max_episodes=args.max_episodes, progress=not args.no_progress, trust_code=args.trust_code)
        for name, s in r["summary"].items():
            print(f"{name}: mean action error {s['mean']:.4f} over {s['steps']} steps")
        print(f"wrote {args.out}/action_error.{{png,json,md}}")
    elif args.analysis == "closed-loop":
        from di2_trl.evaluation.analysis_closed_loop import closed_loop_action_error
        from di2_trl.evaluation.runner import resolve_tasks

        r = closed_loop_action_error(args.checkpoints, resolve_tasks(args.task, args.suite), args.out,
                                     trials=args.trials, workers=args.workers, envs_per_worker=args.envs_per_worker,
                                     max_steps=args.max_steps, progress=not args.no_progress,
                                     trust_code=args.trust_code)
        for name, s in r["summary"].items():
            print(f"{name}: closed-loop action error {s['mean']:.4f} over {s['steps']} steps "
                  f"({s['successes']}/{s['episodes']} successes)")
        print(f"wrote {args.out}/closed_loop.{{png,json,md}}")
    elif args.analysis == "features":
        from di2_trl.evaluation.analysis_features import feature_fidelity

        r = feature_fidelity(args.checkpoint, args.data, args.out, episodes=args.episodes,
                             max_episodes=args.max_episodes, progress=not args.no_progress,
                             trust_code=args.trust_code)
        for cam, e in r["per_camera"].items():
            d = e["dcm_vs_real"]
            parts = e["dcm_error_parts"]
            print(f"{cam}: DCM vs real depth tokens: MSE {d['mse']:.4g}, cosine {d['cosine']:.4f}, "
                  f"skill {parts['skill']:.3f} (above 0: closer than the mean real token), "
                  f"correlation {parts['corr']:.3f}")
        if "codebook" in r:
            print(f"codebook perplexity: real {r['codebook']['real_depth']['perplexity']:.1f}, "
                  f"predicted {r['codebook']['predicted_depth']['perplexity']:.1f}")
        print(f"wrote {args.out}/features.{{png,json,md}}")
    elif args.analysis == "noise":
        from di2_trl.evaluation.analysis_noise import robustness
        from di2_trl.evaluation.results import EvalResults

        robustness([EvalResults.load(r) for r in args.runs], args.out)
        print(f"wrote {args.out}/noise.{{png,json,md}}")
    else:
        from di2_trl.evaluation.analysis_noise import noise_sweep
        from di2_trl.evaluation.runner import EvalConfig, resolve_tasks

        cfg = EvalConfig(trials=args.trials, workers=args.workers, max_steps=args.max_steps, seed=args.seed,
                         progress=not args.no_progress, trust_code=args.trust_code)
        noise_sweep(args.checkpoints, resolve_tasks(args.task, args.suite), args.severity, args.out, cfg)
        print(f"wrote {args.out}/noise.{{png,json,md}}")
    return 0
