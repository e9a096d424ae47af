import pytest

from di2_trl.io import atomic_dir, atomic_write_json, read_json


def test_atomic_write_leaves_no_temp(tmp_path):
    atomic_write_json(tmp_path / "a.json", {"x": 1})
    assert read_json(tmp_path / "a.json") == {"x": 1}
    assert [p.name for p in tmp_path.iterdir()] == ["a.json"]


def test_atomic_dir_removed_on_failure(tmp_path):
    with pytest.raises(RuntimeError), atomic_dir(tmp_path / "d") as d:
        (d / "f").write_text("x")
        raise RuntimeError("boom")
    assert list(tmp_path.iterdir()) == []


def test_atomic_dir_refuses_existing(tmp_path):
    (tmp_path / "d").mkdir()
    with pytest.raises(FileExistsError, match="refusing to overwrite"), atomic_dir(tmp_path / "d"):
        pass


def test_read_json_errors_name_file(tmp_path):
    (tmp_path / "b.json").write_text("{")
    with pytest.raises(ValueError, match="b.json"):
        read_json(tmp_path / "b.json")
    with pytest.raises(FileNotFoundError, match="missing.json"):
        read_json(tmp_path / "missing.json")
