"""Every key of every stage's run config is applied or refused, never dropped (issue #33, item 3).

The walk: for each packaged ``recipes/configs/<stage>.yaml`` (on a tiny dataset and tiny checkpoints), every leaf of
``RunConfig.to_dict()`` is set to a non-default valid value; the stage is then built — model and weights, data, loss,
optimiser and schedule, run state, logger, no training — and what it built is compared with the unchanged run's. A
key passes when something built changed, or the stage refuses it with a clear error (``ConfigError`` /
``ValueError``; any other exception fails the test). The keys only the loop reads are walked by short runs
(:func:`test_the_loop_keys_change_the_run`). ``model.*`` with ``init_from`` (the class of the issue): applied over
the checkpoint's config and recorded, or refused naming the key.
"""

from __future__ import annotations

import copy
import hashlib
import typing
from pathlib import Path
from typing import Any, Literal, get_args, get_origin

import pytest
import torch
import yaml
from safetensors.torch import load_file

import di2_trl.recipes.train_stage as recipe
from di2_trl.checkpoint import read_header, save_checkpoint
from di2_trl.config import ConfigError
from di2_trl.data.synthetic import make_synthetic_dataset
from di2_trl.modules.config import ModelConfig
from di2_trl.policies import build_policy, decayed_parameters
from di2_trl.recipes.common import (
    DistInfo,
    RunConfig,
    default_config_path,
    load_run_config,
    stage_logger,
    stage_model,
    stage_run_state,
    val_batches,
)
from di2_trl.recipes.train_stage import run_stage, stage_average, stage_parts
from di2_trl.stages import get_stage, stage_names
from di2_trl.tensors import tensors_sha256, write_tensor_file
from di2_trl.train.loop import make_optimizer, make_scheduler, scalars
from tests.test_recipes import tiny_run

STAGES = [s for s in stage_names()]
# keys a stage reads only inside its loop (recipes/train_stage.py's train_loop): walked by short runs below
LOOP_KEYS = {"train.ckpt_every", "train.val_every", "train.log_every", "train.deterministic", "train.seed",
             "train.optim.grad_clip"}
# the distillation baselines' loss terms: one loss section serves a pipeline's every stage and baseline (recipes/
# pipeline.py), so the other variants leave them be; they are walked on the variants that read them
VARIANT_LOSS_KEYS = {"cmkd": ("loss.kd_",), "crd": ("loss.crd_",)}
WINDOW = 12  # every packaged YAML's window.window
# the action loss's settings, which the align and codebook stages' losses (MSE of the DCM's tokens, VQ) do not read:
# the same shared loss section; walked on every other stage
ACTION_LOSS_KEYS = ("loss.pose_loss", "loss.gripper_weight")


# ------------------------------------------------------------------------------------------ fixtures
@pytest.fixture(scope="module")
def world(tmp_path_factory) -> dict[str, Path]:
    """A tiny dataset (and a second one), an RGB and a DI² checkpoint of the tiny model (built, not trained),
    another of each with other weights, and a ViT weights file."""
    root = tmp_path_factory.mktemp("keys")
    data = make_synthetic_dataset(root / "d", episodes_per_task=3, tasks=2, size=16)
    other = make_synthetic_dataset(root / "d2", episodes_per_task=3, tasks=2, size=16, lengths=(25, 14, 30))
    model = tiny_run(data, root / "o").model
    model = model.replace(head={**model.head.to_dict(), "window": WINDOW})  # the packaged YAMLs' window
    out = {"data": data, "other_data": other, "root": root}
    for variant in ("rgb", "di2"):
        for seed in (0, 1):
            torch.manual_seed(seed)
            out[f"{variant}{seed}"] = save_checkpoint(root / f"{variant}{seed}", build_policy(variant, model))
    vit = build_policy("rgb", model).modules["vit"]
    torch.manual_seed(7)
    for p in vit.parameters():
        torch.nn.init.normal_(p, std=0.02)
    write_tensor_file(root / "vit.safetensors", vit.state_dict())
    out["vit"] = root / "vit.safetensors"
    return out


