"""Scripted-expert success over every task's 50 evaluation initial states (physics only, no rendering).

    nice python bench/expert_table.py --workers 2 --out docs/EXPERTS.md

Writes the per-task table to ``--out`` (Markdown, with the command and machine) and a JSON beside it.
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import os
import platform
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def run_task(args: tuple[str, int, float]) -> dict:
    import torch

    torch.set_num_threads(1)
    import envs
    from di2_trl import keys

    name, n_seeds, noise = args
    task = envs.get_task(name)
    seeds = task.eval_seeds[:n_seeds]
    env = envs.make_env(name, envs.EnvConfig(render=False), init_seeds=seeds, expert=True)
    policy = envs.ExpertPolicy(noise_std=noise, seed=0)
    wins, lengths, failed = 0, [], []
    for seed in seeds:
        td = env.reset()
        if noise == 0:
            # fast path: identical physics/expert/predicates, no observation tensordicts
            ok, steps, _ = env.expert_episode()
        else:
            steps = 0
            while True:
                td = policy(td)
                td = env.step(td)["next"]
                steps += 1
                if td[keys.DONE].item():
                    break
            ok = bool(td[keys.SUCCESS].item())
        wins += ok
        if ok:
            lengths.append(steps)
        else:
            failed.append(seed)
    return {"task": name, "suite": task.suite, "success": wins, "episodes": len(seeds),
            "mean_steps": (sum(lengths) / len(lengths)) if lengths else None, "max_steps": task.max_steps,
            "failed_seeds": failed}


def main() -> int:
    import envs
    from di2_trl.io import atomic_write_json, atomic_write_text

    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--suites", nargs="*", default=None, help="default: all")
    p.add_argument("--seeds", type=int, default=50, help="evaluation initial states per task (max 50)")
    p.add_argument("--noise", type=float, default=0.0, help="expert action noise std")
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--out", default="docs/EXPERTS.md")
    a = p.parse_args()
    suites = a.suites or envs.list_suites()
    jobs = [(n, a.seeds, a.noise) for s in suites for n in envs.list_tasks(s)]
    t0 = time.time()
    from tqdm import tqdm

    with mp.get_context("spawn").Pool(a.workers) as pool:
        rows = list(tqdm(pool.imap(run_task, jobs), total=len(jobs), desc="expert table"))
    wall = time.time() - t0
    cmd = "nice python bench/expert_table.py " + " ".join(sys.argv[1:])
    lines = [
        "# Scripted-expert success",
        "",
        "Success of the scripted expert on each task's fixed evaluation initial states (physics only,",
        "no rendering; success = the task's predicate on the physics state before `max_steps`).",
        "",
        f"- command: `{cmd.strip()}`",
        f"- machine: {platform.processor() or platform.machine()}, {os.cpu_count()} CPU cores, "
        f"Python {platform.python_version()}; {a.workers} worker processes, {wall / 60:.1f} min",
        f"- expert action noise std: {a.noise}",
        "",
        "## Summary",
        "",
        "| suite | tasks | min success | mean success |",
        "|---|---|---|---|",
    ]
    for s in suites:
        r = [x for x in rows if x["suite"] == s]
        rates = [x["success"] / x["episodes"] for x in r]
        lines.append(f"| {s} | {len(r)} | {min(rates):.0%} | {sum(rates) / len(rates):.1%} |")
    lines += ["", "## Per task", "", "| task | success | mean steps (successes) | max steps |", "|---|---|---|---|"]
    for x in rows:
        ms = f"{x['mean_steps']:.0f}" if x["mean_steps"] is not None else "-"
        lines.append(f"| {x['task']} | {x['success']}/{x['episodes']} | {ms} | {x['max_steps']} |")
    out = Path(a.out)
    atomic_write_text(out, "\n".join(lines) + "\n")
    atomic_write_json(out.with_suffix(".json"), {"command": cmd.strip(), "rows": rows})
    for s in suites:
        r = [x for x in rows if x["suite"] == s]
        rates = [x["success"] / x["episodes"] for x in r]
        print(f"{s:8s} min {min(rates):.0%} mean {sum(rates) / len(rates):.1%}")
    worst = sorted(rows, key=lambda x: x["success"])[:5]
    print("lowest:", ", ".join(f"{x['task']} {x['success']}/{x['episodes']}" for x in worst))
    print(f"wrote {out} in {wall:.0f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
