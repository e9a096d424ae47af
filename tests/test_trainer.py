from pathlib import Path

import pytest
import torch

from di2_trl.train import TrainConfig
from tests.helpers.tiny_regression import make_trainer

CFG = TrainConfig(steps=12, ckpt_every=4, val_every=6, log_every=1, batch_size=16)


def test_loss_decreases_and_files_written(tmp_path):
    summary = make_trainer(tmp_path, CFG.replace(steps=60, optim={"lr": 1e-2, "warmup_steps": 0})).fit()
    assert summary["final_loss"] < 0.5 * 14.25  # variance of y = |W|^2 at the start
    assert (tmp_path / "checkpoints" / "latest.json").is_file()
    assert (tmp_path / "logs" / "train" / "scalars" / "loss_mse.csv").is_file()
    assert "val/loss" in summary


def test_resume_after_kill_continues_identically(tmp_path):
    full = make_trainer(tmp_path / "full", CFG)
    full.fit()
    reference = [h["loss"] for h in full.history]

    class Killed(Exception):
        pass

    def kill_at_10(step, _):
        if step == 10:  # two steps past the checkpoint at step 8: their work is lost
            raise Killed

    with pytest.raises(Killed):
        make_trainer(tmp_path / "cut", CFG, on_step=kill_at_10).fit()
    resumed = make_trainer(tmp_path / "cut", CFG)
    resumed.fit(resume=True)
    assert [h["loss"] for h in resumed.history] == pytest.approx(reference[8:], rel=1e-6, abs=1e-7)
    rows = (tmp_path / "cut" / "logs" / "train" / "scalars" / "loss_mse.csv").read_text().splitlines()
    assert [int(r.split(",")[0]) for r in rows] == list(range(1, 13))  # no step logged twice


def test_resume_refuses_corrupt_pointer(tmp_path):
    make_trainer(tmp_path, CFG.replace(steps=4)).fit()
    (tmp_path / "checkpoints" / "latest.json").write_text('{"path": "step_0000999", "step": 999}')
    with pytest.raises(FileNotFoundError, match="missing checkpoint"):
        make_trainer(tmp_path, CFG).fit(resume=True)


@pytest.mark.slow  # torchrun ranks
def test_ddp_two_processes_average_gradients(tmp_path):
    from tests.test_ddp import torchrun

    torchrun(2, str(Path(__file__).parent / "helpers" / "tiny_regression.py"), str(tmp_path), timeout=240)
    r0, r1 = torch.load(tmp_path / "rank0.pt"), torch.load(tmp_path / "rank1.pt")
    # each rank saw different data, yet after averaging the gradients they stay in lockstep
    assert torch.equal(r0["params"], r1["params"]) and torch.equal(r0["grads"], r1["grads"])
    assert (tmp_path / "checkpoints" / "latest.json").is_file()
    assert not list(tmp_path.glob("logs/*/scalars/*.csv.tmp"))


class _GatherLoss(torch.nn.Module):
    """Advanced indexing, whose backward (CPU ``index_put_`` with accumulation) adds atomically in
    thread order when more than one thread runs it."""

    def __init__(self) -> None:
        super().__init__()
        self.w = torch.nn.Parameter(torch.randn(64, 256))

    def forward(self, td):
        from tensordict import TensorDict

        return TensorDict({"loss_g": ((self.w[td["idx"]] - td["v"]) ** 2).mean()}, [])


def _gather_run(out: Path, deterministic: bool = True) -> torch.Tensor:
    from tensordict import TensorDict

    from tests.helpers.tiny_regression import TinyRun

    torch.manual_seed(0)
    model = _GatherLoss()
    cfg = TrainConfig(steps=4, ckpt_every=100, val_every=100, log_every=1, num_threads=2, logger="none")
    cfg = cfg.replace(optim={"lr": 1e-2, "warmup_steps": 0}, deterministic=deterministic)

    def sample() -> TensorDict:
        return TensorDict({"idx": torch.randint(0, 64, (4096,)), "v": torch.randn(4096, 256)}, [4096])

    TinyRun(model, cfg, out, sample_fn=sample, val=lambda: [sample()]).fit()
    return model.w.detach().clone()


def test_deterministic_mode_skips_the_nan_fill_and_keeps_the_weights(tmp_path, monkeypatch):
    """Deterministic mode fills every new tensor with NaN by default; the loop turns that off (time only) and
    restores the caller's setting. The same run with the fill gives the same weights."""
    import contextlib

    from torch.utils import deterministic

    from di2_trl.recipes import train_stage
    from di2_trl.train.loop import deterministic_algorithms

    before = deterministic.fill_uninitialized_memory
    with deterministic_algorithms(True):
        assert deterministic.fill_uninitialized_memory is False
    assert deterministic.fill_uninitialized_memory is before
    threads = torch.get_num_threads()
    try:
        plain = _gather_run(tmp_path / "a")
        inner = train_stage.deterministic_algorithms

        @contextlib.contextmanager
        def with_fill(on: bool):
            with inner(on):
                deterministic.fill_uninitialized_memory = True
                yield

        monkeypatch.setattr(train_stage, "deterministic_algorithms", with_fill)
        filled = _gather_run(tmp_path / "b")
    finally:
        torch.set_num_threads(threads)
    assert torch.equal(plain, filled)