def packaged(stage: str, world: dict[str, Path], out: Path) -> dict[str, Any]:
    """``recipes/configs/<stage>.yaml`` as a dict, on the tiny world: its datasets, its init_from (and a teacher
    where the variant distils) and, for pre-training, the tiny model at the YAML's window."""
    cfg = load_run_config(default_config_path(stage), [], stage=stage).to_dict()
    cfg["datasets"], cfg["out_dir"] = [str(world["data"])], str(out)
    assert cfg["window"]["window"] == WINDOW
    if stage == "pretrain":
        cfg["model"] = read_header(world["rgb0"])["config"]
    else:
        cfg["init_from"] = str(world["rgb0" if stage in ("warmup", "baseline") else "di20"])
    cfg["train"]["batch_size"] = 2  # fast to build (a value of the walk like any other)
    return cfg


# ------------------------------------------------------------------------------------------ the walk
def leaves(d: dict[str, Any], prefix: str = "") -> dict[str, Any]:
    out: dict[str, Any] = {}
    for k, v in d.items():
        if isinstance(v, dict) and v and not prefix.endswith("components.") and f"{prefix}{k}" not in (
                "window.random_shift", "model.components"):
            out.update(leaves(v, f"{prefix}{k}."))
        else:
            out[f"{prefix}{k}"] = v
    return out


def field_type(key: str) -> Any:
    tp: Any = RunConfig
    for part in key.split("."):
        tp = typing.get_type_hints(tp)[part]
    return tp


def _set(d: dict[str, Any], key: str, value: Any) -> dict[str, Any]:
    d = copy.deepcopy(d)
    node = d
    *parents, last = key.split(".")
    for p in parents:
        node = node[p]
    node[last] = value
    return d


