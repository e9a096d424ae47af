"""TorchRL ``LossModule``s of DI² and its baselines. Each returns a TensorDict of ``loss_*`` terms
(sum them with :func:`total_loss`) plus unweighted logging entries.

TorchRL conventions: a loss *owns* the network it trains — ``network=`` (the training chain) is a
registered submodule, so ``loss.parameters()`` / ``loss.state_dict()`` include the policy's modules
and the loss can be wrapped in ``torch.nn.parallel.DistributedDataParallel`` — and declares the
TensorDict keys it reads in an ``_AcceptedKeys`` dataclass (``loss.tensor_keys``), changed with
``loss.set_keys(...)``. Per-camera keys are given as a prefix: camera ``c``'s key is ``(*prefix, c)``.
The losses are non-functional (``functional = False``): they call the network's own parameters, with
no ``<name>_params`` copy, so the policy's modules keep their parameter objects (and the optimiser,
``set_trainable`` and the checkpoints the same tensors).

Without ``network`` a loss reads the keys of a tensordict the chain already wrote. Everything is
masked by ``"mask"`` (episode-start padding) when present, except the codebook's VQ loss, which is
the quantiser's own (:class:`di2_trl.modules.contracts.CodebookSlot`).

A loss's *own* parameters (CRD's projection heads: :meth:`own_parameters`, :meth:`own_state_dict`)
are not part of the policy: the trainer keeps them in its resume state, not in the checkpoint.
"""

from __future__ import annotations

from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass
from typing import Any, Literal

import torch
import torch.nn.functional as F
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey
from torch import nn
from torchrl.objectives import LossModule

from di2_trl import keys
from di2_trl.modules.contracts import batch_scalar
from di2_trl.modules.fusion import ModalityDropout  # noqa: F401 - re-exported: the Data Aug / MM Prompt dropout
from di2_trl.train.loop import total_loss  # noqa: F401 - one definition, re-exported

NETWORK = "network"  # the attribute (and state_dict prefix) of the network a loss owns


def _get(td: TensorDictBase, key: NestedKey, who: str) -> torch.Tensor:
    if key not in td.keys(include_nested=True):
        raise KeyError(f"{who}: missing input key {key!r} (run the training chain first)")
    return td.get(key)


def _mask(td: TensorDictBase, like: torch.Tensor, event_dims: int, key: NestedKey = keys.MASK) -> torch.Tensor:
    """Per-frame weights of shape ``like.shape[:-event_dims]`` from ``key`` (all ones without it)."""
    lead = like.shape[: like.dim() - event_dims]
    m = td.get(key, None)
    if m is None:
        return torch.ones(lead, device=like.device)
    return m.reshape(lead).to(like.device, torch.float32)


def _masked_mean(per_frame: torch.Tensor, w: torch.Tensor) -> torch.Tensor:
    return (per_frame * w).sum() / w.sum().clamp(min=1.0)


def _cam(prefix: NestedKey, cam: str) -> tuple:
    return (*((prefix,) if isinstance(prefix, str) else tuple(prefix)), cam)


