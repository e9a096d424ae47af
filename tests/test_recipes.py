"""The training recipes on tiny configs: every stage and baseline, exact resume, config errors, DDP."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file

from di2_trl.checkpoint import load_checkpoint, read_header
from di2_trl.config import ConfigError, save_yaml
from di2_trl.data.storage import open_dataset
from di2_trl.data.synthetic import make_synthetic_dataset
from di2_trl.data.windows import split_episodes
from di2_trl.modules.config import tiny_config
from di2_trl.recipes import common
from di2_trl.recipes.common import RunConfig, load_run_config
from di2_trl.recipes.train_stage import run_stage

ROOT = Path(__file__).resolve().parents[1]


def tiny_run(data: Path, out: Path, **kw) -> RunConfig:
    model = tiny_config().replace(head={"use_proprio": True, "window": 4, "hidden": 32, "layers": 1},
                                  codebook={"num_codes": 16})
    base = {
        "stage": "pretrain", "variant": "rgb", "datasets": [str(data)], "init_from": "", "out_dir": str(out),
        "model": model.to_dict(), "window": {"window": 4, "stride": 2, "pad": 3, "val_fraction": 0.34},
        "train": {"steps": 4, "batch_size": 2, "ckpt_every": 2, "val_every": 2, "val_batches": 1, "log_every": 1,
                  "optim": {"warmup_steps": 0, "lr": 1e-3}},
    }
    for k, v in kw.items():
        base[k] = {**base[k], **v} if isinstance(v, dict) and isinstance(base.get(k), dict) else v
    return RunConfig.from_dict(base)


@pytest.fixture(scope="module")
def data(tmp_path_factory) -> Path:
    return make_synthetic_dataset(tmp_path_factory.mktemp("ds") / "d", episodes_per_task=3, tasks=2, size=16)


@pytest.fixture(scope="module")
def pretrained(data, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("pre")
    return run_stage(tiny_run(data, out))


def _state(path: Path) -> dict[str, torch.Tensor]:
    return load_file(str(path / "weights.safetensors"))


def _changed(a: dict, b: dict) -> set[str]:
    return {k.split(".", 1)[0] for k in a if k in b and not torch.equal(a[k], b[k])}


def test_the_training_seed_moves_the_data_order_of_a_pretrained_run(data, pretrained, tmp_path):
    """RGB-RF has no fresh module: only the windows it draws can make two seeds differ."""
    def rgb_rf(seed: int, name: str) -> dict[str, torch.Tensor]:
        return _state(run_stage(tiny_run(data, tmp_path / name, stage="baseline", variant="rgb",
                                         init_from=str(pretrained), train={"steps": 2, "seed": seed})))

    zero, one, again = rgb_rf(0, "s0"), rgb_rf(1, "s1"), rgb_rf(1, "s1b")
    assert _changed(zero, one) and not _changed(one, again)


def test_pretrain_writes_checkpoint_config_and_env(pretrained):
    header = read_header(pretrained)
    assert header["variant"] == "rgb" and header["from_cache"] is False  # saved with its ViT: runs on images
    extra = header["extra"]
    assert extra["stage"] == "pretrain" and "env" in extra and extra["tasks"] == ["synthetic/task0", "synthetic/task1"]
    assert (pretrained / common.RUN_YAML).is_file()
    # the held-out split is recorded for evaluation (which never reads the run's config to recompute it)
    ds = open_dataset(extra["datasets"][0])
    split = extra["split"]
    window = extra["run_config"]["window"]
    assert (split["val_fraction"], split["split_seed"]) == (window["val_fraction"], window["split_seed"])
    assert split["heldout_episodes"] == split_episodes(ds, split["val_fraction"], split["split_seed"])[1]
    assert split["heldout_episodes"] and len(split["dataset_sha256"]) == 64
    ckpts = sorted((pretrained.parent / "checkpoints").glob("step_*"))
    assert [c.name for c in ckpts] == ["step_0000002", "step_0000004"]
    assert all((c / common.RUN_YAML).is_file() and (c / "train_state.json").is_file() for c in ckpts)
    summary = (pretrained.parent / "summary.json").read_text()
    assert "val/loss" in summary
    chains = load_checkpoint(pretrained)  # the RGB deployment chain reads no depth
    assert not [k for k in chains.deploy.in_keys if "depth" in str(k)]


def test_di2_stages_train_exactly_their_modules(data, pretrained, tmp_path):
    init, before = str(pretrained), _state(pretrained)
    expect = {"warmup": {"proj_rgb", "proj_depth", "text", "visual", "fusion", "head"}, "align": {"dcm"},
              "codebook": {"codebook"}, "finetune": {"text", "visual", "fusion", "head"}}
    for stage, trained in expect.items():
        cfg = tiny_run(data, tmp_path / stage, stage=stage, variant="di2", init_from=init)
        path = run_stage(cfg)
        after = _state(path)
        header = read_header(path)
        assert set(header["extra"]["trained_modules"]) == trained
        changed = _changed(before, after)
        assert changed <= trained, f"{stage} changed frozen modules {changed - trained}"
        assert "vit" not in changed and torch.equal(before["vit.pos"], after["vit.pos"])
        init, before = str(path), after
    chains = load_checkpoint(init)  # the final DI² policy deploys on RGB alone
    assert chains.variant == "di2" and not [k for k in chains.deploy.in_keys if "depth" in str(k)]


@pytest.mark.parametrize("variant", ["rgb", "rgbd", "data_aug", "mm_prompt", "crd"])
def test_baselines_from_the_pretrained_policy(data, pretrained, tmp_path, variant):
    teacher = ""
    if variant == "crd":
        teacher = str(run_stage(tiny_run(data, tmp_path / "warm", stage="warmup", variant="di2",
                                         init_from=str(pretrained))))
    cfg = tiny_run(data, tmp_path / variant, stage="baseline", variant=variant, init_from=str(pretrained),
                   teacher_from=teacher, train={"steps": 2})
    path = run_stage(cfg)
    assert read_header(path)["variant"] == variant
    if variant == "crd":  # the teacher's depth branch is the warm-up's and stays frozen
        assert torch.equal(_state(path)["proj_depth.latents"], _state(Path(teacher))["proj_depth.latents"])


def test_resume_after_kill_continues_identically(data, pretrained, tmp_path, monkeypatch):
    def cfg(out):
        return tiny_run(data, out, stage="baseline", variant="data_aug", init_from=str(pretrained),
                        train={"steps": 8, "ckpt_every": 4, "val_every": 4})

    run_stage(cfg(tmp_path / "full"))

    class Killed(Exception):
        pass

    import di2_trl.recipes.train_stage as recipe

    log_scalars = recipe.log_scalars

    def killed(logger, metrics, step):
        log_scalars(logger, metrics, step)
        if step == 6:  # two steps past the checkpoint at step 4: lost work
            raise Killed

    monkeypatch.setattr(recipe, "log_scalars", killed)
    with pytest.raises(Killed):
        run_stage(cfg(tmp_path / "cut"))
    monkeypatch.undo()
    run_stage(cfg(tmp_path / "cut"), resume=True)

    def losses(out):
        rows = (out / "logs" / "baseline-data_aug" / "scalars" / "loss.csv").read_text().split()
        return [(int(r.split(",")[0]), float(r.split(",")[1])) for r in rows]

    full, cut = losses(tmp_path / "full"), losses(tmp_path / "cut")
    assert [s for s, _ in cut] == list(range(1, 9))
    assert [v for _, v in cut] == pytest.approx([v for _, v in full], rel=1e-5, abs=1e-6)
    assert torch.equal(_state(tmp_path / "full" / "model")["head.lstm.weight_hh_l0"],
                       _state(tmp_path / "cut" / "model")["head.lstm.weight_hh_l0"])


def test_resume_refuses_another_config(data, pretrained, tmp_path):
    cfg = tiny_run(data, tmp_path, stage="baseline", variant="rgb", init_from=str(pretrained), train={"steps": 2})
    run_stage(cfg)
    with pytest.raises(ConfigError, match="train.optim.lr"):
        run_stage(cfg.replace(train={**cfg.train.to_dict(), "optim": {"lr": 0.5}}), resume=True)


def test_config_errors_name_the_key_and_value(tmp_path):
    with pytest.raises(ConfigError, match="unknown key 'train.stepz'.*did you mean 'steps'"):
        load_run_config(None, ["train.stepz=3"], stage="warmup")
    with pytest.raises(ConfigError, match="'train.steps' must be an integer, got 'many'"):
        load_run_config(None, ["train.steps=many"], stage="align")
    with pytest.raises(ConfigError, match="stage 'align' is a DI² stage"):
        load_run_config(None, ["variant=rgb"], stage="align")
    with pytest.raises(ConfigError, match="'stage' = 'pretrian' is not one of"):
        load_run_config(common.default_config_path("align"), ["stage=pretrian"])
    bad = tmp_path / "bad.yaml"
    bad.write_text("stage: align\nvariant: di2\nwindow: {windw: 3}\n")
    with pytest.raises(ConfigError, match=f"{bad}: unknown key 'window.windw'"):
        load_run_config(bad)
    with pytest.raises(FileNotFoundError, match="datasets"):
        run_stage(tiny_run(tmp_path / "missing", tmp_path / "o"))


def test_window_must_match_the_policy_history(data, tmp_path):
    with pytest.raises(ConfigError, match="window.window = 6 .* model.head.window = 4"):
        run_stage(tiny_run(data, tmp_path, window={"window": 6}))
    with pytest.raises(ConfigError, match="window.pad = 4 must be < window.window = 4"):
        run_stage(tiny_run(data, tmp_path, window={"pad": 4}))


def test_cli_train_reports_errors_and_runs(data, pretrained, tmp_path, capsys):
    from di2_trl.cli import main

    assert main(["train", "align", "train.steps=x"]) == 2
    assert "'train.steps' must be an integer" in capsys.readouterr().err
    for stage in ("pretrain", "encoder", "pipeline"):  # --help after the stage: its config's keys, nothing run
        assert main(["train", stage, "--help", f"out_dir={tmp_path / 'h'}"]) == 0
        out = capsys.readouterr().out
        assert out.startswith(f"usage: di2 train {stage} ") and f"\nout_dir: {tmp_path / 'h'}\n" in out, out[:300]
    assert not (tmp_path / "h").exists()
    cfg = tiny_run(data, tmp_path / "o", stage="baseline", variant="rgb", init_from=str(pretrained))
    save_yaml(cfg, tmp_path / "c.yaml")
    assert main(["train", "rgb", "--config", str(tmp_path / "c.yaml"), f"out_dir={tmp_path / 'o'}",
                 "train.steps=1"]) == 0
    assert (tmp_path / "o" / "model" / "checkpoint.json").is_file()


@pytest.mark.slow  # torchrun ranks
def test_ddp_two_processes_on_a_recipe(data, pretrained, tmp_path):
    from tests.test_ddp import torchrun

    cfg = tiny_run(data, tmp_path / "out", stage="pretrain", train={"steps": 2, "ckpt_every": 2})
    save_yaml(cfg, tmp_path / "c.yaml")
    torchrun(2, "-m", "di2_trl.recipes.pretrain", "--config", str(tmp_path / "c.yaml"), timeout=300)
    header = read_header(tmp_path / "out" / "model")
    assert header["extra"]["steps"] == 2
    # trained inside DistributedDataParallel, saved with the keys of a one-process run (no "module.")
    assert set(_state(tmp_path / "out" / "model")) == set(_state(pretrained))
    state = __import__("json").loads((tmp_path / "out" / "checkpoints" / "step_0000002" / "train_state.json")
                                     .read_text())
    assert state["extra"]["world_size"] == 2 and len(state["extra"]["sampler"]) == 2


def test_shipped_policy_and_packaged_configs():
    from di2_trl.recipes.pipeline import PipelineConfig

    path = common.resolve_checkpoint("shipped")
    header = read_header(path)
    assert header["variant"] == "rgb" and header["extra"]["env"]["height"] == header["extra"]["image_size"]
    assert (path / "MODEL_CARD.md").is_file() and (path / "weights.safetensors").stat().st_size < 20 * 2**20
    chains = load_checkpoint(path)
    assert not [k for k in chains.deploy.in_keys if "depth" in str(k)]
    for stage in ("pretrain", "warmup", "align", "codebook", "finetune", "baseline"):
        cfg = load_run_config(None, stage=stage)
        assert cfg.stage == stage
    # the DI² stages start from the shipped policy and build the di2 chains from its config
    warm = load_run_config(None, stage="warmup")
    assert warm.init_from == "shipped" and common.effective_model_config(warm).vit.width == chains.cfg.vit.width
    from di2_trl.config import load_yaml

    assert load_yaml(PipelineConfig, common.CONFIG_DIR / "pipeline.yaml").variant == "di2"


def test_pretrain_can_train_the_vit_on_images_and_later_stages_cache_it(data, tmp_path):
    cfg = tiny_run(data, tmp_path / "pre", use_cache=False, train={"steps": 2},
                   model={"vit": {**tiny_config().vit.to_dict(), "freeze": False}})
    pre = run_stage(cfg)
    before = load_file(str(Path(pre) / "weights.safetensors"))
    assert "vit" in read_header(pre)["extra"]["trained_modules"]
    from di2_trl.modules.vit import make_vit

    assert not torch.equal(before["vit.pos"], make_vit(cfg.model.vit).pos.detach())  # the ViT was trained
    warm = run_stage(tiny_run(data, tmp_path / "warm", stage="warmup", variant="di2", init_from=str(pre)))
    after = _state(warm)
    assert torch.equal(before["vit.pos"], after["vit.pos"])  # the pre-trained ViT, frozen, fed the cache
    assert read_header(warm)["config"]["vit"]["freeze"] is True
    # a warm-up checkpoint is a di2 checkpoint: the DCM and codebook are in it, untouched, and align loads it all
    assert read_header(warm)["variant"] == "di2" and {"dcm", "codebook"} <= {k.split(".")[0] for k in after}
    assert "dcm" not in read_header(warm)["extra"]["trained_modules"]
    al = run_stage(tiny_run(data, tmp_path / "al", stage="align", variant="di2", init_from=str(warm),
                            train={"steps": 1}))
    loaded = read_header(al)["extra"]["init_modules"]
    assert {"vit", "dcm", "codebook", "proj_depth"} <= set(loaded)
    assert all(torch.equal(after[k], _state(al)[k]) for k in after if k.startswith("codebook."))


def test_init_from_a_corrupted_checkpoint_is_refused(data, pretrained, tmp_path):
    import shutil

    from di2_trl.checkpoint import WEIGHTS, CheckpointError
    from tests.helpers.untrusted import flip_byte

    bad = tmp_path / "bad"
    shutil.copytree(pretrained, bad)
    flip_byte(bad / WEIGHTS)  # a valid safetensors file with one changed weight
    out = tmp_path / "o"
    with pytest.raises(CheckpointError, match=f"{bad / WEIGHTS}: checksum does not match"):
        run_stage(tiny_run(data, out, stage="baseline", variant="rgb", init_from=str(bad), train={"steps": 1}))
    assert not (out / "model").exists()
    with pytest.raises(ValueError, match=f"init_from = '{bad / WEIGHTS}': .* is a file; .* pass its directory"):
        run_stage(tiny_run(data, out, stage="baseline", variant="rgb", init_from=str(bad / WEIGHTS)))
    # the teacher's weights are read the same way
    with pytest.raises(CheckpointError, match="checksum does not match"):
        run_stage(tiny_run(data, out, stage="baseline", variant="cmkd", init_from=str(pretrained),
                           teacher_from=str(bad), train={"steps": 1}))


def test_resume_refuses_a_corrupted_step_checkpoint(data, pretrained, tmp_path):
    from di2_trl.checkpoint import WEIGHTS, CheckpointError
    from di2_trl.train.state import STATE_TENSORS
    from tests.helpers.untrusted import flip_byte

    cfg = tiny_run(data, tmp_path, stage="baseline", variant="rgb", init_from=str(pretrained),
                   train={"steps": 2, "ckpt_every": 2})
    run_stage(cfg)
    step = tmp_path / "checkpoints" / "step_0000002"
    longer = cfg.replace(train={**cfg.train.to_dict(), "steps": 3})
    for name in (STATE_TENSORS, WEIGHTS):
        good = (step / name).read_bytes()
        flip_byte(step / name)
        with pytest.raises(CheckpointError, match=f"{step / name}: checksum does not match"):
            run_stage(longer, resume=True)
        (step / name).write_bytes(b"not safetensors")
        with pytest.raises(CheckpointError, match=f"{step / name}"):
            run_stage(longer, resume=True)
        (step / name).write_bytes(good)
    run_stage(longer, resume=True)  # intact again: resumes
    assert read_header(tmp_path / "model")["extra"]["steps"] == 3


def test_import_paths_inherited_from_init_from_need_trust_code(data, pretrained, tmp_path, monkeypatch):
    from di2_trl import policies
    from di2_trl.policies import UntrustedCodeError
    from tests.helpers.untrusted import MODULE, marker_module, with_components

    marker = marker_module(tmp_path / "code", monkeypatch)
    bad = with_components(pretrained, tmp_path / "bad", {"head": "builtins:print"})

    def run(init, out, trust_code=False, **kw):
        return run_stage(tiny_run(data, tmp_path / out, stage="baseline", variant="rgb", init_from=str(init),
                                  train={"steps": 1}, **kw), trust_code=trust_code)

    with monkeypatch.context() as m:
        m.setattr(policies, "_import", lambda p: pytest.fail(f"imported {p}"))
        with pytest.raises(UntrustedCodeError, match=f"(?s)init_from = '{bad}'.*components.head = 'builtins:print'"):
            run(bad, "a")
        # the user's own override replaces the inherited path: nothing to trust
        run(bad, "b", model_overrides=["components={head: lstm}"])
    with pytest.raises(TypeError, match="builtins:print' built a NoneType"):  # trusted: imported
        run(bad, "c", trust_code=True)
    # an import path in the user's own run config needs no opt-in
    run(pretrained, "d", model_overrides=[f"components={{head: '{MODULE}:head'}}"])
    assert marker.exists()
    # ... but once it is in a checkpoint, a later stage starting from it does
    with pytest.raises(UntrustedCodeError, match=f"components.head = '{MODULE}:head'"):
        run(tmp_path / "d", "e")
    run(tmp_path / "d", "f", trust_code=True)


def test_cli_train_trust_code_flag(data, pretrained, tmp_path, capsys):
    from di2_trl.cli import main
    from tests.helpers.untrusted import with_components

    bad = with_components(pretrained, tmp_path / "bad", {"head": "builtins:print"})
    cfg = tiny_run(data, tmp_path / "o", stage="baseline", variant="rgb", init_from=str(bad))
    save_yaml(cfg, tmp_path / "c.yaml")
    assert main(["train", "rgb", "--config", str(tmp_path / "c.yaml"), f"out_dir={tmp_path / 'o'}",
                 "train.steps=1"]) == 2
    err = capsys.readouterr().err
    assert "components.head = 'builtins:print'" in err and "--trust-code" in err
    with pytest.raises(TypeError, match="built a NoneType"):  # --trust-code reaches the import
        main(["train", "rgb", "--config", str(tmp_path / "c.yaml"), f"out_dir={tmp_path / 'o'}", "train.steps=1",
              "--trust-code"])


def _cut_at(run: Path, out: Path, step: int) -> Path:
    """A copy of run dir ``run`` as a run killed after its checkpoint at ``step`` would have left it."""
    import json
    import shutil

    shutil.copytree(run, out, ignore=shutil.ignore_patterns("*.lock", "lock"))
    shutil.rmtree(out / "model")
    for ck in (out / "checkpoints").glob("step_*"):
        if int(ck.name.split("_")[1]) > step:
            shutil.rmtree(ck)
    (out / "checkpoints" / "latest.json").write_text(json.dumps({"path": f"step_{step:07d}", "step": step}))
    return out


def test_crd_resumes_exactly_with_its_projections_in_the_train_state(data, pretrained, tmp_path):
    import json

    from di2_trl.checkpoint import write_tensor_file
    from di2_trl.io import atomic_write_json
    from di2_trl.train.state import STATE_FORMAT, STATE_JSON, STATE_TENSORS

    warm = run_stage(tiny_run(data, tmp_path / "warm", stage="warmup", variant="di2", init_from=str(pretrained),
                              train={"steps": 2}))

    def cfg(out):
        return tiny_run(data, out, stage="baseline", variant="crd", init_from=str(pretrained), teacher_from=str(warm),
                        train={"steps": 6, "ckpt_every": 3, "val_every": 3})

    full = tmp_path / "full"
    run_stage(cfg(full))
    step = full / "checkpoints" / "step_0000003"
    assert not (step / "loss_state.safetensors").exists()  # no side file: the loss's own state is in the train state
    proj = {k: v for k, v in load_file(str(step / STATE_TENSORS)).items() if k.startswith("loss/")}
    # the embedding heads and CRD's memory bank (its slots, normalisation constants and layout)
    assert sorted(proj) == ["loss/bank_episode", "loss/bank_length", "loss/bank_start", "loss/memory_student",
                            "loss/memory_teacher", "loss/student_proj.bias", "loss/student_proj.weight",
                            "loss/teacher_proj.bias", "loss/teacher_proj.weight", "loss/z_student", "loss/z_teacher"]
    assert float(proj["loss/z_student"]) > 0  # fixed at the first training batch
    assert not any(k.startswith("student_proj") for k in _state(full / "model"))  # the checkpoint: policy only

    def losses(out):
        rows = (out / "logs" / "baseline-crd" / "scalars" / "loss_crd.csv").read_text().split()
        return [float(r.split(",")[1]) for r in rows]

    cut = _cut_at(full, tmp_path / "cut", 3)
    save_yaml(cfg(cut), cut / common.RUN_YAML)
    run_stage(cfg(cut), resume=True)
    assert losses(cut) == pytest.approx(losses(full), rel=1e-6, abs=1e-7) and len(losses(cut)) == 6
    # a train state without the loss's own tensors (as a step checkpoint of an older version): a clear error
    old = _cut_at(full, tmp_path / "old", 3)
    save_yaml(cfg(old), old / common.RUN_YAML)
    ck = old / "checkpoints" / "step_0000003"
    tensors = {k: v for k, v in load_file(str(ck / STATE_TENSORS)).items() if not k.startswith("loss/")}
    meta = json.loads((ck / STATE_JSON).read_text())
    meta["tensors"] = {"file": STATE_TENSORS, **write_tensor_file(ck / STATE_TENSORS, tensors,
                                                                  metadata={"step": 3, "format": STATE_FORMAT})}
    atomic_write_json(ck / STATE_JSON, meta)
    with pytest.raises(common.CheckpointError, match="no state for the loss's own parameters"):
        run_stage(cfg(old), resume=True)


def test_pipeline_stages_train_as_their_own_configs_say():
    """One source per hyperparameter: a pipeline stage is its stage YAML's ``train`` plus the overrides."""
    from di2_trl.config import load_yaml
    from di2_trl.recipes.pipeline import PipelineConfig, stage_train

    p = load_yaml(PipelineConfig, common.CONFIG_DIR / "pipeline.yaml")
    for stage in ("warmup", "align", "finetune"):
        assert p.train_of(stage) == load_run_config(None, stage=stage).train
    want = load_run_config(None, stage="codebook").train
    assert p.train_of("codebook") == want.replace(steps=500)  # the pipeline's one override
    assert p.train_of("baseline").steps == p.train_of("warmup").steps + p.train_of("finetune").steps
    nested = stage_train("warmup", {"optim": {"lr": 3e-4}})
    assert nested.optim.lr == 3e-4 and nested.optim.weight_decay == want.optim.weight_decay
    with pytest.raises(ConfigError, match="unknown key 'optim.lrr'"):
        PipelineConfig(warmup={"optim": {"lrr": 1.0}})
