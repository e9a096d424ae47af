"""Policy head: max-pool over the fusion states → LSTM over the history window → pose (tanh) + gripper.

Training runs the LSTM over ``[B, T]`` windows. Deployment keeps a rolling window of the last T head
inputs in the tensordict (TorchRL recurrent convention: read from the root, written under ``"next"``,
reset where ``"is_init"`` is set) and re-runs the LSTM over it every step, as RoboFlamingo does.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModule, TensorDictModuleBase
from torch import nn

from di2_trl import keys
from di2_trl.modules.config import HeadConfig
from di2_trl.modules.contracts import last_from_forward


class MaskedMaxPool(nn.Module):
    """Max over the valid text positions: [..., L, D], [..., L] → [..., D]."""

    def forward(self, hidden: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        return hidden.masked_fill(~mask.unsqueeze(-1), float("-inf")).amax(-2)


class HeadInput(nn.Module):
    """The per-frame LSTM input: the pooled fused feature, optionally with the proprioception."""

    def forward(self, fused: torch.Tensor, proprio: torch.Tensor | None = None) -> torch.Tensor:
        return fused if proprio is None else torch.cat([fused, proprio.float()], -1)


class ActionHead(nn.Module):
    """LSTM over the window → MLPs → 6-D delta pose (tanh) and the gripper logit."""

    def __init__(self, cfg: HeadConfig, in_dim: int) -> None:
        super().__init__()
        self.cfg = cfg
        self.in_dim = in_dim
        self.lstm = nn.LSTM(in_dim, cfg.hidden, cfg.layers, batch_first=True,
                            dropout=cfg.dropout if cfg.layers > 1 else 0.0)
        self.pose = nn.Sequential(nn.Linear(cfg.hidden, cfg.hidden // 2), nn.ReLU(),
                                  nn.Linear(cfg.hidden // 2, keys.POSE_DIM), nn.Tanh())
        self.gripper = nn.Sequential(nn.Linear(cfg.hidden, cfg.hidden // 2), nn.ReLU(),
                                     nn.Linear(cfg.hidden // 2, 1))

    def forward(self, x: torch.Tensor, mask: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """x [B, T, D] (or [..., B, T, D]); mask [B, T] False on episode-start padding."""
        if x.shape[-1] != self.in_dim:
            raise ValueError(f"action head: input feature dim {x.shape[-1]} != expected {self.in_dim} "
                             f"(head.use_proprio={self.cfg.use_proprio}); got shape {list(x.shape)}")
        if x.dim() == 2:  # one frame per sample
            pose, grip = self.forward(x.unsqueeze(1))
            return pose.squeeze(1), grip.squeeze(1)
        lead = x.shape[:-2]
        x = x.reshape(-1, *x.shape[-2:])
        if mask is not None:
            # the window starts with padding at episode starts; left-align the valid frames so the
            # LSTM starts on the first real frame, as the deployment window does
            shift = (~mask.reshape(-1, x.shape[1])).long().cumprod(-1).sum(-1, keepdim=True)
            t = torch.arange(x.shape[1], device=x.device).unsqueeze(0)
            x = x.gather(1, (t + shift).clamp(max=x.shape[1] - 1).unsqueeze(-1).expand_as(x))
        h = self._run_lstm(x)
        if mask is not None:
            h = h.gather(1, (t - shift).clamp(min=0).unsqueeze(-1).expand_as(h))
        pose, grip = self.pose(h), self.gripper(h)
        return pose.reshape(*lead, *pose.shape[1:]), grip.reshape(*lead, *grip.shape[1:])

    def _run_lstm(self, x: torch.Tensor) -> torch.Tensor:
        # in fp32 outside autocast: oneDNN has no bf16 LSTM on CPUs without bf16 instructions (AMD EPYC here
        # failed with "could not create a primitive descriptor"), and the recurrence is where low precision hurts
        with torch.autocast(x.device.type, enabled=False):
            h, _ = self.lstm(x.float())
        return h

    def last(self, window: torch.Tensor, n: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Outputs at frame ``n - 1`` of a window [B, T, D] whose ``n`` [B, 1] valid frames are at the front.
        The LSTM is causal: its output at n-1 depends only on those frames."""
        h = self._run_lstm(window)
        last = h.gather(1, (n - 1).unsqueeze(-1).expand(window.shape[0], 1, h.shape[-1])).squeeze(1)
        return self.pose(last), self.gripper(last)


