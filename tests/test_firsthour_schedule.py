"""The LR schedule from torch.optim.lr_scheduler (LinearLR warm-up, then ConstantLR or CosineAnnealingLR, chained by
SequentialLR): the default is the schedule of before, cosine decays to ``optim.min_lr_ratio``, and a run resumed from
its training state follows the uninterrupted schedule."""

from __future__ import annotations

import math

import pytest
import torch

from di2_trl.train.config import OptimConfig, TrainConfig
from di2_trl.train.loop import make_scheduler
from di2_trl.train.state import load_train_state, rng_state, save_train_state


def _before(step: int, warm: int, total: int, kind: str) -> float:
    """The hand-written LambdaLR factor this replaces."""
    if warm and step < warm:
        return (step + 1) / warm
    if kind == "cosine":
        return 0.5 * (1 + math.cos(math.pi * min(1.0, (step - warm) / max(1, total - warm))))
    return 1.0


def _opt(lr: float) -> torch.optim.Optimizer:
    torch.manual_seed(0)
    return torch.optim.AdamW([torch.nn.Parameter(torch.randn(4, 3))], lr=lr)


def _lrs(cfg: TrainConfig, n: int | None = None) -> list[float]:
    opt = _opt(cfg.optim.lr)
    sched = make_scheduler(opt, cfg)
    out = []
    for _ in range(n or cfg.steps):
        out.append(opt.param_groups[0]["lr"])
        opt.step()
        sched.step()
    return out


def _cfg(steps=40, **optim) -> TrainConfig:
    return TrainConfig(steps=steps, optim=OptimConfig(**{"lr": 3e-4, **optim}))


@pytest.mark.parametrize("kind", ["constant", "cosine"])
@pytest.mark.parametrize("warm", [0, 1, 7, 50])
def test_the_schedule_is_the_one_of_before(kind, warm):
    cfg = _cfg(steps=80, schedule=kind, warmup_steps=warm)
    want = [3e-4 * _before(s, warm, 80, kind) for s in range(80)]
    got = _lrs(cfg)
    assert got == pytest.approx(want, rel=1e-12, abs=1e-18)
    if kind == "constant":
        assert got[max(warm, 1):] == [3e-4] * (80 - max(warm, 1))  # after the warm-up: exactly lr


def test_the_default_trains_the_same_weights_as_before():
    torch.manual_seed(0)
    x, y = torch.randn(16, 3), torch.randn(16, 1)

    def train(make) -> torch.Tensor:
        torch.manual_seed(1)
        net = torch.nn.Linear(3, 1)
        opt = torch.optim.AdamW(net.parameters(), lr=1e-3)
        sched = make(opt)
        for _ in range(60):
            opt.zero_grad()
            torch.nn.functional.mse_loss(net(x), y).backward()
            opt.step()
            sched.step()
        return torch.cat([p.detach().reshape(-1) for p in net.parameters()])

    cfg = TrainConfig(steps=60, optim=OptimConfig(lr=1e-3))  # the default: 50 warm-up steps, constant
    before = train(lambda o: torch.optim.lr_scheduler.LambdaLR(o, lambda s: _before(s, 50, 60, "constant")))
    assert torch.equal(train(lambda o: make_scheduler(o, cfg)), before)


def test_cosine_decays_to_the_floor():
    lrs = _lrs(_cfg(steps=30, schedule="cosine", warmup_steps=5, min_lr_ratio=0.1), n=31)
    assert lrs[5] == pytest.approx(3e-4) and lrs[30] == pytest.approx(3e-5)
    assert all(a >= b for a, b in zip(lrs[5:], lrs[6:], strict=False))
    mid = 5 + 12.5
    assert lrs[int(mid) + 1] < 3e-5 + (3e-4 - 3e-5) * 0.5 < lrs[int(mid) - 1]
    with pytest.raises(ValueError, match="min_lr_ratio"):
        OptimConfig(min_lr_ratio=1.5)


def test_a_run_stopped_before_the_cosine_horizon_is_the_first_part_of_the_longer_run():
    # the shipped recipe: the cosine over 12,000 steps, stopped at 6,000 (optim.cosine_steps)
    long = _lrs(_cfg(steps=40, schedule="cosine", warmup_steps=4, min_lr_ratio=0.1))
    stopped = _lrs(_cfg(steps=20, schedule="cosine", warmup_steps=4, min_lr_ratio=0.1, cosine_steps=40))
    assert stopped == long[:20]
    # its last step is step 15 of the 36 after the warm-up: lr · (floor + (1 - floor) · (1 + cos(π · 15 / 36)) / 2)
    assert stopped[-1] == pytest.approx(3e-4 * (0.1 + 0.9 * 0.5 * (1 + math.cos(math.pi * 15 / 36))), rel=1e-9)
    assert stopped[-1] != pytest.approx(_lrs(_cfg(steps=20, schedule="cosine", warmup_steps=4))[-1])


