"""Every component slot swapped by config alone: the contracts of di2_trl/modules/contracts.py are all a
component needs (VectorQuantize as the codebook, a user DCM and ViT through the training stages, a user
component in each slot through the train and deploy chains)."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file

from di2_trl import keys
from di2_trl.checkpoint import load_checkpoint, read_header
from di2_trl.data.synthetic import make_synthetic_dataset
from di2_trl.modules import tiny_config
from di2_trl.modules.contracts import SLOTS
from di2_trl.objectives import make_loss, total_loss
from di2_trl.policies import REGISTRY, UntrustedCodeError, build_policy, set_trainable
from di2_trl.recipes.train_stage import run_stage
from tests._di2_batch import frame_batch, open_gates, window_batch
from tests.test_recipes import tiny_run

CFG = tiny_config()
USER = "tests.helpers.user_components"
VQ = "di2_trl.contrib.vector_quantize:VectorQuantizeCodebook"
# the stage that trains each slot in the di2 chains (the ViT is frozen after pre-training)
STAGE = {"vit": None, "text": "finetune", "proj_rgb": "warmup", "proj_depth": "warmup", "dcm": "align",
         "codebook": "codebook", "fusion": "finetune", "head": "finetune"}


def test_the_slots_are_the_registry_kinds():
    assert set(SLOTS) == set(REGISTRY) == set(STAGE)


def _user(slot: str) -> str:
    from tests.helpers.user_components import USER as classes

    return f"{USER}:{classes[slot].__name__}"


@pytest.mark.parametrize("slot", SLOTS)
def test_a_user_component_in_every_slot_runs_train_and_deploy(slot):
    cfg = CFG.replace(components={slot: _user(slot)})
    with pytest.raises(UntrustedCodeError, match=f"components.{slot} = '{_user(slot)}'"):
        build_policy("di2", cfg)
    torch.manual_seed(0)
    ch = build_policy("di2", cfg, trust_code=True)
    assert type(ch.modules[slot]).__module__ == USER
    open_gates(ch) if slot != "fusion" else None
    ch.train.train()
    out = ch.train(window_batch(CFG, 2, 4))
    assert out[keys.POSE].shape == (2, 4, 6) and torch.isfinite(out[keys.POSE]).all()
    assert out[keys.CODEBOOK_LOSS].shape == (2, 4)
    # the stage that trains the slot: its loss reaches the user component's parameters
    stage = STAGE[slot]
    if stage is not None:
        params = set_trainable(ch, stage)
        mine = {id(p) for p in ch.modules[slot].parameters()}
        assert mine <= {id(p) for p in params}
        loss = make_loss("di2", stage, ch)
        total_loss(loss(window_batch(CFG, 2, 4))).backward()
        assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in ch.modules[slot].parameters())
    # deployment on RGB alone (no depth key), with the rolling history, and on RGB-D
    ch.deploy.eval()
    assert not [k for k in ch.deploy.in_keys if "depth" in str(k)]
    with torch.no_grad():
        td = ch.deploy(frame_batch(CFG, 2, depth=False))
        assert td[keys.ACTION].shape == (2, 7) and torch.isfinite(td[keys.ACTION]).all()
        assert td["next", *keys.HISTORY_LEN].view(-1).tolist() == [1, 1]
        assert ch.deploy_rgbd(frame_batch(CFG, 2))[keys.ACTION].shape == (2, 7)


def test_the_generic_deployment_head_equals_the_training_head_on_the_same_frames():
    """A head without last() is deployed through its forward: frame t of the rolling window = training at t."""
    torch.manual_seed(0)
    ch = build_policy("rgb", CFG.replace(components={"head": _user("head")}), trust_code=True)
    ch.train.eval()
    ch.deploy.eval()
    win = window_batch(CFG, 1, CFG.head.window, pad=0)
    with torch.no_grad():
        ref = ch.train(win.clone())[keys.POSE][0]
        td = None
        for t in range(CFG.head.window):
            frame = win[:, t].clone()
            if td is not None:
                frame["history"] = td["next", "history"]
            td = ch.deploy(frame)
            torch.testing.assert_close(td[keys.POSE][0], ref[t])


def test_contract_errors_are_clear():
    from di2_trl.policies import register_component

    class NoInDim(torch.nn.Module):
        def forward(self, x, mask=None):
            return x[..., :6], x[..., :1]

    register_component("head", "no_in_dim", lambda cfg: NoInDim())
    with pytest.raises(TypeError, match="in_dim"):
        build_policy("rgb", CFG.replace(components={"head": "no_in_dim"}))

    class OldStyleVQ(torch.nn.Module):  # the pre-contract signature: (*quantised, *indices) only
        def forward(self, *zs):
            return (*zs, *[torch.zeros(z.shape[:-1], dtype=torch.long) for z in zs])

    register_component("codebook", "old_vq", lambda cfg: OldStyleVQ())
    ch = build_policy("di2", CFG.replace(components={"codebook": "old_vq"}))
    with pytest.raises(TypeError, match=r"\(\*quantised, \*indices, loss_vq, stats\)"):
        ch.train(window_batch(CFG, 2, 4))
    with pytest.raises(TypeError, match="arguments"):
        build_policy("di2", CFG.replace(components={"dcm": {"target": "dcm", "hidden": 3}}))


# --- the training stages with swapped components --------------------------------------------------
@pytest.fixture(scope="module")
def data(tmp_path_factory) -> Path:
    return make_synthetic_dataset(tmp_path_factory.mktemp("ds") / "d", episodes_per_task=3, tasks=2, size=16)


@pytest.fixture(scope="module")
def pretrained(data, tmp_path_factory) -> Path:
    return run_stage(tiny_run(data, tmp_path_factory.mktemp("pre"), train={"steps": 2}))


def _state(path: Path) -> dict[str, torch.Tensor]:
    return load_file(str(path / "weights.safetensors"))


def _changed(a: dict, b: dict) -> set[str]:
    return {k.split(".", 1)[0] for k in a if k in b and not torch.equal(a[k], b[k])}


def _csv(run: Path, name: str, key: str) -> list[float]:
    rows = (run / "logs" / name / "scalars" / f"{key}.csv").read_text().split()
    return [float(r.split(",")[1]) for r in rows]


def test_vector_quantize_as_the_codebook_through_the_codebook_and_finetune_stages(data, pretrained, tmp_path):
    pytest.importorskip("vector_quantize_pytorch")
    over = [f"components={{codebook: {{target: '{VQ}', decay: 0.9}}}}"]
    cb = run_stage(tiny_run(data, tmp_path / "cb", stage="codebook", variant="di2", init_from=str(pretrained),
                            model_overrides=over, train={"steps": 3}))
    header = read_header(cb)
    assert header["config"]["components"]["codebook"] == {"target": VQ, "decay": 0.9}
    state = _state(cb)
    assert any(k.startswith("codebook.vq.") for k in state)
    vq_loss = _csv(tmp_path / "cb", "codebook-di2", "loss_vq")
    assert len(vq_loss) == 3 and all(v > 0 for v in vq_loss)
    assert _csv(tmp_path / "cb", "codebook-di2", "perplexity")[0] >= 1.0
    step2 = _state(tmp_path / "cb" / "checkpoints" / "step_0000002")
    assert not torch.equal(state["codebook.vq._codebook.embed"], step2["codebook.vq._codebook.embed"])  # it trains
    assert _changed(step2, state) == {"codebook"}
    # the finetune stage inherits the path from the checkpoint: importing it needs the opt-in
    ft_cfg = tiny_run(data, tmp_path / "ft", stage="finetune", variant="di2", init_from=str(cb), train={"steps": 2})
    with pytest.raises(UntrustedCodeError, match=f"components.codebook = '{VQ}'"):
        run_stage(ft_cfg)
    ft = run_stage(ft_cfg, trust_code=True)
    after = _state(ft)
    assert _changed(state, after) <= {"text", "visual", "fusion", "head"}
    assert torch.equal(after["codebook.vq._codebook.embed"], state["codebook.vq._codebook.embed"])  # frozen
    chains = load_checkpoint(ft, trust_code=True)
    chains.deploy.eval()
    with torch.no_grad():
        act = chains.deploy(frame_batch(chains.cfg, 1, size=16, depth=False))[keys.ACTION]
    assert act.shape == (1, 7) and torch.isfinite(act).all()


def test_a_user_dcm_through_the_align_and_finetune_stages(data, pretrained, tmp_path):
    over = [f"components={{dcm: {{target: '{USER}:TinyDCM', hidden: 8}}}}"]
    al = run_stage(tiny_run(data, tmp_path / "al", stage="align", variant="di2", init_from=str(pretrained),
                            model_overrides=over, train={"steps": 3}))
    state = _state(al)
    assert state["dcm.net.0.weight"].shape == (8, tiny_config().width)  # the mapping form's argument
    losses = _csv(tmp_path / "al", "align-di2", "loss_align")
    assert losses[-1] < losses[0]
    ft = run_stage(tiny_run(data, tmp_path / "ft", stage="finetune", variant="di2", init_from=str(al),
                            train={"steps": 2}), trust_code=True)
    assert torch.equal(_state(ft)["dcm.net.0.weight"], state["dcm.net.0.weight"])
    assert load_checkpoint(ft, trust_code=True).modules["dcm"].__class__.__name__ == "TinyDCM"


def test_a_user_vit_fills_the_cache_and_runs_pretrain_codebook_and_finetune(data, tmp_path):
    over = [f"components={{vit: '{USER}:TinyViT'}}"]
    pre = run_stage(tiny_run(data, tmp_path / "pre", model_overrides=over, train={"steps": 2}))
    state = _state(pre)
    assert "vit.embed.weight" in state and "vit.pos" not in state  # the user's ViT was saved, not the default
    cb = run_stage(tiny_run(data, tmp_path / "cb", stage="codebook", variant="di2", init_from=str(pre),
                            train={"steps": 2}), trust_code=True)
    ft = run_stage(tiny_run(data, tmp_path / "ft", stage="finetune", variant="di2", init_from=str(cb),
                            train={"steps": 2}), trust_code=True)
    after = _state(ft)
    assert torch.equal(after["vit.embed.weight"], state["vit.embed.weight"])
    # the image-fed policy with the user's ViT gives the outputs of the cache-fed training chain
    chains = load_checkpoint(ft, trust_code=True)
    assert type(chains.modules["vit"]).__name__ == "TinyViT"
    chains.deploy.eval()
    with torch.no_grad():
        assert torch.isfinite(chains.deploy(frame_batch(chains.cfg, 1, size=16, depth=False))[keys.ACTION]).all()
