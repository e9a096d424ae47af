"""Action chunks: a head that predicts the next ``k`` actions of every frame, and its deployment with ACT's
temporal ensembling (or receding-horizon execution) — the levers behaviour cloning moved to since the LSTM head
(ACT: chunk 100 at 50 Hz with weights exp(−m·i); OpenVLA-OFT on LIBERO: chunk 8, L1).

- :class:`ChunkActionHead` (registry name ``chunk`` of the ``head`` slot): the LSTM head's trunk over the history
  window, its pose and gripper MLPs widened to ``k`` outputs: ``pose [*B, T, k, 6]``, ``gripper_logit [*B, T, k, 1]``.
- :class:`ChunkEnsembleHead`: the deployment module. Its state — the rolling window of head inputs, the chunks
  predicted at the last ``k`` steps and the step count since the episode started — is the policy's recurrent state
  in TorchRL's convention (a ``TensorDictPrimer``, read from the root, written under ``"next"``, reset where
  ``"is_init"``), so evaluation, collectors and every backend need no special case.

Temporal ensembling (ACT, Zhao et al. 2023, §3.3 and its ``temporal_agg``): at step t every chunk predicted at a step
t − j (j < min(t + 1, k)) has an action for step t (its entry j); they are averaged with weights exp(−m·i), i = 0
for the *oldest* prediction, normalised to sum 1 (ACT's ordering: larger m trusts the old predictions more). The
gripper averages the predicted probabilities and closes when the average exceeds 0.5. Receding horizon
(``execute = n``): one chunk is predicted every n steps and its actions 0..n−1 executed in turn.
"""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from torch import nn

from di2_trl import keys
from di2_trl.modules.config import HeadConfig
from di2_trl.modules.head import ActionHead, RecurrentActionHead


