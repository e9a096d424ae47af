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

import math
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass
from typing import Any, ClassVar, Literal

import torch
import torch.nn.functional as F
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey
from torch import nn
from torchrl.objectives import LossModule

from di2_trl import keys
from di2_trl.config import Config
from di2_trl.modules.contracts import batch_scalar
from di2_trl.modules.fusion import ModalityDropout  # noqa: F401 - re-exported: the Data Aug / MM Prompt dropout
from di2_trl.stages import get_stage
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
        pose_norm: NestedKey = keys.POSE_NORM
        gripper_logit: NestedKey = keys.GRIPPER_LOGIT
        action: NestedKey = keys.ACTION
        expert_action: NestedKey = keys.EXPERT_ACTION
        action_chunk: NestedKey = keys.ACTION_CHUNK
        action_chunk_mask: NestedKey = keys.ACTION_CHUNK_MASK
        mask: NestedKey = keys.MASK

    tensor_keys: _AcceptedKeys
    default_keys = _AcceptedKeys
    out_keys = ["loss_pose", "loss_gripper"]

    def __init__(self, network: TensorDictModuleBase | None = None, *,
                 pose_loss: Literal["huber", "mse", "l1"] = "huber", gripper_weight: float = 0.01,
                 huber_delta: float = 1.0, norm: nn.Module | None = None) -> None:
        super().__init__(network)
        if pose_loss not in ("huber", "mse", "l1"):
            raise ValueError(f"ActionLoss: pose_loss = {pose_loss!r} is not 'huber', 'mse' or 'l1'")
        self.pose_loss, self.gripper_weight, self.huber_delta = pose_loss, gripper_weight, huber_delta
        # action normalisation (modules.head.PoseNorm): the pose is compared in the normalised space
        self.norm = norm

    def action_terms(self, td: TensorDictBase) -> dict[str, torch.Tensor]:
        k = self.tensor_keys
        normed = self.norm is not None and getattr(self.norm, "enabled", False)
        pose = _get(td, k.pose_norm if normed else k.pose, "ActionLoss")
        logit = _get(td, k.gripper_logit, "ActionLoss")
        # demonstrations collected with action noise carry the expert's clean action: that is the label
        label = k.expert_action if k.expert_action in td.keys(include_nested=True) else k.action
        action = _get(td, label, "ActionLoss")
        w = _mask(td, pose, 2 if pose.dim() == action.dim() + 1 else 1, k.mask)
        if pose.dim() == action.dim() + 1:  # a chunk head: [*B, T, k, 6] against the labels of the next k steps
            label = k.action_chunk
            action = _get(td, label, "ActionLoss (chunk head: a window buffer made with action_chunk = k)")
            chunk_mask = _get(td, k.action_chunk_mask, "ActionLoss").reshape(action.shape[:-1])
            w = w.unsqueeze(-1) * chunk_mask.to(w.device, torch.float32)  # steps past an episode's end: masked
        if action.shape[-1] != keys.ACTION_DIM or action.shape[:-1] != pose.shape[:-1]:
            raise ValueError(f"ActionLoss: {label!r} shape {list(action.shape)} does not match the prediction "
                             f"{list(pose.shape[:-1])} + [{keys.ACTION_DIM}]")
        target = action[..., : keys.POSE_DIM].to(pose.dtype)
        if normed:
            target = self.norm.normalize(target)
        if self.pose_loss == "huber":
            per = F.huber_loss(pose, target, reduction="none", delta=self.huber_delta).mean(-1)
        elif self.pose_loss == "l1":
            per = F.l1_loss(pose, target, reduction="none").mean(-1)
        else:
            per = F.mse_loss(pose, target, reduction="none").mean(-1)
        grip_t = (action[..., keys.POSE_DIM :] > 0).to(logit.dtype)
        bce = F.binary_cross_entropy_with_logits(logit, grip_t, reduction="none").mean(-1)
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
    """Action loss + weight·Σ_cams MSE(rgb tokens, sg(depth tokens)) (frozen depth teacher).

    The release sums the two cameras' MSEs (``cmkd_loss_num + cmkd_loss_bin``, weight 1.0);
    ``camera_reduction="mean"`` divides by the number of cameras (this project's earlier form).

    Keys: those of :class:`ActionLoss` + ``student`` / ``teacher`` (per-camera prefixes)."""

    @dataclass
    class _AcceptedKeys(ActionLoss._AcceptedKeys):
        student: NestedKey = (keys.TOKENS, "rgb")
        teacher: NestedKey = (keys.TOKENS, "depth")

    tensor_keys: _AcceptedKeys
    default_keys = _AcceptedKeys
    out_keys = ["loss_pose", "loss_gripper", "loss_kd"]

    def __init__(self, cameras: Sequence[str] = keys.CAMERAS, network: TensorDictModuleBase | None = None, *,
                 weight: float = 1.0, camera_reduction: Literal["sum", "mean"] = "sum", **action_kw: Any) -> None:
        super().__init__(network, **action_kw)
        if camera_reduction not in ("sum", "mean"):
            raise ValueError(f"CMKDLoss: camera_reduction = {camera_reduction!r} is not 'sum' or 'mean'")
        self.cameras, self.weight, self.camera_reduction = list(cameras), weight, camera_reduction

    def forward(self, td: TensorDictBase) -> TensorDict:
        td = self._run(td)
        out = self.action_terms(td)
        k = self.tensor_keys
        mse = torch.stack([_token_mse(td, _cam(k.student, c), _cam(k.teacher, c), "CMKDLoss", k.mask)
                           for c in self.cameras])
        out["loss_kd"] = self.weight * (mse.sum() if self.camera_reduction == "sum" else mse.mean())
        return TensorDict(out, batch_size=[])


