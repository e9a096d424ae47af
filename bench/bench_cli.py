"""Start-up time of the ``di2`` command: how long ``di2 --help`` and ``di2 tasks`` take from launch to exit, and what
they import (the target: each in 2 s or less on this machine; neither imports torch).

    python bench/bench_cli.py [--rounds 5] [--top 8]

Each command is run ``--rounds`` times as a fresh process (``python -m di2_trl.cli ...``, as the ``di2`` script
does); printed: the median [min-max] wall time, whether torch was imported (``python -X importtime``), and the
``--top`` slowest top-level imports with their cumulative time. The machine's speed drifts (2 shared cores): read
the median.
"""

from __future__ import annotations

import argparse
import statistics
import subprocess
import sys
import time

COMMANDS = (["--help"], ["tasks"], ["tasks", "--json"])


def wall_times(argv: list[str], rounds: int) -> list[float]:
    out = []
    for _ in range(rounds):
        t0 = time.perf_counter()
        subprocess.run([sys.executable, "-m", "di2_trl.cli", *argv], check=True, stdout=subprocess.DEVNULL)
        out.append(time.perf_counter() - t0)
    return out


def imports(argv: list[str]) -> list[tuple[float, str]]:
    """(cumulative seconds, module) of every import, from ``python -X importtime``."""
    err = subprocess.run([sys.executable, "-X", "importtime", "-m", "di2_trl.cli", *argv], check=True,
                         stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True).stderr
    rows = []
    for line in err.splitlines():
        if not line.startswith("import time:") or "cumulative" in line:
            continue
        _, cumulative, name = line.removeprefix("import time:").split("|")
        rows.append((int(cumulative) / 1e6, name[1:].rstrip()))  # nested imports keep their indent
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--rounds", type=int, default=5)
    parser.add_argument("--top", type=int, default=8)
    args = parser.parse_args()
    print(f"python {sys.version.split()[0]}, {args.rounds} rounds each")
    for argv in COMMANDS:
        times = wall_times(argv, args.rounds)
        rows = imports(argv)
        names = {name.strip() for _, name in rows}
        top = sorted((r for r in rows if not r[1].startswith(" ")), reverse=True)[: args.top]
        print(f"\ndi2 {' '.join(argv)}: {statistics.median(times):.2f} s [{min(times):.2f}-{max(times):.2f}] wall; "
              f"imports {sum(t for t, n in rows if not n.startswith(' ')):.2f} s; "
              f"torch imported: {'torch' in names}")
        for t, name in top:
            print(f"  {t:6.3f} s  {name}")


if __name__ == "__main__":
    main()
