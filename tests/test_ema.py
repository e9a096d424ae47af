"""train.ema_decay: the checkpoints ship an exponential moving average of the trained weights (torch's AveragedModel),
the training state keeps the live ones, and a resumed run continues the same average bit for bit."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file

import di2_trl.recipes.train_stage as recipe
from di2_trl.config import ConfigError
from di2_trl.data.synthetic import make_synthetic_dataset
from di2_trl.recipes.encoder import EncoderConfig
from di2_trl.recipes.run_config import default_config_path, load_run_config
from di2_trl.recipes.train_stage import run_stage
from di2_trl.train.state import STATE_TENSORS
from tests.test_recipes import tiny_run

DECAY = 0.75  # not 0.5: swapping d and 1 - d in the formula changes the result


@pytest.fixture(scope="module")
def data(tmp_path_factory) -> Path:
    return make_synthetic_dataset(tmp_path_factory.mktemp("ds") / "d", episodes_per_task=3, tasks=2, size=16)


def _weights(d: Path) -> dict[str, torch.Tensor]:
    return load_file(str(d / "weights.safetensors"))


def _watch(monkeypatch) -> tuple[dict[str, object], dict[int, dict[str, torch.Tensor]]]:
    """The run's stage parts, and its live weights after each step (taken when the step is logged)."""
    parts: dict[str, object] = {}
    live: dict[int, dict[str, torch.Tensor]] = {}
    stage_parts, log_scalars = recipe.stage_parts, recipe.log_scalars

    def keep_parts(*args, **kwargs):
        parts["parts"] = stage_parts(*args, **kwargs)
        return parts["parts"]

    def logged(logger, metrics, step):
        state = parts["parts"].model.chains.modules.state_dict()
        live[step] = {k: v.detach().clone() for k, v in state.items()}
        log_scalars(logger, metrics, step)

    monkeypatch.setattr(recipe, "stage_parts", keep_parts)
    monkeypatch.setattr(recipe, "log_scalars", logged)
    return parts, live


def test_the_shipped_weights_are_the_average_of_the_live_ones(data, tmp_path, monkeypatch):
    parts, live = _watch(monkeypatch)
    final = run_stage(tiny_run(data, tmp_path, train={"steps": 2, "ema_decay": DECAY}))
    shipped, step = _weights(final), tmp_path / "checkpoints" / "step_0000002"
    trained = {n for n, p in parts["parts"].model.chains.modules.named_parameters() if p.requires_grad}
    assert trained and set(live) == {1, 2}
    moved = [k for k in trained if not torch.equal(live[1][k], live[2][k])]
    assert moved  # the two steps changed the weights: the average has something to average
    for k in trained:  # ema_1 = w_1; ema_2 = d * w_1 + (1 - d) * w_2
        torch.testing.assert_close(shipped[k], DECAY * live[1][k] + (1 - DECAY) * live[2][k], rtol=1e-6, atol=1e-7)
    assert any(not torch.equal(shipped[k], live[2][k]) for k in moved)  # not the live weights
    untrained = set(shipped) - trained  # frozen parameters and every buffer: the live ones, untouched
    assert untrained and all(torch.equal(shipped[k], live[2][k]) for k in untrained)
    assert all(torch.equal(shipped[k], v) for k, v in _weights(step).items())  # the step checkpoint ships it too
    state = load_file(str(step / STATE_TENSORS))  # the live weights, to continue training from
    assert {k.removeprefix("live/") for k in state if k.startswith("live/")} == trained
    assert all(torch.equal(state[f"live/{k}"], live[2][k]) for k in trained)
    assert int(state["ema/n_averaged"]) == 2


def test_a_resumed_run_continues_the_same_average_bit_for_bit(data, tmp_path, monkeypatch):
    def cfg(out):
        return tiny_run(data, out, train={"steps": 6, "ckpt_every": 4, "val_every": 4, "ema_decay": DECAY})

    full = _weights(run_stage(cfg(tmp_path / "full")))

    class Killed(Exception):
        pass

    log_scalars = recipe.log_scalars

    def killed(logger, metrics, step):
        log_scalars(logger, metrics, step)
        if step == 5:  # one step past the checkpoint at step 4: lost work, and a live != averaged state
            raise Killed

    monkeypatch.setattr(recipe, "log_scalars", killed)
    with pytest.raises(Killed):
        run_stage(cfg(tmp_path / "cut"))
    monkeypatch.undo()
    cut = _weights(run_stage(cfg(tmp_path / "cut"), resume=True))
    assert full.keys() == cut.keys()
    assert [k for k in full if not torch.equal(full[k], cut[k])] == []
    states = [load_file(str(out / "checkpoints" / "step_0000006" / STATE_TENSORS)) for out in (tmp_path / "full",
                                                                                                 tmp_path / "cut")]
    assert [k for k in states[0] if k.startswith(("live/", "ema/")) and not torch.equal(states[0][k],
                                                                                          states[1][k])] == []


def test_resume_refuses_to_drop_or_add_the_average(data, tmp_path):
    cfg = tiny_run(data, tmp_path, train={"steps": 2})
    run_stage(cfg)
    assert not [k for k in load_file(str(tmp_path / "checkpoints" / "step_0000002" / STATE_TENSORS))
                if k.startswith(("live/", "ema/"))]  # off: the state holds no average
    with pytest.raises(ConfigError, match="train.ema_decay"):
        run_stage(cfg.replace(train={**cfg.train.to_dict(), "ema_decay": DECAY}), resume=True)


@pytest.mark.parametrize("value", ["1", "1.5", "-0.1"])
def test_a_decay_outside_0_1_is_refused(value):
    with pytest.raises(ConfigError, match="ema_decay"):
        load_run_config(None, [f"train.ema_decay={value}"], stage="pretrain")


@pytest.mark.parametrize("stage", ["pretrain", "warmup", "align", "codebook", "finetune", "baseline"])
def test_only_the_packaged_pretrain_averages(stage):
    # the shipped policy's recipe averages (session 19); the later stages keep the study's measured recipes
    expected = 0.999 if stage == "pretrain" else 0.0
    assert load_run_config(default_config_path(stage), [], stage=stage).train.ema_decay == expected


def test_the_encoder_stage_refuses_a_decay_it_would_ignore():
    with pytest.raises(ConfigError, match="ema_decay"):
        EncoderConfig.from_dict({"train": {"ema_decay": 0.9}})


def test_a_run_stopped_half_way_down_its_cosine_ships_the_longer_runs_checkpoint(data, tmp_path):
    # the shipped recipe (optim.cosine_steps: the cosine over twice the steps) is the checkpoint at half of the longer
    # run, average included: nothing in the first steps depends on train.steps but the schedule
    def cfg(out, steps, **optim):
        return tiny_run(data, out, train={"steps": steps, "ckpt_every": 4, "val_every": 4, "ema_decay": DECAY,
                                          "keep_checkpoints": 4,
                                          "optim": {"warmup_steps": 0, "lr": 1e-3, "schedule": "cosine", **optim}})

    stopped = _weights(run_stage(cfg(tmp_path / "stopped", 4, cosine_steps=8)))
    run_stage(cfg(tmp_path / "long", 8))
    half = _weights(tmp_path / "long" / "checkpoints" / "step_0000004")
    assert [k for k in half if not torch.equal(half[k], stopped[k])] == []
    annealed = _weights(run_stage(cfg(tmp_path / "annealed", 4)))
    assert any(not torch.equal(annealed[k], stopped[k]) for k in stopped)
