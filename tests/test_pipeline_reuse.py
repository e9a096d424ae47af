"""A pipeline that takes its leading stages from another variant's pipeline ends where training them again
would: the DCM alone shares DI²'s warm-up and align bit for bit, MLP + DAC the MLP row's; a reused run
that trained differently, or is not finished, is refused."""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest
import torch

from di2_trl.checkpoint import read_weights
from di2_trl.recipes.pipeline import PipelineConfig, main, same_stage_training
from tests.test_recipes import data, pretrained  # noqa: F401 - fixtures

TRAIN = {"steps": 3, "batch_size": 2, "ckpt_every": 3, "val_every": 3, "val_batches": 1, "log_every": 1,
         "optim": {"warmup_steps": 0, "lr": 1e-3}}


def _pipeline(dataset: Path, init: Path, out: Path, variant: str, reuse: dict[str, str] | None = None,
              **train) -> PipelineConfig:
    stage = {**TRAIN, **train}
    return PipelineConfig.from_dict({
        "variant": variant, "datasets": [str(dataset)], "init_from": str(init), "out_dir": str(out),
        "window": {"window": 4, "stride": 2, "pad": 3, "val_fraction": 0.34}, "codebook_codes": 16,
        "warmup": stage, "align": stage, "codebook": stage, "finetune": stage, "reuse": reuse or {}})


@pytest.fixture(scope="module")
def trained(data, pretrained, tmp_path_factory):  # noqa: F811
    """The pipeline of a variant, trained once per module (variant → its out_dir)."""
    runs: dict[str, Path] = {}

    def get(variant: str) -> Path:
        if variant not in runs:
            runs[variant] = tmp_path_factory.mktemp(variant) / variant
            main(_pipeline(data, pretrained, runs[variant], variant))
        return runs[variant]
    return get


@pytest.fixture(scope="module")
def di2_runs(trained) -> Path:
    return trained("di2")


def _same(a: Path, b: Path) -> None:
    wa, wb = read_weights(a), read_weights(b)
    assert sorted(wa) == sorted(wb)
    assert [k for k in wa if not torch.equal(wa[k], wb[k])] == []


@pytest.mark.parametrize(("variant", "source", "stages"), [("di2_no_dac", "di2", ("warmup", "align")),
                                                           ("di2_no_dac", "di2", ("warmup",)),
                                                           ("di2_mlp", "di2_mlp_no_dac", ("warmup", "align"))])
def test_a_reused_stage_gives_the_weights_of_training_it_again(data, pretrained, trained, tmp_path,  # noqa: F811
                                                               variant, source, stages):
    src = trained(source)
    reuse = {s: str(src / s) for s in stages}
    shared = main(_pipeline(data, pretrained, tmp_path / "shared", variant, reuse))
    own = main(_pipeline(data, pretrained, tmp_path / "own", variant))
    _same(shared["finetune"], own["finetune"])  # the codebook too, where the source has none
    assert shared[stages[-1]] == src / stages[-1] / "model"
    assert not any((tmp_path / "shared" / s).exists() for s in stages)  # nothing trained again


def test_a_reused_run_that_trained_differently_or_is_unfinished_is_refused(data, pretrained, di2_runs,  # noqa: F811
                                                                         tmp_path):
    other = _pipeline(data, pretrained, tmp_path / "x", "di2_no_dac", {"warmup": str(di2_runs / "warmup")}, seed=1)
    with pytest.raises(ValueError, match=r"warmup.*trained differently \(train differ"):
        main(other)
    with pytest.raises(ValueError, match=r"trained differently \(init_from differ"):  # another start
        main(_pipeline(data, pretrained, tmp_path / "x", "di2_no_dac", {"warmup": str(di2_runs / "warmup")})
             .replace(init_from=str(di2_runs / "warmup" / "model")))
    copy = shutil.copytree(pretrained, tmp_path / "copy")  # the same start under another path is the same start
    moved = _pipeline(data, copy, tmp_path / "moved", "di2_no_dac", {s: str(di2_runs / s) for s in ("warmup", "align")})
    assert main(moved)["align"] == di2_runs / "align" / "model"
    with pytest.raises(ValueError, match="no run there"):
        main(_pipeline(data, pretrained, tmp_path / "y", "di2_no_dac", {"warmup": str(tmp_path / "none")}))
    unfinished = tmp_path / "unfinished"
    unfinished.mkdir()
    (unfinished / "run.yaml").write_bytes((di2_runs / "warmup" / "run.yaml").read_bytes())
    with pytest.raises(ValueError, match="not finished"):
        main(_pipeline(data, pretrained, tmp_path / "y", "di2_no_dac", {"warmup": str(unfinished)}))
    with pytest.raises(ValueError, match="not leading stages"):
        _pipeline(data, pretrained, tmp_path / "z", "di2_no_dac", {"align": str(di2_runs / "align")})
    with pytest.raises(ValueError, match="not leading stages"):
        _pipeline(data, pretrained, tmp_path / "z", "di2_no_dac",
                  {s: str(di2_runs / s) for s in ("warmup", "align", "finetune")})


def test_which_stages_variants_train_alike():
    assert same_stage_training("di2", "di2_no_dac", "warmup") and same_stage_training("di2", "di2_no_dac", "align")
    assert same_stage_training("di2_no_dac", "di2", "align") and same_stage_training("di2", "di2_gt", "warmup")
    assert not same_stage_training("di2", "di2_mlp", "warmup")  # the MLP in the DCM's place: another module
    assert same_stage_training("di2_mlp_no_dac", "di2_mlp", "align")
    assert not same_stage_training("di2", "di2_no_dac", "finetune")  # each fuses its own depth source
    assert not same_stage_training("di2", "di2_gt", "codebook")  # di2_gt has no align before it
    assert not same_stage_training("di2", "di2_no_dac", "codebook")  # di2_no_dac has no codebook
