"""The ``di2`` command. Each subcommand lives in ``di2_trl/commands/<name>.py`` and defines
``HELP``, ``add_arguments(parser)`` and ``run(args) -> int``."""

from __future__ import annotations

import argparse
import importlib
import importlib.util
import io
import os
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
    "compare": "di2_trl.commands.compare",
    "analyze": "di2_trl.commands.analyze",
    "quickstart": "di2_trl.commands.quickstart",
    "reproduce": "di2_trl.commands.reproduce",
}

# errors that carry a message meant for the user: printed without a traceback (OSError: a full disk,
# a permission, a missing file — its message names the file)
USER_ERRORS: tuple[type[BaseException], ...] = (ValueError, KeyError, OSError, MemoryError)


def _command_in(argv: list[str]) -> str | None:
    """The subcommand named in ``argv`` (its first word that is not an option; the top level has no option with a
    value)."""
    return next((a for a in argv if not a.startswith("-")), None)


def build_parser(argv: list[str] | None = None) -> argparse.ArgumentParser:
    """The ``di2`` parser. With ``argv``, only the subcommand it names gets its arguments (``add_arguments`` may
    import what its choices need, e.g. ``di2 train``'s stage names): ``di2 --help`` and ``di2 tasks`` start without
    importing torch. Without ``argv``, every subcommand gets its arguments."""
    parser = argparse.ArgumentParser(prog="di2", description="DI²: depth information injection on TorchRL.")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True
    wanted = _command_in(argv) if argv is not None else None
    for name, module_name in COMMANDS.items():
        if importlib.util.find_spec(module_name) is None:
            continue
        module = importlib.import_module(module_name)
        p = sub.add_parser(name, help=module.HELP, description=module.HELP)
        if argv is None or name == wanted:
            module.add_arguments(p)
        p.set_defaults(_run=module.run)
    return parser


def _quiet_stdout() -> None:
    """After a closed pipe (``di2 tasks | head``): point stdout at /dev/null, so that the interpreter's last flush at
    exit does not report the pipe again."""
    try:
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
    except (OSError, ValueError, io.UnsupportedOperation):  # no file descriptor (a captured stdout)
        pass


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    parser = build_parser(argv)
    args = parser.parse_args(argv)
    try:
        code = int(args._run(args) or 0)
        sys.stdout.flush()  # a closed pipe is reported here, not at exit
        return code
    except BrokenPipeError:
        # the reader stopped reading (`| head`): what it wanted was written; leave as the shell's tools do
        _quiet_stdout()
        return 141  # 128 + SIGPIPE, the status of a tool the closed pipe ended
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