@pytest.mark.parametrize("bad", [-1, 19])
def test_a_cosine_horizon_before_the_last_step_is_refused(bad):
    with pytest.raises(ValueError, match="cosine_steps"):
        _cfg(steps=20, schedule="cosine", cosine_steps=bad)


def test_the_horizon_of_another_schedule_is_refused():
    from di2_trl.config import ConfigError
    from di2_trl.recipes.common import check_schedule_keys
    with pytest.raises(ConfigError, match="cosine_steps = 40 belongs to the cosine schedule"):
        check_schedule_keys(_cfg(steps=20, schedule="constant", cosine_steps=40))


@pytest.mark.parametrize("at", [3, 9, 20])
@pytest.mark.parametrize("kind", ["constant", "cosine"])
def test_a_resumed_run_follows_the_uninterrupted_schedule(tmp_path, kind, at):
    cfg = _cfg(steps=30, schedule=kind, warmup_steps=8, min_lr_ratio=0.2)
    full = _lrs(cfg)
    opt = _opt(cfg.optim.lr)
    sched = make_scheduler(opt, cfg)
    for _ in range(at):
        opt.step()
        sched.step()
    save_train_state(tmp_path, step=at, optimizer=opt, scheduler=sched, rng_per_rank=[rng_state()])
    opt2 = _opt(cfg.optim.lr)
    sched2 = make_scheduler(opt2, cfg)
    load_train_state(tmp_path, optimizer=opt2, scheduler=sched2, rank=0)
    rest = []
    for _ in range(30 - at):
        rest.append(opt2.param_groups[0]["lr"])
        opt2.step()
        sched2.step()
    assert rest == full[at:]


def test_a_resume_with_more_steps_stretches_the_cosine_to_the_new_end(tmp_path):
    cfg = _cfg(steps=20, schedule="cosine", warmup_steps=4, min_lr_ratio=0.1)
    opt = _opt(cfg.optim.lr)
    sched = make_scheduler(opt, cfg)
    for _ in range(12):
        opt.step()
        sched.step()
    at_resume = opt.param_groups[0]["lr"]
    save_train_state(tmp_path, step=12, optimizer=opt, scheduler=sched, rng_per_rank=[rng_state()])
    longer = cfg.replace(steps=40)
    opt2 = _opt(cfg.optim.lr)
    sched2 = make_scheduler(opt2, longer)
    load_train_state(tmp_path, optimizer=opt2, scheduler=sched2, rank=0)
    rest = [opt2.param_groups[0]["lr"]]
    for _ in range(40 - 12):
        opt2.step()
        sched2.step()
        rest.append(opt2.param_groups[0]["lr"])
    assert rest[0] == at_resume
    assert all(a >= b - 1e-18 for a, b in zip(rest, rest[1:], strict=False))  # never rises again
    assert rest[-1] == pytest.approx(3e-5, rel=1e-9)  # the floor, at the new last step
    assert rest[20 - 12] > 3e-5 * 1.5  # not at the floor at the old end


@pytest.mark.parametrize("kind", ["constant", "cosine"])
def test_a_state_saved_by_the_lambda_schedule_of_before_resumes_on_the_same_schedule(tmp_path, kind):
    cfg = _cfg(steps=30, schedule=kind, warmup_steps=8)
    full = _lrs(cfg)
    opt = _opt(cfg.optim.lr)
    old = torch.optim.lr_scheduler.LambdaLR(opt, lambda s: _before(s, 8, 30, kind))
    for _ in range(5):
        opt.step()
        old.step()
    save_train_state(tmp_path, step=5, optimizer=opt, scheduler=old, rng_per_rank=[rng_state()])
    opt2 = _opt(cfg.optim.lr)
    sched2 = make_scheduler(opt2, cfg)
    load_train_state(tmp_path, optimizer=opt2, scheduler=sched2, rank=0)
    rest = []
    for _ in range(30 - 5):
        rest.append(opt2.param_groups[0]["lr"])
        opt2.step()
        sched2.step()
    assert rest == full[5:]