class _Base(LossModule):
    """Owns ``network`` (registered as the submodule ``network``; ``None``: read the keys as given)."""

    @dataclass
    class _AcceptedKeys:
        mask: NestedKey = keys.MASK

    tensor_keys: _AcceptedKeys
    default_keys = _AcceptedKeys
    out_keys: list[str] = []
    network: TensorDictModuleBase | None

    def __init__(self, network: TensorDictModuleBase | None = None) -> None:
        super().__init__()
        self.network = network

    @property
    def functional(self) -> bool:
        return False

    def _forward_value_estimator_keys(self, **kwargs: Any) -> None:
        pass  # no value estimator

    def _loss_keys(self) -> list[NestedKey]:
        return [getattr(self.tensor_keys, f) for f in self.tensor_keys.__dataclass_fields__]

    @property
    def in_keys(self) -> list[NestedKey]:
        """The network's inputs (with a network) and the keys this loss reads (without one)."""
        if self.network is not None:
            return list(self.network.in_keys)
        return self._loss_keys()

    @in_keys.setter
    def in_keys(self, values: list[NestedKey]) -> None:  # TensorDictModuleBase may assign it
        pass

    def _run(self, td: TensorDictBase) -> TensorDictBase:
        return self.network(td) if self.network is not None else td

    # --- the loss's own modules (not the policy's) -------------------------------------------------
    def named_own_parameters(self) -> Iterator[tuple[str, nn.Parameter]]:
        for name, p in self.named_parameters():
            if not name.startswith(NETWORK + "."):
                yield name, p

    def own_parameters(self) -> list[nn.Parameter]:
        """Parameters of the loss itself (CRD's projections), in registration order; not the network's."""
        return [p for _, p in self.named_own_parameters()]

    def own_state_dict(self) -> dict[str, torch.Tensor]:
        """``state_dict()`` without the network: what a resume needs beside the policy's checkpoint."""
        return {k: v.detach() for k, v in self.state_dict().items() if not k.startswith(NETWORK + ".")}

    def load_own_state_dict(self, state: Mapping[str, torch.Tensor], source: str = "loss state") -> None:
        own = self.own_state_dict()
        missing, unexpected = sorted(set(own) - set(state)), sorted(set(state) - set(own))
        if missing or unexpected:
            raise KeyError(f"{source}: does not match {type(self).__name__}'s own state: missing {missing}, "
                           f"unexpected {unexpected}")
        self.load_state_dict(dict(state), strict=False)


class ActionLoss(_Base):
    """Huber on the 6-D pose + 0.01·BCE on the gripper (release); ``pose_loss="mse"`` is the paper's.

    Not built on ``torchrl.objectives.BCLoss``: BCLoss compares one prediction with one label at the same
    key (``tensor_keys.action``, which the actor overwrites) through one ``loss_function`` and reports one
    ``loss_bc``. The action loss has two predictions of different kinds (``("pred", "pose")`` from a tanh,
    ``("pred", "gripper_logit")``) against one 7-D label (the pose part, and the gripper's sign as a binary
    target), reports the two terms separately (``loss_pose``, ``loss_gripper``: logged, weighted), prefers
    ``expert_action`` when the data has it (noisy demonstrations), and averages over valid frames with a
    ``"mask"`` that is True on valid frames (BCLoss's ``pad_mask`` is True on padding and masks elements).
    So it subclasses ``LossModule`` with the same conventions: ``_AcceptedKeys``/``set_keys``, an owned
    ``network``, ``loss_*`` outputs.

    Keys (``tensor_keys``): ``pose``, ``gripper_logit`` (predictions), ``action`` (label), ``expert_action``
    (the label when present), ``mask``.
    """

    @dataclass
    class _AcceptedKeys:
        pose: NestedKey = keys.POSE
        gripper_logit: NestedKey = keys.GRIPPER_LOGIT
        action: NestedKey = keys.ACTION
        expert_action: NestedKey = keys.EXPERT_ACTION
        mask: NestedKey = keys.MASK

    tensor_keys: _AcceptedKeys
    default_keys = _AcceptedKeys
    out_keys = ["loss_pose", "loss_gripper"]

    def __init__(self, network: TensorDictModuleBase | None = None, *, pose_loss: Literal["huber", "mse"] = "huber",
                 gripper_weight: float = 0.01, huber_delta: float = 1.0) -> None:
        super().__init__(network)
        if pose_loss not in ("huber", "mse"):
            raise ValueError(f"ActionLoss: pose_loss = {pose_loss!r} is not 'huber' or 'mse'")
        self.pose_loss, self.gripper_weight, self.huber_delta = pose_loss, gripper_weight, huber_delta

    def action_terms(self, td: TensorDictBase) -> dict[str, torch.Tensor]:
        k = self.tensor_keys
        pose = _get(td, k.pose, "ActionLoss")
        logit = _get(td, k.gripper_logit, "ActionLoss")
        # demonstrations collected with action noise carry the expert's clean action: that is the label
        label = k.expert_action if k.expert_action in td.keys(include_nested=True) else k.action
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
        w = _mask(td, pose, 1, k.mask)
        return {"loss_pose": _masked_mean(per, w), "loss_gripper": self.gripper_weight * _masked_mean(bce, w)}

    def forward(self, td: TensorDictBase) -> TensorDict:
        return TensorDict(self.action_terms(self._run(td)), batch_size=[])


