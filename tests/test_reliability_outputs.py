"""`--out FILE` never overwrites a file that its command did not write, and never writes into a dataset,
a checkpoint or an evaluation directory (issue 33 item 1: `di2 report RUN --out DS/manifest.json` replaced
the dataset's manifest and exited 0)."""

from __future__ import annotations

from pathlib import Path

import pytest

from di2_trl.cli import main
from di2_trl.data.synthetic import make_synthetic_dataset
from tests.test_eval_report import _res


@pytest.fixture(scope="module")
def dataset(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return make_synthetic_dataset(tmp_path_factory.mktemp("outfile") / "ds")


@pytest.fixture()
def run(tmp_path: Path) -> Path:
    _res("di2", "rgb", 7, n=3).save(tmp_path / "eval")
    return tmp_path / "eval"


def _checkpoint(root: Path) -> Path:
    from di2_trl.checkpoint import save_checkpoint
    from di2_trl.modules.config import tiny_config
    from di2_trl.policies import build_policy

    return save_checkpoint(root / "ck", build_policy("rgb", tiny_config()))


def test_report_never_overwrites_a_data_file(dataset: Path, run: Path, tmp_path: Path, capsys) -> None:
    ck = _checkpoint(tmp_path)
    targets = [dataset / "manifest.json", dataset / "data" / "new.md", ck / "checkpoint.json", ck / "notes.md",
               run / "results.json", run / "report.md"]
    before = {p: p.read_bytes() for p in targets if p.exists()}
    for target in targets:
        for extra in ([], ["--overwrite"]):
            assert main(["report", str(run), "--out", str(target), *extra]) == 2, target
            err = capsys.readouterr().err
            assert f"--out {target}: refusing to write into" in err and "Traceback" not in err
    assert {p: p.read_bytes() for p in targets if p.exists()} == before
    assert not (dataset / "data" / "new.md").exists() and not (ck / "notes.md").exists()
    assert not (run / "report.md").exists()


def test_report_overwrites_only_its_own_report_and_only_when_asked(run: Path, tmp_path: Path, capsys) -> None:
    notes = tmp_path / "notes.md"
    notes.write_text("my notes\n")
    for extra in ([], ["--overwrite"]):
        assert main(["report", str(run), "--out", str(notes), *extra]) == 2
        assert "exists and is not a report; refusing to overwrite it" in capsys.readouterr().err
    assert notes.read_text() == "my notes\n"
    out = tmp_path / "r.md"
    assert main(["report", str(run), "--out", str(out)]) == 0
    first = out.read_text()
    assert main(["report", str(run), "--out", str(out)]) == 2
    assert "a report exists there; pass --overwrite" in capsys.readouterr().err
    assert main(["report", str(run), "--out", str(out), "--overwrite"]) == 0
    assert out.read_text() == first
    # a chart of the new report's name that something else wrote
    (tmp_path / "s_rgb.png").write_bytes(b"not mine")
    assert main(["report", str(run), "--out", str(tmp_path / "s.md")]) == 2
    assert "would overwrite" in capsys.readouterr().err and not (tmp_path / "s.md").exists()
    assert (tmp_path / "s_rgb.png").read_bytes() == b"not mine"
    assert main(["report", str(run), "--out", str(tmp_path)]) == 2
    assert "is a directory" in capsys.readouterr().err


def test_view_never_overwrites_a_file_it_did_not_write(dataset: Path, tmp_path: Path, capsys) -> None:
    other = tmp_path / "other.mp4"
    other.write_bytes(b"some bytes that are not a video")
    for extra in ([], ["--overwrite"]):
        assert main(["view", str(dataset), "--out", str(other), *extra]) == 2
        assert "exists and is not a video" in capsys.readouterr().err
    assert other.read_bytes() == b"some bytes that are not a video"
    png = tmp_path / "f.png"
    assert main(["view", str(dataset), "--frame", "1", "--out", str(png)]) == 0
    assert main(["view", str(dataset), "--frame", "1", "--out", str(png)]) == 2
    assert "pass --overwrite" in capsys.readouterr().err
    assert main(["view", str(dataset), "--frame", "2", "--out", str(png), "--overwrite"]) == 0
    assert main(["view", str(dataset), "--frame", "1", "--out", str(dataset / "f.png")]) == 2
    assert "which is a dataset" in capsys.readouterr().err and not (dataset / "f.png").exists()


def test_reproduce_publish_is_refused_over_data_or_a_foreign_file_before_the_study(dataset: Path, run: Path,
                                                                                   tmp_path: Path, capsys) -> None:
    notes = tmp_path / "notes.md"
    notes.write_text("mine\n")
    study = tmp_path / "study"
    for target, message in ((notes, "exists and is not a published study"),
                            (dataset / "RESULTS.md", "which is a dataset"),
                            (run / "RESULTS.md", "which is an evaluation")):
        assert main(["reproduce", f"out_dir={study}", "--publish", str(target)]) == 2
        assert f"--publish {target}: " in (err := capsys.readouterr().err) and message in err, err
    assert notes.read_text() == "mine\n" and not (dataset / "RESULTS.md").exists()
    assert not study.exists()  # refused before the study started
    from di2_trl.outfile import check_output_file, starts_with
    from di2_trl.study.report import PUBLISHED_TITLE

    old = tmp_path / "RESULTS.md"
    old.write_text(PUBLISHED_TITLE + ", 3 fine-tuning seeds\n")  # an earlier publication: replaced (documented use)
    assert check_output_file(old, kind="published study", is_own=starts_with(PUBLISHED_TITLE.encode()),
                             overwrite=True, flag="--publish") == old