class MinMaxNorm(nn.Module):
    """Per-dimension normalisation from data bounds to [−1, 1]: ``normalize(x) = (x − offset) / scale`` with
    ``offset = (high + low) / 2``, ``scale = (high − low) / 2``. A dimension with no spread (high = low: an axis the
    data never moves) keeps scale 1, so it maps to ``x − low`` (0 on the data) and back, with no division by zero.
    Empty bounds: the identity. The bounds live in the model config (``<name>_low`` / ``<name>_high``), so
    checkpoints carry them; the buffers are not saved."""

    def __init__(self, low: Sequence[float] = (), high: Sequence[float] = (), *, dim: int, name: str) -> None:
        super().__init__()
        self.enabled = bool(low) or bool(high)
        if self.enabled and not (len(low) == len(high) == dim):
            raise ValueError(f"{name}_low / {name}_high: need {dim} values each (one per dimension), got {len(low)} "
                             f"and {len(high)}")
        lo = torch.tensor(list(low) or [-1.0] * dim, dtype=torch.float32)
        hi = torch.tensor(list(high) or [1.0] * dim, dtype=torch.float32)
        if not (torch.isfinite(lo).all() and torch.isfinite(hi).all()) or bool((hi < lo).any()):
            raise ValueError(f"{name}_low / {name}_high must be finite with low <= high, got {lo.tolist()} and "
                             f"{hi.tolist()}")
        scale = (hi - lo) / 2
        self.register_buffer("offset", (hi + lo) / 2, persistent=False)
        self.register_buffer("scale", torch.where(scale > 0, scale, torch.ones_like(scale)), persistent=False)

    def normalize(self, x: torch.Tensor) -> torch.Tensor:
        return (x - self.offset.to(x.dtype)) / self.scale.to(x.dtype) if self.enabled else x

    def unnormalize(self, x: torch.Tensor) -> torch.Tensor:
        return x * self.scale.to(x.dtype) + self.offset.to(x.dtype) if self.enabled else x


class PoseNorm(MinMaxNorm):
    """The action normalisation of the pose (``head.pose_low`` / ``head.pose_high``), min/max to [−1, 1]: the range of
    the head's tanh. Empty bounds: the identity (every checkpoint written before normalisation)."""

    def __init__(self, low: Sequence[float] = (), high: Sequence[float] = ()) -> None:
        super().__init__(low, high, dim=keys.POSE_DIM, name="head.pose")


