"""The ``di2`` command. Each subcommand lives in ``di2_trl/commands/<name>.py`` and defines
``HELP``, ``add_arguments(parser)`` and ``run(args) -> int``."""

from __future__ import annotations

import argparse
import importlib
import importlib.util
import sys

# subcommand -> module; order is the order of `di2 --help`
COMMANDS: dict[str, str] = {
    "tasks": "di2_trl.commands.tasks",
    "show": "di2_trl.commands.show",
    "collect": "di2_trl.commands.collect",
    "info": "di2_trl.commands.info",
    "convert": "di2_trl.commands.convert",
    "view": "di2_trl.commands.view",
    "cache": "di2_trl.commands.cache",
    "train": "di2_trl.commands.train",
    "eval": "di2_trl.commands.eval",
    "report": "di2_trl.commands.report",
    "analyze": "di2_trl.commands.analyze",
    "quickstart": "di2_trl.commands.quickstart",
    "reproduce": "di2_trl.commands.reproduce",
}

# errors that carry a message meant for the user: printed without a traceback (OSError: a full disk,
# a permission, a missing file — its message names the file)
USER_ERRORS: tuple[type[BaseException], ...] = (ValueError, KeyError, OSError, MemoryError)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="di2", description="DI²: depth information injection on TorchRL.")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True
    for name, module_name in COMMANDS.items():
        if importlib.util.find_spec(module_name) is None:
            continue
        module = importlib.import_module(module_name)
        p = sub.add_parser(name, help=module.HELP, description=module.HELP)
        module.add_arguments(p)
        p.set_defaults(_run=module.run)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args._run(args) or 0)
    except KeyboardInterrupt:
        print(f"di2 {args.command}: interrupted", file=sys.stderr)
        return 130
    except USER_ERRORS as err:
        msg = err.args[0] if isinstance(err, KeyError) and err.args else err
        if isinstance(err, MemoryError):
            msg = f"out of memory ({err or 'allocation failed'}); use a smaller size, batch or fewer workers"
        print(f"di2 {args.command}: error: {msg}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