def _token_mse(td: TensorDictBase, pred_key: NestedKey, target_key: NestedKey, who: str,
               mask_key: NestedKey = keys.MASK) -> torch.Tensor:
    pred = _get(td, pred_key, who).float()
    target = _get(td, target_key, who).float().detach()  # stop-gradient on the target
    if pred.shape != target.shape:
        raise ValueError(f"{who}: {pred_key!r} {list(pred.shape)} vs {target_key!r} {list(target.shape)}")
    return _masked_mean((pred - target).pow(2).mean((-1, -2)), _mask(td, pred, 2, mask_key))


class AlignLoss(_Base):
    """(1/cams)·Σ_cams MSE(DCM(P, sg(f_rgb)), sg(f_depth)) — the DCM's stage-2 objective.

    Keys: ``depth_pred`` / ``depth`` (per-camera prefixes: predicted and real depth tokens), ``mask``."""

    @dataclass
    class _AcceptedKeys:
        depth_pred: NestedKey = (keys.TOKENS, "depth_pred")
        depth: NestedKey = (keys.TOKENS, "depth")
        mask: NestedKey = keys.MASK

    tensor_keys: _AcceptedKeys
    default_keys = _AcceptedKeys
    out_keys = ["loss_align"]

    def __init__(self, cameras: Sequence[str] = keys.CAMERAS, network: TensorDictModuleBase | None = None) -> None:
        super().__init__(network)
        self.cameras = list(cameras)

    def forward(self, td: TensorDictBase) -> TensorDict:
        td = self._run(td)
        k = self.tensor_keys
        mse = [_token_mse(td, _cam(k.depth_pred, c), _cam(k.depth, c), "AlignLoss", k.mask) for c in self.cameras]
        return TensorDict({"loss_align": torch.stack(mse).mean()}, batch_size=[])


class CodebookLoss(_Base):
    """The codebook's own VQ loss (DAC: β‖z − sg(z_q)‖² + ‖z_q − sg(z)‖² over the quantised tokens of all
    cameras) and its usage statistics, read from the TensorDict the codebook slot wrote.

    Keys: ``loss_vq`` (``keys.CODEBOOK_LOSS``), ``stats`` (``keys.CODEBOOK_STATS``: every scalar there is
    logged under its name). The codebook computes both in its ``forward`` (the slot's contract,
    :class:`di2_trl.modules.contracts.CodebookSlot`); this loss calls nothing else on it."""

    @dataclass
    class _AcceptedKeys:
        loss_vq: NestedKey = keys.CODEBOOK_LOSS
        stats: NestedKey = keys.CODEBOOK_STATS

    tensor_keys: _AcceptedKeys
    default_keys = _AcceptedKeys
    out_keys = ["loss_vq"]

    def __init__(self, network: TensorDictModuleBase | None = None) -> None:
        if network is not None and not isinstance(network, nn.Module):
            raise TypeError(f"CodebookLoss(network=...) takes the training chain, got {type(network).__name__} "
                            "(the codebook's loss and statistics are read from the TensorDict it writes)")
        super().__init__(network)

    def forward(self, td: TensorDictBase) -> TensorDict:
        td = self._run(td)
        k = self.tensor_keys
        out = {"loss_vq": batch_scalar(_get(td, k.loss_vq, "CodebookLoss"), k.loss_vq, "CodebookLoss")}
        stats = td.get(k.stats, None)
        if stats is not None:
            for name, v in stats.items():
                out[str(name)] = batch_scalar(v, (*_cam(k.stats, name),), "CodebookLoss").detach()
        return TensorDict(out, batch_size=[])