class RecurrentActionHead(TensorDictModuleBase):
    """Deployment head: append this frame to the rolling window, run the LSTM over it, act.

    ``[B]`` (or unbatched) frames; the core is any head of the slot's contract
    (:class:`di2_trl.modules.contracts.HeadSlot`). The window lives in ``("history", "head_in")`` [T, D] (oldest
    first, valid entries at the front) and ``("history", "len")``; the updated window is written
    under ``"next"`` so that ``step_mdp`` carries it to the next step. ``unnormalize``: the head's pose is in the
    normalised action space (:class:`PoseNorm`); the action is mapped back to the env's units.
    """

    def __init__(self, core: nn.Module, window: int, *, unnormalize: nn.Module | None = None) -> None:
        super().__init__()
        self.core = core
        self.window = window
        self.norm = unnormalize if unnormalize is not None else PoseNorm()
        self.in_keys = [keys.HEAD_IN, keys.HISTORY_FEATURES, keys.HISTORY_LEN, keys.IS_INIT]
        self.out_keys = [keys.POSE, keys.GRIPPER_LOGIT, keys.ACTION,
                         ("next", *keys.HISTORY_FEATURES), ("next", *keys.HISTORY_LEN)]

    def state_spec(self) -> dict:
        """The recurrent state under ``"history"``: name → spec (per env)."""
        from torchrl.data import Unbounded

        return {"head_in": Unbounded(shape=(self.window, self.core.in_dim)),
                "len": Unbounded(shape=(1,), dtype=torch.int64)}

    def make_tensordict_primer(self):  # noqa: ANN201 - torchrl type
        """A ``TensorDictPrimer`` that adds the (zero) recurrent state to the env's reset output."""
        from torchrl.data import Composite
        from torchrl.envs import TensorDictPrimer

        return TensorDictPrimer(Composite({keys.HISTORY: Composite(self.state_spec())}), default_value=0.0)

    def window_step(self, td: TensorDictBase) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        """Append this frame to the window (reset where ``is_init``); the core's output at its last valid frame,
        the new window and its length, all ``[B, ...]``."""
        x = td.get(keys.HEAD_IN)
        if x.dim() == 1:
            x = x.unsqueeze(0)
        b, d, T = x.shape[0], x.shape[-1], self.window
        hist = td.get(keys.HISTORY_FEATURES, None)
        n = td.get(keys.HISTORY_LEN, None)
        hist = x.new_zeros(b, T, d) if hist is None else hist.reshape(b, T, d).to(x.dtype)
        n = torch.zeros(b, 1, dtype=torch.long, device=x.device) if n is None else n.reshape(b, 1).long()
        init = td.get(keys.IS_INIT, None)
        if init is not None:
            n = torch.where(init.reshape(b, 1), torch.zeros_like(n), n)
        full = n >= T
        rolled = torch.cat([hist[:, 1:], x.unsqueeze(1)], 1)
        pos = n.clamp(max=T - 1)
        appended = hist.scatter(1, pos.unsqueeze(-1).expand(b, 1, d), x.unsqueeze(1))
        hist = torch.where(full.unsqueeze(-1), rolled, appended)
        n = (n + 1).clamp(max=T)
        # the head's output at frame n-1 of the window (HeadSlot: its own last(), else through forward)
        if hasattr(self.core, "last"):
            pose, grip = self.core.last(hist, n)
        else:
            pose, grip = last_from_forward(self.core, hist, n)
        return pose, grip, hist, n

    def to_action_units(self, pose: torch.Tensor) -> torch.Tensor:
        return self.norm.unnormalize(pose)

    def write(self, td: TensorDictBase, pose: torch.Tensor, grip: torch.Tensor, action: torch.Tensor,
              hist: torch.Tensor, n: torch.Tensor) -> None:
        if td.get(keys.HEAD_IN).dim() == 1:
            hist, n = hist.squeeze(0), n.squeeze(0)
        td.set(keys.POSE, pose)
        td.set(keys.GRIPPER_LOGIT, grip)
        td.set(keys.ACTION, action)
        td.set(("next", *keys.HISTORY_FEATURES), hist)
        td.set(("next", *keys.HISTORY_LEN), n)

    def forward(self, td: TensorDictBase) -> TensorDictBase:
        unbatched = td.get(keys.HEAD_IN).dim() == 1
        pose, grip, hist, n = self.window_step(td)
        pose = self.to_action_units(pose)
        action = torch.cat([pose, torch.where(grip > 0, 1.0, -1.0)], -1)
        if unbatched:
            pose, grip, action = (t.squeeze(0) for t in (pose, grip, action))
        self.write(td, pose, grip, action, hist, n)
        return td


def pool_module() -> TensorDictModule:
    return TensorDictModule(MaskedMaxPool(), in_keys=[keys.LM_HIDDEN, keys.TEXT_MASK], out_keys=[keys.FUSED])


def head_input_module(use_proprio: bool, proprio_key: str | tuple = keys.PROPRIO) -> TensorDictModule:
    """``FUSED`` (+ the proprio, raw ``PROPRIO`` or the selected/normalised ``PROPRIO_IN``) → ``HEAD_IN``."""
    in_keys = [keys.FUSED] + ([proprio_key] if use_proprio else [])
    return TensorDictModule(HeadInput(), in_keys=in_keys, out_keys=[keys.HEAD_IN])


class TrainActionHead(TensorDictModuleBase):
    """Training head over ``[B, T]`` windows; uses ``"mask"`` (episode-start padding) when present. With action
    normalisation (``norm``) the core predicts normalised poses: they are written to ``("pred", "pose_norm")`` (what
    the loss compares with the normalised targets) and, in the env's units, to ``("pred", "pose")``."""

    def __init__(self, core: nn.Module, norm: PoseNorm | None = None) -> None:
        super().__init__()
        self.core = core
        self.norm = norm if norm is not None else PoseNorm()
        self.in_keys = [keys.HEAD_IN, keys.MASK]
        self.out_keys = [keys.POSE, keys.GRIPPER_LOGIT] + ([keys.POSE_NORM] if self.norm.enabled else [])

    def forward(self, td: TensorDictBase) -> TensorDictBase:
        mask = td.get(keys.MASK, None)
        x = td.get(keys.HEAD_IN)
        if mask is not None and x.dim() >= 3:
            mask = mask.reshape(x.shape[:-1]).bool()
        else:
            mask = None
        pose, grip = self.core(x, mask)
        if self.norm.enabled:
            td.set(keys.POSE_NORM, pose)
            pose = self.norm.unnormalize(pose)
        td.set(keys.POSE, pose)
        td.set(keys.GRIPPER_LOGIT, grip)
        return td
