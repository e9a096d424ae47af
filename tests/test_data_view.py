"""Viewer (MP4/PNG), `di2 info`, and combining datasets."""

from __future__ import annotations

from pathlib import Path

import cv2
import pytest

from di2_trl import keys
from di2_trl.cli import main
from di2_trl.data.combine import combine_datasets
from di2_trl.data.storage import open_dataset
from di2_trl.data.synthetic import make_synthetic_dataset


@pytest.fixture(scope="module")
def root(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return make_synthetic_dataset(tmp_path_factory.mktemp("view") / "ds")


def test_view_writes_mp4_and_png(root: Path, tmp_path: Path) -> None:
    mp4, png = tmp_path / "ep.mp4", tmp_path / "f.png"
    assert main(["view", str(root), "--episode", "1", "--out", str(mp4)]) == 0
    cap = cv2.VideoCapture(str(mp4))
    assert int(cap.get(cv2.CAP_PROP_FRAME_COUNT)) == open_dataset(root).manifest["episodes"][1]["length"]
    assert main(["view", str(root), "--episode", "0", "--frame", "3", "--out", str(png)]) == 0
    img = cv2.imread(str(png))
    assert img is not None and img.shape[0] > img.shape[1]  # two camera rows and the action plot
    assert main(["view", str(root), "--episode", "99", "--frame", "0", "--out", str(png)]) != 0


def test_view_refuses_an_output_name_of_the_other_format(root: Path, tmp_path: Path, capsys) -> None:
    assert main(["view", str(root), "--frame", "3", "--out", str(tmp_path / "f.mp4")]) == 2
    assert "f.mp4: a frame (--frame) is written as .png" in capsys.readouterr().err
    assert main(["view", str(root), "--out", str(tmp_path / "ep.png")]) == 2
    assert "ep.png: a video is written as .mp4" in capsys.readouterr().err
    assert not list(tmp_path.iterdir())


def test_info_prints_summary(root: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["info", str(root), "--verify", "full"]) == 0
    out = capsys.readouterr().out
    assert "6 episodes" in out and "synthetic/task1" in out and "bytes/step" in out
    assert main(["info", str(root.parent / "nope")]) == 2
    assert "not found" in capsys.readouterr().err


def test_combine_unions_tasks_and_renumbers(root: Path, tmp_path: Path) -> None:
    other = make_synthetic_dataset(tmp_path / "b", tasks=3, episodes_per_task=1)
    out = combine_datasets([root, other], tmp_path / "all")
    a, b = open_dataset(root), open_dataset(other)
    assert out.num_episodes == a.num_episodes + b.num_episodes
    assert out.num_steps == a.num_steps + b.num_steps
    assert out.task_names == ["synthetic/task0", "synthetic/task1", "synthetic/task2"]
    # the last episode is b's task2 episode, with its frames
    last = out.manifest["episodes"][-1]
    assert last["task_index"] == 2 and int(out.data.get(keys.TASK_INDEX)[-1]) == 2
    assert (out.root / "config.yaml").is_file()
    assert int(out.data.get(keys.EPISODE)[-1]) == out.num_episodes - 1
    src = b.episode(2, decode=False).get(keys.rgb("front"))
    assert (out.data.get(keys.rgb("front"))[last["start"] :] == src).all()
    with pytest.raises(FileExistsError):
        combine_datasets([root], tmp_path / "all")


def test_cache_command_lists_and_rejects_bad_encoder(root: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["cache", str(root), "--list"]) == 0
    assert "no feature caches" in capsys.readouterr().out
    assert main(["cache", str(root), "--encoder", "no_such_module:factory"]) == 2
    assert "cannot import" in capsys.readouterr().err


def test_interrupted_combine_is_redone(root: Path, tmp_path: Path) -> None:
    out = tmp_path / "c"
    combine_datasets([root], out)
    (out / "manifest.json").unlink()  # as if killed before the manifest was written
    assert combine_datasets([root], out).num_episodes == open_dataset(root).num_episodes


def test_combine_keeps_the_sources_shared_layout(root: Path, tmp_path: Path) -> None:
    za = combine_datasets([root], tmp_path / "za", layout="zstd")
    zb = combine_datasets([root], tmp_path / "zb", layout="zstd")
    both = combine_datasets([za, zb], tmp_path / "both", layout=None)
    assert both.layout == "zstd" and both.num_steps == 2 * za.num_steps
    front = keys.rgb("front")
    assert (both.rows(slice(0, za.num_steps)).get(front) == za.rows(slice(None)).get(front)).all()
    assert combine_datasets([root, zb], tmp_path / "mixed", layout=None).layout == "raw"