def candidates(key: str, value: Any, world: dict[str, Path], stage: str) -> list[dict[str, Any]]:
    """Changes (``{key: value}``, several keys where one needs another) that set ``key`` to something else."""
    special: dict[str, list[Any]] = {
        "stage": [{"pretrain": "baseline", "baseline": "pretrain", "finetune": "warmup"}.get(stage, "finetune")],
        "variant": ["rgbd", "di2_mlp", "data_aug", "rgb"],
        "datasets": [[str(world["other_data"])]],
        "init_from": [str(world["rgb1"] if stage in ("pretrain", "warmup", "baseline") else world["di21"])],
        "teacher_from": [str(world["di21"])],
        "out_dir": [str(world["root"] / "elsewhere")],
        "model_overrides": [["head.dropout=0.25"]],
        "model.cameras": [["front"], ["wrist"]],
        "model.vit.weights": [str(world["vit"])],
        "model.components": [{"head": "chunk"}],
        "model.dcm.kind": ["mlp"],
        "model.dcm.tokens": [2],
        "model.text.minilm_device": ["meta"],
        "window.random_shift": [{"front": 2}],
        "train.device": ["cuda" if not torch.cuda.is_available() else "cpu"],
        "train.val_batches": [1],
    }
    if key in ("model.head.pose_low", "model.head.pose_high"):
        return [{"model.head.pose_low": [-1.0] * 6, "model.head.pose_high": [1.0] * 6, "model.head.normalize": True}]
    if key == "train.optim.warmup_steps":  # a warm-up of one step is one step at lr: the same as none
        return [{key: value + 5}]
    if key in special:
        return [{key: v} for v in special[key] if v != value]
    tp = field_type(key)
    if get_origin(tp) is Literal:
        return [{key: c} for c in get_args(tp) if c != value]
    if isinstance(value, bool):
        return [{key: not value}]
    if isinstance(value, int):
        return [{key: v} for v in (value + 1, value * 2, value - 1, max(1, value // 2)) if v != value]
    if isinstance(value, float):
        return [{key: v} for v in ((value * 0.5, value * 2, value + 0.1) if value else (0.5, 0.1, 1.0)) if v != value]
    if isinstance(value, list) and value and all(isinstance(v, float) for v in value):
        return [{key: [value[0] * 0.9, *value[1:]]}]
    return []


def _digest(td: Any) -> str:
    h = hashlib.sha256()
    for key in sorted(td.keys(True, True), key=str):
        v = td.get(key)
        h.update(str(key).encode())
        h.update(v.detach().float().numpy().tobytes() if isinstance(v, torch.Tensor) else repr(v.tolist() if
                 hasattr(v, "tolist") else v).encode())
    return h.hexdigest()


_SCHEDULES: dict[str, list[float]] = {}


def _schedule(train: Any) -> list[float]:
    """The learning rate of every step of ``train``'s schedule."""
    key = repr(train.to_dict())
    if key not in _SCHEDULES:
        dummy = make_optimizer([torch.nn.Parameter(torch.zeros(1))], train)
        schedule, lrs = make_scheduler(dummy, train), []
        for _ in range(train.steps):
            lrs.append(schedule.get_last_lr()[0])
            dummy.step()
            schedule.step()
        _SCHEDULES[key] = lrs
    return _SCHEDULES[key]


def built(cfg: RunConfig) -> dict[str, Any]:
    """What a stage builds from ``cfg`` before its first step, as comparable values."""
    import di2_trl.data.cache as cache

    threads, build, asked = torch.get_num_threads(), cache.build_feature_cache, []

    def spy(*args, **kwargs):  # the cache's batch size changes its speed only: seen where it is passed
        asked.append(kwargs.get("batch_size"))
        return build(*args, **kwargs)

    cache.build_feature_cache = spy
    try:
        dist = DistInfo()
        parts = stage_parts(cfg, dist)
        chains, data, loss = parts.model.chains, parts.data, parts.loss
        optimizer = make_optimizer(parts.params, cfg.train, decay=decayed_parameters(chains))
        lrs = _schedule(cfg.train)
        average = stage_average(chains, cfg.stage, cfg.train.ema_decay)
        run = stage_run_state(cfg, parts.model, data, loss, optimizer, make_scheduler(optimizer, cfg.train), dist,
                              False, average=average)
        batch = data.train.sample()
        torch.manual_seed(0)
        loss.train()
        out = loss(batch)
        return {
            "model config": chains.cfg.to_dict(),
            "weights": tensors_sha256(chains.modules.state_dict()),
            "trained": sorted(n for n, p in chains.modules.named_parameters() if p.requires_grad),
            "init": parts.model.init_modules,
            "split": repr(data.split),
            "batch": _digest(batch),
            "val": [_digest(b) for b in val_batches(data, cfg.train.val_batches)],
            "loss": {k: round(v, 7) for k, v in scalars(out).items()},
            "loss state": tensors_sha256(loss.own_state_dict()),  # after the forward: CRD's memory bank
            "loss on": (str(loss.device), loss.bf16),
            "optimiser": [type(optimizer).__name__, [{k: v for k, v in g.items() if k != "params"} | {
                "n": len(g["params"])} for g in optimizer.param_groups]],
            "schedule": lrs,
            "run state": (str(run.out_dir), run.keep, average.decay if average else None),
            "logger": type(stage_logger(cfg, dist)).__name__,
            "threads": torch.get_num_threads(),
            "prefetch": data.train._prefetch_cap,
            "cache build": asked,
        }
    finally:
        torch.set_num_threads(threads)
        cache.build_feature_cache = build


REFUSALS = (ConfigError, ValueError, FileNotFoundError)  # clear errors (CheckpointError is a ValueError)


def walk(stage: str, world: dict[str, Path], out: Path, variant: str | None = None,
         only: tuple[str, ...] = ()) -> dict[str, tuple[str, str]]:
    """``{key: (outcome, detail)}`` for every leaf of the stage's packaged config (``variant``: another than its
    own; ``only``: the keys starting so): ``applied`` (what changed), ``refused`` (the error), ``dropped`` or
    ``crashed`` (an unclear error)."""
    base_dict = packaged(stage, world, out)
    if variant is not None:
        base_dict["variant"] = variant
        base_dict["teacher_from"] = str(world["di21"]) if variant in ("cmkd", "crd") else ""
    base = built(RunConfig.from_dict(base_dict))
    result: dict[str, tuple[str, str]] = {}
    variant = base_dict["variant"]
    # with init_from, a model.* value equal to the checkpoint's changes nothing, rightly: take another
    inherited = leaves({"model": read_header(Path(base_dict["init_from"]))["config"]}) if base_dict["init_from"] else {}
    for key, value in leaves(base_dict).items():
        if key in LOOP_KEYS or (only and not key.startswith(only)):
            continue
        if any(key.startswith(p) for v, prefixes in VARIANT_LOSS_KEYS.items() if v != variant for p in prefixes):
            continue
        if key in ACTION_LOSS_KEYS and get_stage(stage).loss in ("align", "codebook"):
            continue
        change = None
        for cand in candidates(key, value, world, stage):
            if key in inherited and cand.get(key) == inherited[key]:
                continue
            d = base_dict
            for k, v in cand.items():
                d = _set(d, k, v)
            try:
                cfg = RunConfig.from_dict(d)
            except ConfigError as err:
                refused_at_config = str(err)
                continue
            change = cfg
            break
        if change is None and key in inherited:
            result[key] = ("inherited", f"its only other value is init_from's, {inherited[key]!r}")
            continue
        if change is None:
            result[key] = ("refused", f"no valid other value: {locals().get('refused_at_config', 'none')}")
            continue
        try:
            now = built(change)
        except REFUSALS as err:
            result[key] = ("refused", f"{type(err).__name__}: {err}")
            continue
        except Exception as err:  # noqa: BLE001 - not a clear refusal: reported as one
            result[key] = ("crashed", f"{type(err).__name__}: {err}")
            continue
        moved = [part for part in base if base[part] != now[part]]
        result[key] = ("applied", ", ".join(moved)) if moved else ("dropped", "nothing built changed")
    return result


def _check(result: dict[str, tuple[str, str]]) -> None:
    bad = {k: f"{o}: {d}" for k, (o, d) in result.items() if o in ("dropped", "crashed")}
    assert bad == {}, "\n".join(f"{k}: {d}" for k, d in bad.items())


@pytest.mark.slow
@pytest.mark.parametrize("stage", STAGES)
def test_every_key_of_the_stage_config_is_applied_or_refused(stage, world, tmp_path, monkeypatch):
    # $OMP_NUM_THREADS caps train.num_threads (resources.torch_threads): with it set, changing the key builds nothing
    # different and the walk would call it dropped
    monkeypatch.delenv("OMP_NUM_THREADS", raising=False)
    result = walk(stage, world, tmp_path / "run")
    variant_keys = {k for k in leaves(RunConfig().to_dict()) if k.startswith(("loss.kd_", "loss.crd_"))}
    if get_stage(stage).loss in ("align", "codebook"):
        variant_keys |= set(ACTION_LOSS_KEYS)
    assert set(result) | LOOP_KEYS | variant_keys == set(leaves(RunConfig().to_dict()))
    _check(result)


@pytest.mark.slow
@pytest.mark.parametrize("variant", sorted(VARIANT_LOSS_KEYS))
def test_the_distillation_loss_keys_are_applied_where_read(variant, world, tmp_path):
    result = walk("baseline", world, tmp_path / "run", variant=variant, only=VARIANT_LOSS_KEYS[variant])
    assert result and {k: r for k, r in result.items() if r[0] != "applied"} == {}


# ------------------------------------------------------------------------------------------ the loop's keys
def _ran(out: Path) -> dict[str, Any]:
    """What a short run left: its step checkpoints, logged steps, held-out rows and final weights."""
    logs = out / "logs" / "pretrain-rgb" / "scalars"

    def rows(name: str) -> list[str]:
        return (logs / f"{name}.csv").read_text().split() if (logs / f"{name}.csv").is_file() else []

    return {"checkpoints": sorted(p.name for p in (out / "checkpoints").glob("step_*")), "loss rows": rows("loss"),
            "val rows": [r.split(",")[0] for r in rows("val/loss")],
            "weights": tensors_sha256(load_file(str(out / "model" / "weights.safetensors"))),
            "deterministic": _SEEN.get("deterministic")}


_SEEN: dict[str, Any] = {}


@pytest.mark.slow
def test_the_loop_keys_change_the_run(world, tmp_path, monkeypatch):
    """The keys only ``train_loop`` reads, each changed on a 4-step pre-training run of the tiny model."""
    log_scalars = recipe.log_scalars

    def seen(logger, metrics, step):
        _SEEN["deterministic"] = torch.are_deterministic_algorithms_enabled()
        log_scalars(logger, metrics, step)

    monkeypatch.setattr(recipe, "log_scalars", seen)
    changes = {"train.ckpt_every": 1, "train.val_every": 1, "train.log_every": 3, "train.deterministic": False,
               "train.seed": 1, "train.optim.grad_clip": 1e-3}
    assert set(changes) == LOOP_KEYS

    def run(name: str, **train: Any) -> dict[str, Any]:
        _SEEN.clear()
        cfg = tiny_run(world["data"], tmp_path / name, train={"steps": 4, "ckpt_every": 4, "val_every": 4,
                                                               "keep_checkpoints": 8, **train})
        return _ran(Path(run_stage(cfg)).parent)

    base = run("base")
    for key, value in changes.items():
        now = run(key, **_set({}, key.removeprefix("train."), value) if "." not in key.removeprefix("train.")
                  else {"optim": {**tiny_run(world["data"], tmp_path).train.optim.to_dict(), "grad_clip": value}})
        assert [part for part in base if base[part] != now[part]], f"{key} = {value!r} changed nothing"


# ------------------------------------------------------------------------------------------ model.* with init_from
def _baseline(world: dict[str, Path], out: Path, **model: Any) -> RunConfig:
    cfg = tiny_run(world["data"], out, stage="baseline", variant="rgb", init_from=str(world["rgb0"]),
                   window={"window": WINDOW}, train={"steps": 1, "ckpt_every": 1, "val_every": 1})
    merged = ModelConfig().to_dict()  # as a packaged YAML leaves it: the defaults
    for key, value in model.items():
        merged = _set(merged, key, value)
    return cfg.replace(model=merged)


def test_a_model_key_the_weights_can_take_is_applied_and_recorded(world, tmp_path):
    final = Path(run_stage(_baseline(world, tmp_path, **{"head.dropout": 0.3})))
    header = read_header(final)
    assert header["config"]["head"]["dropout"] == 0.3  # the checkpoint's config: the inherited one, merged
    assert header["extra"]["model_applied"] == {"head.dropout": 0.3}
    assert header["extra"]["init_modules"] == ["fusion", "head", "proj_rgb", "text", "visual", "vit"]
    run_yaml = RunConfig.from_dict(yaml.safe_load((final / "run.yaml").read_text()))
    assert run_yaml.model.head.dropout == 0.3


def test_a_swapped_component_is_applied_with_its_own_weights(world, tmp_path):
    """The issue's case: ``model.components={vit: {target: hf, path: DIR}}`` with init_from trains the HF ViT
    and the checkpoint records it."""
    transformers = pytest.importorskip("transformers")
    torch.manual_seed(0)
    hf = transformers.CLIPVisionModel(transformers.CLIPVisionConfig(
        hidden_size=32, image_size=32, patch_size=8, num_hidden_layers=1, num_attention_heads=2,
        intermediate_size=64))
    hf.save_pretrained(str(tmp_path / "hf"))
    swap = {"vit": {"target": "hf", "path": str(tmp_path / "hf")}}
    cfg = _baseline(world, tmp_path / "run", components=swap)
    model = stage_model(cfg)
    assert "vit" not in model.init_modules and "proj_rgb" in model.init_modules
    own = model.chains.modules["vit"].state_dict()
    ckpt = load_file(str(world["rgb0"] / "weights.safetensors"))
    mine = {k.removeprefix("vit."): v for k, v in ckpt.items() if k.startswith("vit.")}
    assert own.keys() != mine.keys()  # the HF backbone, not the checkpoint's ViT
    hf_state = hf.state_dict()
    assert any(torch.equal(v, hf_state[k.split(".", 1)[1]]) for k, v in own.items() if k.split(".", 1)[1] in hf_state)
    final = Path(run_stage(cfg))
    assert read_header(final)["config"]["components"] == swap


def test_a_new_head_is_applied_fresh(world, tmp_path):
    model = stage_model(_baseline(world, tmp_path, components={"head": "chunk"}))
    assert "head" not in model.init_modules and model.applied == {"components.head": "chunk"}
    assert getattr(model.chains.modules["head"], "chunk", 1) > 1


@pytest.mark.parametrize(("key", "value", "reason"), [
    ("width", 16, "shape mismatch"),
    ("fusion.layers", 3, "missing: fusion"),
    ("perceiver.latents", 8, "shape mismatch proj_rgb"),
])
def test_a_model_key_the_weights_cannot_take_is_refused_naming_it(world, tmp_path, key, value, reason):
    cfg = _baseline(world, tmp_path, **{key: value, "head.dropout": 0.3})
    with pytest.raises(ConfigError) as err:
        stage_model(cfg)
    message = str(err.value)
    assert f"model.{key} = {value!r}" in message and reason in message
    assert "model.head.dropout" not in message  # the key the weights can take is not blamed


@pytest.mark.parametrize(("key", "value", "match"), [
    ("fusion.gate_init", 0.5, "model.fusion.gate_init.*comes from init_from"),
    ("vit.init_seed", 3, "model.vit.init_seed.*comes from init_from"),
    ("vit.freeze", False, "model.vit.freeze = false: only pre-training"),
])
def test_a_model_key_that_would_change_nothing_is_refused(world, tmp_path, key, value, match):
    with pytest.raises(ConfigError, match=match):
        stage_model(_baseline(world, tmp_path, **{key: value}))
