"""TorchRL ``LossModule``s of DI² and its baselines. Each returns a TensorDict of ``loss_*`` terms
(sum them with :func:`total_loss`) plus unweighted logging entries.

They read the keys the training chain wrote (run the chain first, or pass it as ``network=`` and
the loss runs it). Everything is masked by ``"mask"`` (episode-start padding) when present.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Literal

import torch
import torch.nn.functional as F
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torch import nn
from torchrl.objectives import LossModule

from di2_trl import keys
from di2_trl.modules.codebook import DepthAwareCodebook
from di2_trl.modules.fusion import ModalityDropout  # noqa: F401 - re-exported: the Data Aug / MM Prompt dropout
from di2_trl.train.trainer import total_loss  # noqa: F401 - one definition, re-exported


def _get(td: TensorDictBase, key, who: str) -> torch.Tensor:  # noqa: ANN001
    if key not in td.keys(include_nested=True):
        raise KeyError(f"{who}: missing input key {key!r} (run the training chain first)")
    return td.get(key)


def _mask(td: TensorDictBase, like: torch.Tensor, event_dims: int) -> torch.Tensor:
    """Per-frame weights of shape ``like.shape[:-event_dims]`` from ``"mask"`` (all ones without it)."""
    lead = like.shape[: like.dim() - event_dims]
    m = td.get(keys.MASK, None)
    if m is None:
        return torch.ones(lead, device=like.device)
    return m.reshape(lead).to(like.device, torch.float32)


def _masked_mean(per_frame: torch.Tensor, w: torch.Tensor) -> torch.Tensor:
    return (per_frame * w).sum() / w.sum().clamp(min=1.0)


class _Base(LossModule):
    def __init__(self, network: TensorDictModuleBase | None = None) -> None:
        super().__init__()
        # stored in a list so the policy's parameters are not owned (and saved) by the loss
        self._network = [network] if network is not None else []

    def _run(self, td: TensorDictBase) -> TensorDictBase:
        return self._network[0](td) if self._network else td


class ActionLoss(_Base):
    """Huber on the 6-D pose + 0.01·BCE on the gripper (release); ``pose_loss="mse"`` is the paper's."""

    def __init__(self, network: TensorDictModuleBase | None = None, *, pose_loss: Literal["huber", "mse"] = "huber",
                 gripper_weight: float = 0.01, huber_delta: float = 1.0) -> None:
        super().__init__(network)
        self.pose_loss, self.gripper_weight, self.huber_delta = pose_loss, gripper_weight, huber_delta

    def action_terms(self, td: TensorDictBase) -> dict[str, torch.Tensor]:
        pose = _get(td, keys.POSE, "ActionLoss")
        logit = _get(td, keys.GRIPPER_LOGIT, "ActionLoss")
        # demonstrations collected with action noise carry the expert's clean action: that is the label
        label = keys.EXPERT_ACTION if keys.EXPERT_ACTION in td.keys() else keys.ACTION
        action = _get(td, label, "ActionLoss")
        if action.shape[-1] != keys.ACTION_DIM or action.shape[:-1] != pose.shape[:-1]:
            raise ValueError(f"ActionLoss: {label!r} shape {list(action.shape)} does not match the prediction "
                             f"{list(pose.shape[:-1])} + [{keys.ACTION_DIM}]")
        target = action[..., : keys.POSE_DIM].to(pose.dtype)
        if self.pose_loss == "huber":
            per = F.huber_loss(pose, target, reduction="none", delta=self.huber_delta).mean(-1)
        else:
            per = F.mse_loss(pose, target, reduction="none").mean(-1)
        grip_t = (action[..., keys.POSE_DIM :] > 0).to(logit.dtype)
        bce = F.binary_cross_entropy_with_logits(logit, grip_t, reduction="none").mean(-1)
        w = _mask(td, pose, 1)
        return {"loss_pose": _masked_mean(per, w), "loss_gripper": self.gripper_weight * _masked_mean(bce, w)}

    def forward(self, td: TensorDictBase) -> TensorDict:
        return TensorDict(self.action_terms(self._run(td)), batch_size=[])


def _token_mse(td: TensorDictBase, pred_key, target_key, who: str) -> torch.Tensor:  # noqa: ANN001
    pred = _get(td, pred_key, who).float()
    target = _get(td, target_key, who).float().detach()  # stop-gradient on the target
    if pred.shape != target.shape:
        raise ValueError(f"{who}: {pred_key!r} {list(pred.shape)} vs {target_key!r} {list(target.shape)}")
    return _masked_mean((pred - target).pow(2).mean((-1, -2)), _mask(td, pred, 2))


