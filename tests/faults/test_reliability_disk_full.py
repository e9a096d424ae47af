"""A disk that fills *after* the up-front checks passed (issue 33 items 7 and 8): during a collection and
during an evaluation. Each ends in a one-line error naming the file being written, and the same command
then finishes with the bytes of an uninterrupted run."""

from __future__ import annotations

import errno
import json
from pathlib import Path

import pytest
import torch

from di2_trl.cli import main
from di2_trl.data.collect import collect
from di2_trl.io import atomic_write_bytes
from tests.faults.test_disk_full import CFG
from tests.faults.test_eval_runs import ARGS, _files


def fill(disk: Path, leave_kib: int) -> Path:
    """Fill ``disk`` with a ballast file (another program's), leaving about ``leave_kib`` KiB free."""
    import shutil

    ballast = disk / "ballast"
    free = shutil.disk_usage(disk).free - leave_kib * 1024
    with open(ballast, "wb") as fh:
        fh.write(b"\0" * max(0, free))
    return ballast


def test_an_atomic_write_on_a_full_disk_names_the_file(small_disk) -> None:
    disk = small_disk(64)
    fill(disk, 0)
    target = disk / "sub" / "weights.safetensors"
    with pytest.raises(OSError, match=rf"no space left on device while writing {target} \(0.06 MiB\)") as err:
        atomic_write_bytes(target, b"x" * 65536)
    assert err.value.errno == errno.ENOSPC
    assert not list((disk / "sub").iterdir())  # no temporary left


def test_a_full_disk_while_logging_names_the_log_file(tmp_path: Path) -> None:
    from di2_trl.train.loop import log_scalars

    class FullLogger:
        log_dir = str(tmp_path / "logs")

        def log_scalar(self, *a, **k):  # noqa: ANN002, ANN003, ANN202
            raise OSError(errno.ENOSPC, "No space left on device")

    with pytest.raises(OSError, match=rf"while writing {tmp_path / 'logs' / 'scalars' / 'loss.csv'}"):
        log_scalars(FullLogger(), {"loss": 1.0}, 3)


def test_disk_fills_during_a_collection_after_the_plan_passed(small_disk, tmp_path: Path, monkeypatch,
                                                              capsys) -> None:
    import di2_trl.data.collect as c

    ref = collect(CFG, tmp_path / "ref", workers=1, progress=False)
    disk = small_disk(8192)
    out = disk / "ds"
    argv = ["collect", "--suite", "goal", "--task", "open_drawer", "--demos", "2", "--seed", "5", "--size", "16",
            "--workers", "1", "--no-progress", "--out", str(out)]
    real_plan, ballast, calls = c._check_plan, [], []

    def plan_then_fill(*a, **k):  # noqa: ANN002, ANN003, ANN202
        real_plan(*a, **k)  # passes: the disk is large enough
        calls.append(1)
        if len(calls) == 2:  # the check under the directory's lock, before the first episode
            ballast.append(fill(disk, 24))  # then another program fills the disk

    monkeypatch.setattr(c, "_check_plan", plan_then_fill)
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert "no space left on device" in err and str(out) in err and "Traceback" not in err
    assert not (out / "manifest.json").exists()
    ballast[0].unlink()  # space again: the same command resumes
    assert main(argv) == 0
    arrays = {k: v["sha256"] for k, v in json.loads((out / "manifest.json").read_text())["arrays"].items()}
    assert arrays == {k: v["sha256"] for k, v in json.loads((ref / "manifest.json").read_text())["arrays"].items()}
    assert not list(out.rglob(".*.tmp")) and not (out / "chunks").exists()


def test_disk_fills_during_an_evaluation(small_disk, tmp_path: Path, capsys) -> None:
    from di2_trl.checkpoint import save_checkpoint
    from di2_trl.modules.config import tiny_config
    from di2_trl.policies import build_policy

    torch.manual_seed(0)
    ckpt = save_checkpoint(tmp_path / "rgb", build_policy("rgb", tiny_config()),
                           extra={"env": {"height": 32, "width": 32}})
    ref = tmp_path / "ref"
    assert main(["eval", str(ckpt), *ARGS, "--out", str(ref)]) == 0
    disk = small_disk(8192)
    out = disk / "run"
    ballast = fill(disk, 8)  # a page or two: the evaluation starts, then its writes fail
    assert main(["eval", str(ckpt), *ARGS, "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert "no space left on device while writing" in err and str(out) in err and "Traceback" not in err
    assert 0 < len(list((out / "episodes").glob("*.json"))) < 6  # it failed mid-evaluation
    assert not (out / "results.json").exists() or json.loads((out / "results.json").read_text())["complete"] is False
    ballast.unlink()
    assert main(["eval", str(ckpt), *ARGS, "--out", str(out)]) == 0
    got, want = _files(out), _files(ref)
    assert sorted(got) == sorted(want)
    assert {k: v for k, v in got.items() if not k.startswith("results.")} == \
        {k: v for k, v in want.items() if not k.startswith("results.")}
    for name in ("results.json", "results.md"):
        assert got[name].replace(str(out).encode(), b"RUN") == want[name].replace(str(ref).encode(), b"RUN")


def test_compressed_frames_on_a_full_disk_name_their_file(small_disk) -> None:
    from di2_trl.data.frames import FrameWriter

    disk = small_disk(64)
    fill(disk, 0)
    writer = FrameWriter(disk, ("rgb", "front"), chunk=2, codec="zlib")
    torch.manual_seed(0)
    with pytest.raises(OSError, match=rf"no space left on device while writing {disk / writer.blob_file}"):
        for _ in range(8):  # incompressible frames: more than any buffer holds
            writer.append(torch.randint(0, 255, (2, 3, 64, 64), dtype=torch.uint8))
        writer.close()
