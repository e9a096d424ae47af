"""``di2 tasks``: list the task suites and their tasks."""

from __future__ import annotations

import argparse
import json
import sys

HELP = "list task suites and tasks (instruction, max steps)"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--suite", default=None, help="only this suite")
    parser.add_argument("--json", action="store_true", help='print {suite: [{"name","instruction","max_steps"}]}')


def run(args: argparse.Namespace) -> int:
    from di2_trl import envs  # noqa: PLC0415 - keep `di2 --help` fast

    suites = [args.suite] if args.suite else envs.list_suites()
    table: dict[str, list[dict]] = {}
    for suite in suites:
        table[suite] = []
        for name in envs.list_tasks(suite):
            t = envs.get_task(name)
            table[suite].append({"name": t.name, "instruction": t.instruction, "max_steps": t.max_steps})
    if args.json:
        json.dump(table, sys.stdout, indent=2)
        sys.stdout.write("\n")
        return 0
    for suite, rows in table.items():
        print(f"{suite} ({len(rows)} tasks)")
        width = max(len(r["name"]) for r in rows)
        for r in rows:
            print(f"  {r['name']:<{width}}  {r['max_steps']:>4}  {r['instruction']}")
    return 0