class CMKDLoss(ActionLoss):
    """Action loss + weight·(1/cams)·Σ MSE(rgb tokens, sg(depth tokens)) (frozen depth teacher).

    Keys: those of :class:`ActionLoss` + ``student`` / ``teacher`` (per-camera prefixes)."""

    @dataclass
    class _AcceptedKeys(ActionLoss._AcceptedKeys):
        student: NestedKey = (keys.TOKENS, "rgb")
        teacher: NestedKey = (keys.TOKENS, "depth")

    tensor_keys: _AcceptedKeys
    default_keys = _AcceptedKeys
    out_keys = ["loss_pose", "loss_gripper", "loss_kd"]

    def __init__(self, cameras: Sequence[str] = keys.CAMERAS, network: TensorDictModuleBase | None = None, *,
                 weight: float = 1.0, **action_kw: Any) -> None:
        super().__init__(network, **action_kw)
        self.cameras, self.weight = list(cameras), weight

    def forward(self, td: TensorDictBase) -> TensorDict:
        td = self._run(td)
        out = self.action_terms(td)
        k = self.tensor_keys
        mse = [_token_mse(td, _cam(k.student, c), _cam(k.teacher, c), "CMKDLoss", k.mask) for c in self.cameras]
        out["loss_kd"] = self.weight * torch.stack(mse).mean()
        return TensorDict(out, batch_size=[])


class CRDLoss(ActionLoss):
    """Action loss + weight·InfoNCE between projected, L2-normalised pooled RGB and depth tokens.

    In-batch negatives over the valid frames (the original CRD uses a memory bank). The two
    projections are this loss's own parameters (:meth:`own_parameters`): give them to the optimiser too;
    the trainer keeps them in its resume state (:meth:`own_state_dict`).

    Keys: those of :class:`ActionLoss` + ``student`` / ``teacher`` (per-camera prefixes).
    """

    @dataclass
    class _AcceptedKeys(ActionLoss._AcceptedKeys):
        student: NestedKey = (keys.TOKENS, "rgb")
        teacher: NestedKey = (keys.TOKENS, "depth")

    tensor_keys: _AcceptedKeys
    default_keys = _AcceptedKeys
    out_keys = ["loss_pose", "loss_gripper", "loss_crd"]

    def __init__(self, width: int, cameras: Sequence[str] = keys.CAMERAS,
                 network: TensorDictModuleBase | None = None, *, dim: int = 128, temperature: float = 0.07,
                 weight: float = 1.0, **action_kw: Any) -> None:
        super().__init__(network, **action_kw)
        self.cameras, self.temperature, self.weight = list(cameras), temperature, weight
        self.student_proj = nn.Linear(width, dim)
        self.teacher_proj = nn.Linear(width, dim)

    def contrastive(self, td: TensorDictBase) -> torch.Tensor:
        k = self.tensor_keys
        s = torch.stack([_get(td, _cam(k.student, c), "CRDLoss") for c in self.cameras], -3).float()
        t = torch.stack([_get(td, _cam(k.teacher, c), "CRDLoss") for c in self.cameras], -3).float().detach()
        w = _mask(td, s, 3, k.mask).reshape(-1) > 0
        s = F.normalize(self.student_proj(s.mean((-2, -3))).reshape(-1, self.student_proj.out_features)[w], dim=-1)
        t = F.normalize(self.teacher_proj(t.mean((-2, -3))).reshape(-1, self.teacher_proj.out_features)[w], dim=-1)
        logits = s @ t.t() / self.temperature
        return F.cross_entropy(logits, torch.arange(logits.shape[0], device=logits.device))

    def forward(self, td: TensorDictBase) -> TensorDict:
        td = self._run(td)
        out = self.action_terms(td)
        out["loss_crd"] = self.weight * self.contrastive(td)
        return TensorDict(out, batch_size=[])


def make_loss(variant: str, stage: str, chains: Any, **kw: Any) -> LossModule:
    """The loss a recipe uses for ``variant`` at ``stage``; it owns and runs ``chains.train``."""
    cams, net = list(chains.cfg.cameras), chains.train
    if stage == "align":
        return AlignLoss(cams, net)
    if stage == "codebook":
        return CodebookLoss(net)
    if variant == "cmkd":
        return CMKDLoss(cams, net, **kw)
    if variant == "crd":
        return CRDLoss(chains.cfg.width, cams, net, **kw)
    return ActionLoss(net, **kw)