CRD_EPS = 1e-7  # CRD's eps in its NCE critic


def _rows(memory: torch.Tensor, index: torch.Tensor) -> torch.Tensor:
    """``memory[index]`` ([*index, d]) as one ``index_select`` of rows (no gradient reaches the bank)."""
    return memory.index_select(0, index.reshape(-1)).reshape(*index.shape, memory.shape[-1])


class CRDLoss(ActionLoss):
    """Action loss + weight·CRD (Tian et al., ICLR 2020) between pooled RGB tokens (student) and the frozen
    depth teacher's pooled tokens.

    Embedding heads (CRD's ``Embed``): a linear map of each side's pooled tokens (mean over tokens and
    cameras) to ``dim`` followed by L2 normalisation — ``student_proj`` / ``teacher_proj``, this loss's own
    parameters (:meth:`own_parameters`; give them to the optimiser too).

    With ``episodes`` ({dataset episode: frames}, the training episodes) the loss keeps CRD's memory bank
    (``ContrastMemory``): one slot per training frame for each side, ``memory_student`` / ``memory_teacher``
    [n, dim], initialised uniform in ±1/√(dim/3) and updated after each training batch to
    ``normalise(momentum·slot + (1 − momentum)·embedding)``. Each frame ``i`` of a window is an anchor twice:
    its student embedding ``s_i`` against the teacher memory, and its teacher embedding ``t_i`` against the
    student memory. The positive is the other side's memory at the frame's own slot; the ``negatives`` K
    are slots drawn uniformly, with replacement, from the frames of *other episodes* (one draw per window,
    shared by its frames: a window never leaves its episode), never the anchor's own episode.

    ``objective="nce"`` (default) is CRD's (its eq. 18, as its ``ContrastLoss``): with ``P = exp(v·m/τ)/Z``,
    ``Z`` CRD's normalisation constant (mean of ``exp(·/τ)`` over the first training batch's scores times
    ``n``, then fixed) and the noise term ``K/n``,
    ``L = −(1/A)·Σ_i [log P_i⁺/(P_i⁺ + K/n) + Σ_k log (K/n)/(P_ik⁻ + K/n)]`` per direction; the CRD term is
    the sum of the two directions. ``objective="infonce"``: −log softmax of the positive among the K + 1
    scores ``/τ`` (the softmax variant), mean over anchors, summed over the two directions.

    The bank, ``Z`` and the layout are loss state (buffers in :meth:`own_state_dict`): the trainer keeps them
    in its resume state. In eval mode nothing is updated; a frame of an episode outside the bank (held-out
    validation) takes the other side's current embedding as its positive.

    Without ``episodes``: the in-batch InfoNCE of this project's earlier CRD (every valid frame of the batch
    is a negative for the others, neighbouring frames of one window included) — not CRD's estimator; for
    tests and experiments without a dataset.

    Keys: those of :class:`ActionLoss` + ``student`` / ``teacher`` (per-camera prefixes) + ``episode`` /
    ``step`` (the frame's dataset episode and its step in it, as the window batches carry them).
    """

    @dataclass
    class _AcceptedKeys(ActionLoss._AcceptedKeys):
        student: NestedKey = (keys.TOKENS, "rgb")
        teacher: NestedKey = (keys.TOKENS, "depth")
        episode: NestedKey = keys.EPISODE
        step: NestedKey = keys.STEP

    tensor_keys: _AcceptedKeys
    default_keys = _AcceptedKeys
    out_keys = ["loss_pose", "loss_gripper", "loss_crd"]
    _LAYOUT = ("bank_episode", "bank_start", "bank_length")

    def __init__(self, width: int, cameras: Sequence[str] = keys.CAMERAS,
                 network: TensorDictModuleBase | None = None, *, episodes: Mapping[int, int] | None = None,
                 dim: int = 128, temperature: float = 0.07, negatives: int = 4096, momentum: float = 0.5,
                 objective: Literal["nce", "infonce"] = "nce", weight: float = 1.0, **action_kw: Any) -> None:
        super().__init__(network, **action_kw)
        if objective not in ("nce", "infonce"):
            raise ValueError(f"CRDLoss: objective = {objective!r} is not 'nce' or 'infonce'")
        if temperature <= 0 or negatives < 1 or not 0 <= momentum < 1:
            raise ValueError(f"CRDLoss: need temperature > 0, negatives >= 1, 0 <= momentum < 1; got "
                             f"{temperature}, {negatives}, {momentum}")
        self.cameras, self.temperature, self.weight = list(cameras), temperature, weight
        self.negatives, self.momentum, self.objective = negatives, momentum, objective
        self.student_proj = nn.Linear(width, dim)
        self.teacher_proj = nn.Linear(width, dim)
        self.has_bank = episodes is not None
        if episodes is not None:
            eps = sorted((int(e), int(n)) for e, n in episodes.items())
            if len(eps) < 2 or any(n < 1 for _, n in eps):
                raise ValueError(f"CRDLoss: the memory bank needs >= 2 episodes of >= 1 frame (negatives come from "
                                 f"other episodes), got {dict(eps)}")
            length = torch.tensor([n for _, n in eps], dtype=torch.int64)
            self.register_buffer("bank_episode", torch.tensor([e for e, _ in eps], dtype=torch.int64))
            self.register_buffer("bank_start", torch.cumsum(length, 0) - length)
            self.register_buffer("bank_length", length)
            n, stdv = int(length.sum()), 1.0 / math.sqrt(dim / 3)
            self.register_buffer("memory_student", torch.rand(n, dim).mul_(2 * stdv).sub_(stdv))
            self.register_buffer("memory_teacher", torch.rand(n, dim).mul_(2 * stdv).sub_(stdv))
            self.register_buffer("z_student", torch.tensor(-1.0))  # CRD's Z of the student-anchor scores
            self.register_buffer("z_teacher", torch.tensor(-1.0))

    @property
    def bank_size(self) -> int:
        return int(self.memory_student.shape[0]) if self.has_bank else 0

    # --- embeddings, slots, negatives ------------------------------------------------------------------
    def embed(self, td: TensorDictBase) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """``(s, t, valid)``: L2-normalised embeddings ``[W, T, dim]`` of the student and the (stop-gradient)
        teacher per frame, and the valid-frame mask ``[W, T]`` (windows ``W``: every batch dim but the last)."""
        k = self.tensor_keys
        s = torch.stack([_get(td, _cam(k.student, c), "CRDLoss") for c in self.cameras], -3).float()
        t = torch.stack([_get(td, _cam(k.teacher, c), "CRDLoss") for c in self.cameras], -3).float().detach()
        valid = _mask(td, s, 3, k.mask) > 0
        s = F.normalize(self.student_proj(s.mean((-2, -3))), dim=-1)
        t = F.normalize(self.teacher_proj(t.mean((-2, -3))), dim=-1)
        T = s.shape[-2] if s.dim() >= 3 else 1
        return s.reshape(-1, T, s.shape[-1]), t.reshape(-1, T, t.shape[-1]), valid.reshape(-1, T)

    def slots(self, td: TensorDictBase, shape: torch.Size) -> tuple[torch.Tensor, torch.Tensor]:
        """``(slot, ordinal)`` ``[W, T]`` of every frame: its bank slot and its episode's position in the bank
        (-1 for both when the episode is not in the bank)."""
        k = self.tensor_keys
        ep = _get(td, k.episode, "CRDLoss").reshape(shape).long()
        step = _get(td, k.step, "CRDLoss").reshape(shape).long()
        pos = torch.searchsorted(self.bank_episode, ep).clamp(max=len(self.bank_episode) - 1)
        inside = self.bank_episode[pos] == ep
        ordinal = torch.where(inside, pos, -1)
        length = self.bank_length[pos]
        bad = inside & ((step < 0) | (step >= length))
        if bad.any():
            i = int(bad.flatten().nonzero()[0, 0])
            raise ValueError(f"CRDLoss: {k.step!r} = {int(step.flatten()[i])} of episode {int(ep.flatten()[i])} is "
                             f"outside its {int(length.flatten()[i])} memory-bank slots")
        slot = torch.where(inside, self.bank_start[pos] + step, -1)
        return slot, ordinal

    def sample_negatives(self, ordinal: torch.Tensor) -> torch.Tensor:
        """``[W, K]`` slots drawn uniformly (with replacement) from the frames of the episodes other than each
        window's ``ordinal`` (-1: any slot), from the global torch RNG (restored on resume)."""
        n, o = self.bank_size, ordinal.cpu()
        inside = o >= 0
        start = torch.where(inside, self.bank_start.cpu()[o.clamp(min=0)], n).unsqueeze(-1)
        length = torch.where(inside, self.bank_length.cpu()[o.clamp(min=0)], 0).unsqueeze(-1)
        pool = n - length
        # drawn on the CPU generator whatever the device: the one the resume state restores
        u = (torch.rand(o.shape[0], self.negatives, dtype=torch.float64) * pool).long().minimum(pool - 1)
        return (u + length * (u >= start)).to(ordinal.device)  # skip the window's own episode

    # --- the objective -----------------------------------------------------------------------------------
    def nce(self, pos: torch.Tensor, neg: torch.Tensor, z: torch.Tensor) -> torch.Tensor:
        """CRD's NCE loss of ``A`` anchors: scores ``pos [A]`` and ``neg [A, K]`` (dot products of unit vectors),
        normalisation constant ``z``."""
        k, pn = neg.shape[-1], 1.0 / self.bank_size
        p_pos = torch.exp(pos / self.temperature) / z
        p_neg = torch.exp(neg / self.temperature) / z
        log_d1 = torch.log(p_pos / (p_pos + k * pn + CRD_EPS))
        log_d0 = torch.log((k * pn) / (p_neg + k * pn + CRD_EPS))
        return -(log_d1.sum() + log_d0.sum()) / pos.shape[0]

    def infonce(self, pos: torch.Tensor, neg: torch.Tensor) -> torch.Tensor:
        logits = torch.cat([pos.unsqueeze(-1), neg], -1) / self.temperature
        return F.cross_entropy(logits, torch.zeros(pos.shape[0], dtype=torch.long, device=pos.device))

    def _z(self, name: str, pos: torch.Tensor, neg: torch.Tensor) -> torch.Tensor:
        z = getattr(self, name)
        if z > 0:
            return z
        est = torch.cat([pos.unsqueeze(-1), neg], -1).detach().div(self.temperature).exp().mean() * self.bank_size
        if self.training:  # CRD fixes Z at its first training batch
            z.copy_(est)
        return est

    def direction(self, anchor: torch.Tensor, positive: torch.Tensor, negative: torch.Tensor, valid: torch.Tensor,
                  z_name: str) -> torch.Tensor:
        """One direction of CRD: the valid frames of ``anchor [W, T, d]`` against their ``positive [W, T, d]``
        and their window's ``negative [W, K, d]``."""
        pos = (anchor * positive).sum(-1)[valid]
        neg = torch.bmm(anchor, negative.transpose(1, 2))[valid]
        if self.objective == "infonce":
            return self.infonce(pos, neg)
        return self.nce(pos, neg, self._z(z_name, pos, neg))

    def contrastive(self, td: TensorDictBase, negatives: torch.Tensor | None = None) -> dict[str, torch.Tensor]:
        """The CRD terms of ``td``: ``{"student": ..., "teacher": ...}`` (the two anchor directions, memory bank)
        or ``{"in_batch": ...}`` (no bank). ``negatives`` [W, K]: the bank slots to contrast each window with
        (CRD's ``contrast_idx``; default: :meth:`sample_negatives`)."""
        s, t, valid = self.embed(td)
        if not self.has_bank:
            return {"in_batch": self._in_batch(s[valid], t[valid])}
        slot, ordinal = self.slots(td, valid.shape)
        in_bank = slot >= 0
        if self.training and bool((valid & ~in_bank).any()):
            ep = _get(td, self.tensor_keys.episode, "CRDLoss").reshape(valid.shape)[valid & ~in_bank]
            raise KeyError(f"CRDLoss: training frames of episodes {sorted(set(ep.tolist()))} have no memory-bank "
                           f"slot (the bank holds episodes {self.bank_episode.tolist()})")
        window_ep = torch.where(valid, ordinal, -1).amax(-1)  # a window's episode (-1: outside the bank)
        if negatives is None:
            negatives = self.sample_negatives(window_ep)
        if negatives.shape[0] != valid.shape[0]:
            raise ValueError(f"CRDLoss: negatives {list(negatives.shape)} for {valid.shape[0]} windows")
        if not bool(valid.any()):
            zero = s.sum() * 0.0
            return {"student": zero, "teacher": zero}
        mem_s, mem_t = self.memory_student, self.memory_teacher
        held, at = (slot < 0).unsqueeze(-1), slot.clamp(min=0)
        pos_t = torch.where(held, t, _rows(mem_t, at))  # the teacher side's positive of each student anchor
        pos_s = torch.where(held, s.detach(), _rows(mem_s, at))
        terms = {"student": self.direction(s, pos_t, _rows(mem_t, negatives), valid, "z_student"),
                 "teacher": self.direction(t, pos_s, _rows(mem_s, negatives), valid, "z_teacher")}
        if self.training:
            self._update(slot[valid], s[valid].detach(), t[valid].detach())
        return terms

    @torch.no_grad()
    def _update(self, slot: torch.Tensor, s: torch.Tensor, t: torch.Tensor) -> None:
        """CRD's momentum update of the frames' slots; a slot seen twice in the batch takes its first frame."""
        keep = slot >= 0
        slot, s, t = slot[keep], s[keep], t[keep]
        uniq, inv = torch.unique(slot, return_inverse=True)
        first = torch.full((uniq.numel(),), slot.numel(), dtype=torch.long, device=slot.device).scatter_reduce_(
            0, inv, torch.arange(slot.numel(), device=slot.device), "amin")
        for mem, v in ((self.memory_student, s), (self.memory_teacher, t)):
            mem[uniq] = F.normalize(mem[uniq] * self.momentum + v[first] * (1 - self.momentum), dim=-1)

    def _in_batch(self, s: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        logits = s @ t.t() / self.temperature
        return F.cross_entropy(logits, torch.arange(logits.shape[0], device=logits.device))

    def forward(self, td: TensorDictBase) -> TensorDict:
        td = self._run(td)
        out = self.action_terms(td)
        terms = self.contrastive(td)
        out["loss_crd"] = self.weight * sum(terms.values())
        for name, v in terms.items():
            out[f"crd_{name}"] = v.detach()
        return TensorDict(out, batch_size=[])

    def load_own_state_dict(self, state: Mapping[str, torch.Tensor], source: str = "loss state") -> None:
        for name in self._LAYOUT if self.has_bank else ():
            if name in state and not torch.equal(state[name], getattr(self, name)):
                raise ValueError(f"{source}: CRD memory bank of another layout ({name} differs: the saved bank holds "
                                 f"episodes {state.get('bank_episode', torch.empty(0)).tolist()}, this run's "
                                 f"{self.bank_episode.tolist()}); resume on the same data and split")
        super().load_own_state_dict(state, source)


@dataclass
class LossConfig(Config):
    """The ``loss`` section of a run config: the action loss's settings and the distillation baselines'."""

    BOUNDS: ClassVar[dict[str, str]] = {"crd_temperature": "(0, inf)", "crd_negatives": "[1, inf)",
                                        "crd_momentum": "[0, 1)", "crd_dim": "[1, inf)"}
    pose_loss: Literal["huber", "mse", "l1"] = "huber"  # release: Huber; paper: MSE; ACT / OpenVLA-OFT: L1
    gripper_weight: float = 0.01
    kd_weight: float = 1.0  # CMKD: weight of Σ_cams MSE(rgb tokens, depth tokens)
    kd_camera_reduction: Literal["sum", "mean"] = "sum"  # release: the cameras' MSEs summed
    crd_weight: float = 1.0  # CRD: weight of the contrastive term
    crd_temperature: float = 0.07  # τ (CRD's nce_t)
    # CRD (Tian et al.) with its memory bank of the training frames: its NCE objective or the softmax one
    crd_objective: Literal["nce", "infonce"] = "nce"
    crd_negatives: int = 4096  # K negatives per window, drawn from other episodes (CRD's nce_k: 16384)
    crd_momentum: float = 0.5  # the bank's momentum (CRD's nce_m)
    crd_dim: int = 128  # the embedding heads' output (CRD's feat_dim)

    def kwargs(self, variant: str) -> dict[str, Any]:
        """The constructor arguments of ``variant``'s action objective (:data:`VARIANT_LOSSES`)."""
        kw: dict[str, Any] = {"pose_loss": self.pose_loss, "gripper_weight": self.gripper_weight}
        if variant == "cmkd":
            kw |= {"weight": self.kd_weight, "camera_reduction": self.kd_camera_reduction}
        elif variant == "crd":
            kw |= {"dim": self.crd_dim, "temperature": self.crd_temperature, "negatives": self.crd_negatives,
                   "momentum": self.crd_momentum, "objective": self.crd_objective, "weight": self.crd_weight}
        return kw


# the variants whose action objective carries a distillation term from their frozen depth teacher
VARIANT_LOSSES: dict[str, type[ActionLoss]] = {"cmkd": CMKDLoss, "crd": CRDLoss}


def make_loss(variant: str, stage: str, chains: Any, cfg: LossConfig | None = None, *,
              episodes: Mapping[int, int] | None = None, **kw: Any) -> LossModule:
    """The loss of ``variant`` at ``stage`` (the stage table's ``loss``: :data:`di2_trl.stages.STAGES`); it owns
    and runs ``chains.train``. ``cfg``: the run's loss settings (else each loss's defaults); ``kw`` override them;
    ``episodes``: CRD's memory bank layout (episode → length of the training split)."""
    cams, net, name = list(chains.cfg.cameras), chains.train, get_stage(stage).loss
    if name == "align":
        return AlignLoss(cams, net)
    if name == "codebook":
        return CodebookLoss(net)
    kw = {**(cfg.kwargs(variant) if cfg is not None else {}), **kw}
    head = getattr(chains.cfg, "head", None)
    if head is not None and head.pose_low:  # action normalisation: the loss compares poses in the normalised space
        from di2_trl.modules.head import PoseNorm

        kw.setdefault("norm", PoseNorm(head.pose_low, head.pose_high))
    if variant == "crd":
        return CRDLoss(chains.cfg.width, cams, net, episodes=episodes, **kw)
    if variant in VARIANT_LOSSES:
        return VARIANT_LOSSES[variant](cams, net, **kw)
    return ActionLoss(net, **kw)
