"""Random tensordicts shaped like the env's / dataset's output, for the module and policy tests."""

from __future__ import annotations

import torch
from tensordict import TensorDict
from torchrl.data import Bounded, Composite, NonTensor, Unbounded
from torchrl.envs import EnvBase

from di2_trl import keys
from di2_trl.modules.config import ModelConfig


def window_batch(cfg: ModelConfig, B: int = 2, T: int | None = None, size: int | None = None,
                 seed: int = 0, pad: int = 1) -> TensorDict:
    """A [B, T] training window: uint8 RGB, metric depth, proprio, action, mask, instruction strings."""
    g = torch.Generator().manual_seed(seed)
    T = T or cfg.head.window
    S = size or cfg.vit.image_size
    td = TensorDict({}, batch_size=[B, T])
    for c in cfg.cameras:
        td[keys.rgb(c)] = torch.randint(0, 256, (B, T, 3, S, S), dtype=torch.uint8, generator=g)
        td[keys.depth(c)] = torch.rand(B, T, 1, S, S, generator=g) * 6.0
    td[keys.PROPRIO] = torch.randn(B, T, 15, generator=g)
    td[keys.ACTION] = torch.rand(B, T, 7, generator=g) * 2 - 1
    mask = torch.ones(B, T, dtype=torch.bool)
    mask[0, :pad] = False
    td[keys.MASK] = mask
    td[keys.INSTRUCTION] = [[f"pick up the block {b}"] * T for b in range(B)]
    return td


def frame_batch(cfg: ModelConfig, B: int = 1, size: int | None = None, seed: int = 0,
                depth: bool = True) -> TensorDict:
    g = torch.Generator().manual_seed(seed)
    S = size or cfg.vit.image_size
    td = TensorDict({}, batch_size=[B])
    for c in cfg.cameras:
        td[keys.rgb(c)] = torch.randint(0, 256, (B, 3, S, S), dtype=torch.uint8, generator=g)
        if depth:
            td[keys.depth(c)] = torch.rand(B, 1, S, S, generator=g) * 6.0
    td[keys.PROPRIO] = torch.randn(B, 15, generator=g)
    td.set_non_tensor(keys.INSTRUCTION, "pick up the block")
    return td


def open_gates(chains, value: float = 0.5) -> None:  # noqa: ANN001
    """Tanh gates start at 0 (no gradient reaches the visual side); open them for gradient tests."""
    with torch.no_grad():
        for name, p in chains.modules["fusion"].named_parameters():
            if name.endswith("_gate"):
                p.fill_(value)


class ToyEnv(EnvBase):
    """A minimal env with the real env's RGB / instruction keys (no physics), for the deploy path."""

    def __init__(self, cfg: ModelConfig, horizon: int = 6):
        super().__init__(batch_size=torch.Size([]))
        self.cfg = cfg
        S = self.cfg.vit.image_size
        self.horizon = horizon
        self.observation_spec = Composite(
            rgb=Composite({c: Bounded(0, 255, shape=(3, S, S), dtype=torch.uint8) for c in self.cfg.cameras}),
            instruction=NonTensor(shape=(), example_data="pick"),
            step_count=Unbounded(shape=(1,), dtype=torch.int64),
        )
        self.action_spec = Bounded(-1, 1, shape=(7,))
        self.reward_spec = Unbounded(shape=(1,))

    def _obs(self, t):
        td = TensorDict({}, batch_size=[])
        for c in self.cfg.cameras:
            S = self.cfg.vit.image_size
            td[keys.rgb(c)] = torch.randint(0, 256, (3, S, S), dtype=torch.uint8)
        td["instruction"] = "pick up the block"
        td["step_count"] = torch.tensor([t])
        return td

    def _reset(self, td):
        self.t = 0
        out = self._obs(0)
        out["done"] = torch.zeros(1, dtype=torch.bool)
        out["terminated"] = torch.zeros(1, dtype=torch.bool)
        return out

    def _step(self, td):
        self.t += 1
        out = self._obs(self.t)
        out["reward"] = torch.zeros(1)
        d = torch.tensor([self.t >= self.horizon])
        out["done"] = d
        out["terminated"] = d
        return out

    def _set_seed(self, seed):
        torch.manual_seed(seed)