def test_training_is_reproducible_with_two_threads(tmp_path):
    threads = torch.get_num_threads()
    try:
        runs = [_gather_run(tmp_path / f"r{i}") for i in range(3)]
    finally:
        torch.set_num_threads(threads)
    assert all(torch.equal(runs[0], r) for r in runs[1:])
    assert not torch.are_deterministic_algorithms_enabled()  # the caller's setting is back after fit


def test_resume_verifies_the_training_state(tmp_path):
    import json

    from di2_trl.checkpoint import CheckpointError
    from di2_trl.train.state import OLD_STATE_FORMATS, STATE_JSON, STATE_TENSORS
    from tests.helpers.untrusted import flip_byte

    make_trainer(tmp_path, CFG.replace(steps=4)).fit()
    step = tmp_path / "checkpoints" / "step_0000004"
    meta = json.loads((step / STATE_JSON).read_text())
    assert set(meta["tensors"]) == {"file", "sha256", "tensors_sha256"}
    good = (step / STATE_TENSORS).read_bytes()
    flip_byte(step / STATE_TENSORS)
    with pytest.raises(CheckpointError, match=f"{step / STATE_TENSORS}: checksum does not match"):
        make_trainer(tmp_path, CFG.replace(steps=6)).fit(resume=True)
    (step / STATE_TENSORS).write_bytes(good)
    (step / STATE_JSON).write_text(json.dumps({k: v for k, v in meta.items() if k != "tensors"}))
    with pytest.raises(CheckpointError, match="no checksum record"):
        make_trainer(tmp_path, CFG.replace(steps=6)).fit(resume=True)
    # a state of an older format (no checksums, or the step in the JSON only): one format, a clear error
    for fmt in OLD_STATE_FORMATS:
        (step / STATE_JSON).write_text(json.dumps({**meta, "format": fmt}))
        with pytest.raises(CheckpointError, match=f"older format \\({fmt}\\).*start the run again"):
            make_trainer(tmp_path, CFG.replace(steps=6)).fit(resume=True)
    (step / STATE_JSON).write_text(json.dumps(meta))
    summary = make_trainer(tmp_path, CFG.replace(steps=6)).fit(resume=True)
    assert summary["steps"] == 6


def test_resume_refuses_a_step_that_disagrees_with_its_state(tmp_path):
    """An edited step (train_state.json 8 -> 5, or latest.json) would resume step-8 weights as step 5: refused."""
    import json

    from safetensors.torch import load_file

    from di2_trl.checkpoint import CheckpointError, write_tensor_file
    from di2_trl.train.state import STATE_FORMAT, STATE_JSON, STATE_TENSORS

    make_trainer(tmp_path, CFG.replace(steps=8)).fit()
    step = tmp_path / "checkpoints" / "step_0000008"
    meta = json.loads((step / STATE_JSON).read_text())
    (step / STATE_JSON).write_text(json.dumps({**meta, "step": 5}))
    with pytest.raises(CheckpointError, match="step 5 disagrees with the step 8 stored with its tensors"):
        make_trainer(tmp_path, CFG).fit(resume=True)
    (step / STATE_JSON).write_text(json.dumps(meta))
    pointer = tmp_path / "checkpoints" / "latest.json"
    pointer.write_text(json.dumps({"path": step.name, "step": 5}))
    with pytest.raises(CheckpointError, match=r"at step 8, its name and .*latest.json \(step 5\)"):
        make_trainer(tmp_path, CFG).fit(resume=True)
    pointer.write_text(json.dumps({"path": step.name, "step": 8}))
    # the tensors rewritten with step 5 and their checksums recorded: the optimiser's own step count still says 8
    tensors = load_file(str(step / STATE_TENSORS))
    sums = write_tensor_file(step / STATE_TENSORS, tensors, metadata={"step": 5, "format": STATE_FORMAT})
    (step / STATE_JSON).write_text(json.dumps({**meta, "step": 5, "tensors": {"file": STATE_TENSORS, **sums}}))
    with pytest.raises(CheckpointError, match="the optimiser has taken 8 steps, the state says 5"):
        make_trainer(tmp_path, CFG).fit(resume=True)
    sums = write_tensor_file(step / STATE_TENSORS, tensors, metadata={"step": 8, "format": STATE_FORMAT})
    (step / STATE_JSON).write_text(json.dumps({**meta, "tensors": {"file": STATE_TENSORS, **sums}}))
    assert make_trainer(tmp_path, CFG).fit(resume=True)["steps"] == 12
