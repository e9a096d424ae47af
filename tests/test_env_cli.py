"""`di2 tasks` and `di2 show`."""

from __future__ import annotations

import json

import pytest

from di2_trl.cli import main


def test_tasks_json(capsys):
    assert main(["tasks", "--json"]) == 0
    data = json.loads(capsys.readouterr().out)
    assert list(data) == ["spatial", "object", "goal", "long", "base"]
    row = data["goal"][0]
    assert set(row) == {"name", "instruction", "max_steps"}
    assert all(len(data[s]) == 10 for s in ("spatial", "object", "goal", "long"))


def test_tasks_suite_text_and_error(capsys):
    assert main(["tasks", "--suite", "goal"]) == 0
    assert "goal/open_drawer" in capsys.readouterr().out
    assert main(["tasks", "--suite", "nope"]) == 2
    assert "valid suites" in capsys.readouterr().err


def test_show_writes_pngs_and_video(tmp_path, capsys):
    assert main(["show", "goal/open_drawer", "--out", str(tmp_path), "--size", "32"]) == 0
    names = sorted(p.name for p in tmp_path.iterdir())
    assert "goal__open_drawer__front.png" in names and "goal__open_drawer__wrist.png" in names
    video = tmp_path / "goal__open_drawer__expert.mp4"
    assert video.stat().st_size > 1000
    import cv2

    img = cv2.imread(str(tmp_path / "goal__open_drawer__front.png"))
    assert img.shape == (32, 64, 3)  # RGB beside the depth colormap
    meta = json.loads((tmp_path / "goal__open_drawer__show.json").read_text())
    assert meta["expert_success"] is True


def test_show_unknown_task(tmp_path, capsys):
    assert main(["show", "goal/nope", "--out", str(tmp_path)]) == 2
    assert "valid tasks" in capsys.readouterr().err


@pytest.mark.parametrize("idx", [-1, 50])
def test_show_bad_seed_index(tmp_path, idx):
    assert main(["show", "goal/open_drawer", "--out", str(tmp_path), "--seed-index", str(idx)]) == 2
