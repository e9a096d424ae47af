"""Non-finite values named at their source (issue 33 item 4): a NaN action whose checksum matches passed
`di2 info --verify full`, then training died with "non-finite loss nan at step 0"; one in the validation
split gave "summary.json: refusing to write a non-finite number" and left a step checkpoint behind."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from di2_trl.cli import main
from di2_trl.data import manifest as mf
from di2_trl.data.storage import open_dataset
from di2_trl.data.synthetic import make_synthetic_dataset
from di2_trl.data.windows import WindowConfig, split_episodes
from di2_trl.io import sha256_file
from di2_trl.recipes.train_stage import run_stage
from tests.test_recipes import tiny_run


def poison(root: Path, key: str, episode: int, step: int, value: float = float("nan")) -> Path:
    """Write ``value`` into ``key`` at ``episode``/``step`` and re-sign the manifest, so every checksum matches."""
    man = json.loads((root / mf.MANIFEST).read_text())
    entry = man["arrays"][f"data:{key}"]
    arr = np.memmap(root / entry["file"], dtype=entry["dtype"], mode="r+", shape=tuple(entry["shape"]))
    arr[man["episodes"][episode]["start"] + step, 0] = value
    arr.flush()
    del arr
    entry["sha256"] = sha256_file(root / entry["file"])
    (root / mf.MANIFEST).write_text(json.dumps(man, indent=2))
    return root / entry["file"]


@pytest.fixture()
def data(tmp_path: Path) -> Path:
    return make_synthetic_dataset(tmp_path / "ds", episodes_per_task=3, tasks=2, size=16)


@pytest.mark.parametrize(("key", "value"), [("action", float("nan")), ("proprio", float("inf"))])
def test_info_verify_full_names_the_file_episode_and_step(data: Path, capsys, key: str, value: float) -> None:
    path = poison(data, key, episode=2, step=5, value=value)
    assert main(["info", str(data), "--verify", "full"]) == 2
    err = capsys.readouterr().err
    assert f"{path}: key '{key}' holds NaN/inf at episode 2 step 5" in err and "Traceback" not in err


def test_a_non_finite_value_in_the_final_observations_names_its_episode(data: Path) -> None:
    entry = json.loads((data / mf.MANIFEST).read_text())["arrays"]["final:proprio"]
    arr = np.memmap(data / entry["file"], dtype=entry["dtype"], mode="r+", shape=tuple(entry["shape"]))
    arr[4, 1] = np.nan
    arr.flush()
    del arr
    man = json.loads((data / mf.MANIFEST).read_text())
    man["arrays"]["final:proprio"]["sha256"] = sha256_file(data / entry["file"])
    (data / mf.MANIFEST).write_text(json.dumps(man))
    with pytest.raises(mf.DatasetError, match=r"final/proprio.memmap: key 'proprio' holds NaN/inf at episode 4 "
                                              r"\(final observation\)"):
        open_dataset(data, verify="full")


def _split(data: Path) -> tuple[list[int], list[int]]:
    return split_episodes(open_dataset(data, verify="size"), 0.34, WindowConfig().split_seed)


@pytest.mark.parametrize("split", ["train", "val"])
def test_training_refuses_the_dataset_before_its_first_step(data: Path, tmp_path: Path, split: str) -> None:
    open_dataset(data)  # verified once before the damage: the changed manifest makes the next open verify again
    train, val = _split(data)
    path = poison(data, "action", episode=(train if split == "train" else val)[0], step=3)
    with pytest.raises(mf.DatasetError, match=rf"{path}: key 'action' holds NaN/inf at episode \d+ step 3"):
        run_stage(tiny_run(data, tmp_path / "run"))
    assert not list((tmp_path / "run").glob("checkpoints/step_*"))


def test_a_nan_validation_loss_stops_the_run_before_its_step_checkpoint(data: Path, tmp_path: Path,
                                                                        monkeypatch) -> None:
    """A NaN that no dataset check saw (here: the check switched off) is refused at the validation that meets
    it, not at summary.json after a step checkpoint has recorded it."""
    from di2_trl.data import storage

    monkeypatch.setattr(storage, "check_finite", lambda *a, **k: None)
    _, val = _split(data)
    poison(data, "action", episode=val[0], step=1)
    with pytest.raises(FloatingPointError, match=r"non-finite validation loss .*val/loss"):
        run_stage(tiny_run(data, tmp_path / "run"))
    assert not list((tmp_path / "run").glob("checkpoints/step_*"))
    assert not (tmp_path / "run" / "summary.json").exists()


def test_validate_refuses_a_non_finite_mean() -> None:
    from tensordict import TensorDict

    from di2_trl.train.distributed import DistInfo
    from di2_trl.train.loop import validate

    class NaNLoss(torch.nn.Module):
        def forward(self, td):  # noqa: ANN001, ANN201
            return TensorDict({"loss_bc": torch.tensor(float("nan"))}, [])

    with pytest.raises(FloatingPointError, match="val/loss"):
        validate(NaNLoss(), [TensorDict({}, [])], DistInfo())
