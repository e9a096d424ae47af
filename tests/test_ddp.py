"""Data-parallel training through DistributedDataParallel: two gloo ranks under ``torchrun`` end with the
weights of one process trained on the same global batches, and the checkpoints keep their keys."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file

from di2_trl.train.distributed import DistInfo, data_parallel
from tests.helpers import ddp_stage

ROOT = Path(__file__).resolve().parents[1]


def torchrun(nproc: int, *args: str, timeout: float = 180) -> None:
    """``torchrun --standalone`` (a free port, picked by the launcher) with one thread per rank; its output is
    shown when it fails."""
    env = {**os.environ, "PYTHONPATH": str(ROOT), "OMP_NUM_THREADS": "1"}
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", f"--nproc_per_node={nproc}", *args]
    done = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=timeout, cwd=ROOT)
    assert done.returncode == 0, f"{' '.join(cmd)} failed:\n{done.stdout[-3000:]}\n{done.stderr[-3000:]}"


@pytest.fixture(scope="module")
def two_ranks(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("ddp")
    torchrun(2, str(Path(ddp_stage.__file__)), str(out))
    return out


def _one_process(stage: str, variant: str) -> dict[str, torch.Tensor]:
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        chains = ddp_stage.train(stage, variant, DistInfo())
    finally:
        torch.set_num_threads(threads)
    return {k: v.detach() for k, v in chains.modules.state_dict().items()}


def test_two_ranks_match_one_process_on_the_global_batch(two_ranks):
    ref = _one_process("baseline", "cmkd")
    run = two_ranks / "baseline-cmkd"
    r0, r1 = (load_file(str(run / f"rank{r}" / "weights.safetensors")) for r in (0, 1))
    assert set(r0) == set(ref) and not [k for k in r0 if k.startswith("module.")]  # the keys of one process
    trained = [k for k in ref if k.split(".", 1)[0] in {"proj_rgb", "fusion", "head"}]
    torch.manual_seed(0)
    start = ddp_stage.build_policy("cmkd", ddp_stage.CFG).modules.state_dict()
    assert any(not torch.allclose(ref[k], start[k]) for k in trained)  # the steps did move the weights
    for k in ref:  # Adam amplifies the rounding of mean-of-means against one mean: ~2e-6 after 3 steps
        torch.testing.assert_close(r0[k], ref[k], rtol=1e-4, atol=1e-5, msg=lambda m, k=k: f"{k}: {m}")
        assert torch.equal(r0[k], r1[k]), k  # the ranks in lockstep


def test_the_codebook_stays_identical_on_every_rank(two_ranks):
    # the re-initialisation moves the codewords in the forward pass, outside DDP's gradient averaging
    r0, r1 = (load_file(str(two_ranks / "codebook-di2" / f"rank{r}" / "weights.safetensors")) for r in (0, 1))
    torch.manual_seed(0)
    start = ddp_stage.build_policy("di2", ddp_stage.CFG).modules.state_dict()["codebook.embed"]
    assert not torch.allclose(r0["codebook.embed"], start)
    assert torch.equal(r0["codebook.embed"], r1["codebook.embed"])
    assert torch.equal(r0["codebook.usage"], r1["codebook.usage"])


def test_one_process_is_not_wrapped_and_nothing_trainable_is_refused(tmp_path):
    import torch.distributed as dist

    net = torch.nn.Linear(2, 2)
    assert data_parallel(net, DistInfo()) is net
    net.requires_grad_(False)
    dist.init_process_group("gloo", init_method=f"file://{tmp_path / 'pg'}", rank=0, world_size=1)
    try:
        with pytest.raises(ValueError, match="Linear has no parameter that requires a gradient"):
            data_parallel(net, DistInfo(0, 2))
    finally:
        dist.destroy_process_group()