class ChunkActionHead(ActionHead):
    """The LSTM head's trunk; its MLPs predict ``k = cfg.chunk`` poses and gripper logits per frame."""

    def __init__(self, cfg: HeadConfig, in_dim: int) -> None:
        super().__init__(cfg, in_dim)
        self.chunk = cfg.chunk
        self.pose = nn.Sequential(nn.Linear(cfg.hidden, cfg.hidden // 2), nn.ReLU(),
                                  nn.Linear(cfg.hidden // 2, keys.POSE_DIM * cfg.chunk), nn.Tanh())
        self.gripper = nn.Sequential(nn.Linear(cfg.hidden, cfg.hidden // 2), nn.ReLU(),
                                     nn.Linear(cfg.hidden // 2, cfg.chunk))

    def forward(self, x: torch.Tensor, mask: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        pose, grip = super().forward(x, mask)
        return pose.unflatten(-1, (self.chunk, keys.POSE_DIM)), grip.unflatten(-1, (self.chunk, 1))

    def last(self, window: torch.Tensor, n: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        pose, grip = super().last(window, n)
        return pose.unflatten(-1, (self.chunk, keys.POSE_DIM)), grip.unflatten(-1, (self.chunk, 1))


def ensemble_weights(valid: torch.Tensor, k: int, m: float) -> torch.Tensor:
    """[B, k] weights of the chunks predicted 0..k−1 steps ago: exp(−m·i) with i = 0 for the oldest valid one,
    0 for the rows not yet predicted (fewer than k steps since the episode started), summing to 1."""
    j = torch.arange(k, device=valid.device).unsqueeze(0)  # row j: predicted j steps ago
    age = (valid - 1 - j).clamp(min=0).to(torch.float32)  # i: 0 for the oldest valid row
    w = torch.exp(-m * age) * (j < valid).to(torch.float32)
    return w / w.sum(-1, keepdim=True)


class ChunkEnsembleHead(RecurrentActionHead):
    """Deployment of a chunk head: append this frame to the rolling window, predict the next ``k`` actions, and
    act on the temporal ensemble of every chunk that covers this step (``execute = 0``) or on the current plan
    (``execute = n``: a new chunk every n steps). ``[B]`` (or unbatched) frames, as :class:`RecurrentActionHead`.

    State (under ``"history"``, primed to zeros): ``head_in [T, D]`` and ``len [1]`` (the window), ``chunks
    [k, k, 7]`` (row j: the chunk predicted j steps ago, shifted so that its entry 0 is its action for this step)
    and ``age [1]`` (steps since the episode started)."""

    def __init__(self, core: nn.Module, window: int, *, m: float = 0.01, execute: int = 0,
                 unnormalize: nn.Module | None = None) -> None:
        super().__init__(core, window, unnormalize=unnormalize)
        k = int(getattr(core, "chunk", 1))
        if m < 0:
            raise ValueError(f"temporal ensembling: m = {m} must be >= 0 (weights exp(-m·i))")
        if not 0 <= execute <= k:
            raise ValueError(f"receding horizon: execute = {execute} must be in [0, chunk = {k}] (0: ensembling)")
        self.k, self.m, self.execute = k, float(m), int(execute)
        self.in_keys = [*self.in_keys, keys.HISTORY_CHUNKS, keys.HISTORY_AGE]
        self.out_keys = [*self.out_keys, ("next", *keys.HISTORY_CHUNKS), ("next", *keys.HISTORY_AGE)]

    def state_spec(self) -> dict:
        from torchrl.data import Unbounded

        return {**super().state_spec(), "chunks": Unbounded(shape=(self.k, self.k, keys.ACTION_DIM)),
                "age": Unbounded(shape=(1,), dtype=torch.int64)}

    def forward(self, td: TensorDictBase) -> TensorDictBase:
        x = td.get(keys.HEAD_IN)
        unbatched = x.dim() == 1
        b = 1 if unbatched else x.shape[0]
        pose, grip, hist, n = self.window_step(td)  # [B, k, 6], [B, k, 1]
        k, shape = self.k, (b, self.k, self.k, keys.ACTION_DIM)
        chunks, age = td.get(keys.HISTORY_CHUNKS, None), td.get(keys.HISTORY_AGE, None)
        if chunks is not None and chunks.numel() != b * k * k * keys.ACTION_DIM:
            raise ValueError(f"chunk ensembling buffer {keys.HISTORY_CHUNKS!r} has shape {list(chunks.shape)}, but "
                             f"the batch has {b} env(s): the primer allocates [B, {k}, {k}, {keys.ACTION_DIM}] for "
                             "the batch it was made for; make the env with this policy's primer")
        chunks = pose.new_zeros(shape) if chunks is None else chunks.reshape(shape).to(pose.dtype)
        age = torch.zeros(b, 1, dtype=torch.long, device=pose.device) if age is None else age.reshape(b, 1).long()
        init = td.get(keys.IS_INIT, None)
        if init is not None:
            age = torch.where(init.reshape(b, 1), torch.zeros_like(age), age)
            chunks = torch.where(init.reshape(b, 1, 1, 1), torch.zeros_like(chunks), chunks)
        new = torch.cat([pose, torch.sigmoid(grip)], -1)  # [B, k, 7]: the gripper as a probability
        # every older chunk moves one row down and one step on (its entry 0 is its action for this step)
        older = torch.cat([chunks[:, :-1, 1:], chunks.new_zeros(b, k - 1, 1, keys.ACTION_DIM)], 2)
        ensembled = torch.cat([new.unsqueeze(1), older], 1)
        valid = (age + 1).clamp(max=k)
        if self.execute:
            # the plan made at the last multiple of n steps: row (age mod n), entry 0
            row = age % self.execute
            chunks = ensembled
            act = ensembled.gather(1, row.view(b, 1, 1, 1).expand(b, 1, k, keys.ACTION_DIM))[:, 0, 0]
        else:
            chunks = ensembled
            w = ensemble_weights(valid, k, self.m).to(pose.dtype)  # [B, k]
            act = (w.unsqueeze(-1) * ensembled[:, :, 0]).sum(1)
        pose_t, prob = act[:, : keys.POSE_DIM], act[:, keys.POSE_DIM:]
        logit = torch.logit(prob.clamp(1e-6, 1 - 1e-6))
        out_pose = self.to_action_units(pose_t)
        action = torch.cat([out_pose, torch.where(prob > 0.5, 1.0, -1.0)], -1)
        age = age + 1  # not capped: receding horizon counts the steps of its plan modulo n
        if unbatched:
            out_pose, logit, action, chunks, age = (t.squeeze(0) for t in (out_pose, logit, action, chunks, age))
        self.write(td, out_pose, logit, action, hist, n)
        td.set(("next", *keys.HISTORY_CHUNKS), chunks)
        td.set(("next", *keys.HISTORY_AGE), age)
        return td