class AlignLoss(_Base):
    """(1/cams)·Σ_cams MSE(DCM(P, sg(f_rgb)), sg(f_depth)) — the DCM's stage-2 objective."""

    def __init__(self, cameras: Sequence[str] = keys.CAMERAS, network: TensorDictModuleBase | None = None) -> None:
        super().__init__(network)
        self.cameras = list(cameras)

    def forward(self, td: TensorDictBase) -> TensorDict:
        td = self._run(td)
        mse = [_token_mse(td, keys.depth_pred_tokens(c), keys.depth_tokens(c), "AlignLoss") for c in self.cameras]
        return TensorDict({"loss_align": torch.stack(mse).mean()}, batch_size=[])


class CodebookLoss(_Base):
    """β‖z − sg(z_q)‖² + ‖z_q − sg(z)‖² over the depth tokens of all cameras; logs the codebook usage."""

    def __init__(self, codebook: DepthAwareCodebook, cameras: Sequence[str] = keys.CAMERAS,
                 source: Literal["real", "pred"] = "real", network: TensorDictModuleBase | None = None) -> None:
        super().__init__(network)
        self._codebook = [codebook]  # not owned: its parameters belong to the policy
        self.cameras, self.source = list(cameras), source

    def forward(self, td: TensorDictBase) -> TensorDict:
        td = self._run(td)
        cb = self._codebook[0]
        src = keys.depth_tokens if self.source == "real" else keys.depth_pred_tokens
        z = torch.cat([_get(td, src(c), "CodebookLoss").reshape(-1, cb.dim) for c in self.cameras])
        idx = torch.cat([_get(td, keys.codebook_index(c), "CodebookLoss").reshape(-1) for c in self.cameras])
        out = {"loss_vq": cb.vq_loss(z, idx)}
        out.update({k: torch.tensor(v) for k, v in cb.last_stats.items()})
        return TensorDict(out, batch_size=[])


class CMKDLoss(ActionLoss):
    """Action loss + weight·(1/cams)·Σ MSE(rgb tokens, sg(depth tokens)) (frozen depth teacher)."""

    def __init__(self, cameras: Sequence[str] = keys.CAMERAS, network: TensorDictModuleBase | None = None, *,
                 weight: float = 1.0, **action_kw: object) -> None:
        super().__init__(network, **action_kw)  # type: ignore[arg-type]
        self.cameras, self.weight = list(cameras), weight

    def forward(self, td: TensorDictBase) -> TensorDict:
        td = self._run(td)
        out = self.action_terms(td)
        mse = [_token_mse(td, keys.rgb_tokens(c), keys.depth_tokens(c), "CMKDLoss") for c in self.cameras]
        out["loss_kd"] = self.weight * torch.stack(mse).mean()
        return TensorDict(out, batch_size=[])


class CRDLoss(ActionLoss):
    """Action loss + weight·InfoNCE between projected, L2-normalised pooled RGB and depth tokens.

    In-batch negatives over the valid frames (the original CRD uses a memory bank). The two
    projections are this module's own parameters: give them to the optimiser too.
    """

    def __init__(self, width: int, cameras: Sequence[str] = keys.CAMERAS,
                 network: TensorDictModuleBase | None = None, *, dim: int = 128, temperature: float = 0.07,
                 weight: float = 1.0, **action_kw: object) -> None:
        super().__init__(network, **action_kw)  # type: ignore[arg-type]
        self.cameras, self.temperature, self.weight = list(cameras), temperature, weight
        self.student_proj = nn.Linear(width, dim)
        self.teacher_proj = nn.Linear(width, dim)

    def contrastive(self, td: TensorDictBase) -> torch.Tensor:
        s = torch.stack([_get(td, keys.rgb_tokens(c), "CRDLoss") for c in self.cameras], -3).float()
        t = torch.stack([_get(td, keys.depth_tokens(c), "CRDLoss") for c in self.cameras], -3).float().detach()
        w = _mask(td, s, 3).reshape(-1) > 0
        s = F.normalize(self.student_proj(s.mean((-2, -3))).reshape(-1, self.student_proj.out_features)[w], dim=-1)
        t = F.normalize(self.teacher_proj(t.mean((-2, -3))).reshape(-1, self.teacher_proj.out_features)[w], dim=-1)
        logits = s @ t.t() / self.temperature
        return F.cross_entropy(logits, torch.arange(logits.shape[0], device=logits.device))

    def forward(self, td: TensorDictBase) -> TensorDict:
        td = self._run(td)
        out = self.action_terms(td)
        out["loss_crd"] = self.weight * self.contrastive(td)
        return TensorDict(out, batch_size=[])


def make_loss(variant: str, stage: str, chains, **kw: object) -> LossModule:  # noqa: ANN001
    """The loss a recipe uses for ``variant`` at ``stage`` (runs ``chains.train`` itself)."""
    cams, net = list(chains.cfg.cameras), chains.train
    if stage == "align":
        return AlignLoss(cams, net)
    if stage == "codebook":
        return CodebookLoss(chains.modules["codebook"], cams, network=net)
    if variant == "cmkd":
        return CMKDLoss(cams, net, **kw)
    if variant == "crd":
        return CRDLoss(chains.cfg.width, cams, net, **kw)
    return ActionLoss(net, **kw)  # type: ignore[arg-type]
