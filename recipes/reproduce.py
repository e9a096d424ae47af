"""``python recipes/reproduce.py --scale small`` (or ``python -m di2_trl.recipes.reproduce``): the paper's study,
the same as ``di2 reproduce``. The study itself is the package :mod:`di2_trl.study`."""

from __future__ import annotations


def cli(argv: list[str] | None = None) -> int:
    import argparse

    from di2_trl.commands import reproduce as command
    from di2_trl.study import reproduce

    ap = argparse.ArgumentParser(prog="recipes/reproduce.py", description=reproduce.__doc__.split("\n", 1)[0])
    command.add_arguments(ap)
    return command.run(ap.parse_args(argv))


if __name__ == "__main__":
    raise SystemExit(cli())
