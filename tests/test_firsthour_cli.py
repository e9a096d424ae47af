"""The ``di2`` command starts light and leaves quietly: ``di2 --help`` and ``di2 tasks`` import no torch (the time
itself is measured by bench/bench_cli.py, not asserted), and a closed pipe (``di2 tasks | head``) is no error."""

from __future__ import annotations

import subprocess
import sys

import pytest

from di2_trl.cli import build_parser

_PROBE = """
import sys
from di2_trl.cli import main
try:
    code = main({argv!r})
except SystemExit as e:
    code = e.code
print("CODE", code, "TORCH", "torch" in sys.modules, "TORCHRL", "torchrl" in sys.modules, file=sys.stderr)
"""


@pytest.mark.parametrize("argv", [["--help"], ["tasks", "--suite", "goal"]])
def test_help_and_tasks_import_no_torch(argv):
    out = subprocess.run([sys.executable, "-c", _PROBE.format(argv=argv)], capture_output=True, text=True,
                         timeout=120)
    assert "CODE 0 TORCH False TORCHRL False" in out.stderr, out.stderr[-2000:]
    assert ("goal/open_drawer" if "tasks" in argv else "COMMAND") in out.stdout


def test_a_closed_pipe_ends_the_command_quietly():
    proc = subprocess.Popen([sys.executable, "-m", "di2_trl.cli", "tasks"], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE)
    proc.stdout.close()  # the reader is gone before the first line is written, as `| head` after its lines
    _, err = proc.communicate(timeout=120)
    assert err.decode() == ""
    assert proc.returncode == 141  # 128 + SIGPIPE, what a shell reports for a tool a closed pipe ended


def test_the_full_parser_still_has_every_command_s_arguments():
    args = build_parser().parse_args(["train", "warmup", "train.steps=3"])
    assert args.stage == "warmup" and args.overrides == ["train.steps=3"]
    assert build_parser(["tasks"]).parse_args(["tasks", "--json"]).json is True
