"""The one TensorDict key schema shared by envs, datasets, modules, losses and evaluation.

Components only communicate through these keys: swapping a component means giving another module
the same ``in_keys``/``out_keys``. Per-camera entries are nested under the camera name, e.g.
``("rgb", "front")``.

Shapes are given per frame; datasets and training add leading ``[B, T]`` dims, the env and the
deployment policy a leading ``[B]`` (or none).
"""

from __future__ import annotations

CAMERAS: tuple[str, ...] = ("front", "wrist")

# --- raw observations (env and dataset) -------------------------------------------------------
RGB = "rgb"  # ("rgb", cam): uint8 [3, H, W] (float32 in [0, 1] after buffer-side conversion)
DEPTH = "depth"  # ("depth", cam): float32 [1, H, W], metres, clipped to the camera's near/far
PROPRIO = "proprio"  # float32 [P]: ee pos (3), ee quat wxyz (4), gripper opening (1), joints (7)
INSTRUCTION = "instruction"  # str (NonTensor): the task's language instruction
TASK_NAME = "task_name"  # str (NonTensor): "suite/task"
TASK_INDEX = "task_index"  # int64 []: index of the task inside a dataset's task table
INIT_SEED = "init_seed"  # int64 []: seed of the episode's initial state
EPISODE = "episode"  # int64 []: episode index inside a dataset
STEP = "step_count"  # int64 [1]: step inside the episode
EXPERT_ACTION = "expert_action"  # float32 [7]: the scripted expert's action (privileged)
EXPERT_CONTACT = "expert_contact"  # bool [1]: that action was made in a contact phase (privileged)
ACTION = "action"  # float32 [7]: 6-D delta pose in [-1, 1] + gripper (-1 open, +1 close)
REWARD = "reward"  # float32 [1]: 1 on the step that reaches success
DONE = "done"
TERMINATED = "terminated"
TRUNCATED = "truncated"
SUCCESS = "success"  # bool [1]: the task's success predicate on the physics state
DIVERGED = "diverged"  # bool [1]: physics diverged (a MuJoCo reset/invalidating warning, a non-finite state); ended
NONFINITE_ACTION = "nonfinite_action"  # bool [1]: the episode ended on a NaN/inf action (envs made for evaluation)
MASK = "mask"  # bool []: False on episode-start padding of a history window

ACTION_DIM = 7
POSE_DIM = 6

# --- model features ---------------------------------------------------------------------------
FEATURES = "features"
TOKENS = "tokens"
PRED = "pred"


def rgb(cam: str) -> tuple[str, str]:
    return (RGB, cam)


def depth(cam: str) -> tuple[str, str]:
    return (DEPTH, cam)


def vit_rgb(cam: str) -> tuple[str, str, str]:
    """Frozen-ViT patch tokens of the RGB image, [N_patch, D_vit]."""
    return (FEATURES, "vit_rgb", cam)


def vit_depth(cam: str) -> tuple[str, str, str]:
    """Frozen-ViT patch tokens of the preprocessed depth image, [N_patch, D_vit]."""
    return (FEATURES, "vit_depth", cam)


def rgb_in(cam: str) -> tuple[str, str, str]:
    """Normalised RGB image fed to the ViT, float32 [3, H, W]."""
    return (FEATURES, "rgb_in", cam)


def depth_in(cam: str) -> tuple[str, str, str]:
    """Preprocessed depth (clip, scale, 3 channels, RGB normalisation), float32 [3, H, W]."""
    return (FEATURES, "depth_in", cam)


def rgb_tokens(cam: str) -> tuple[str, str, str]:
    """Proj_rgb output, [K, D]."""
    return (TOKENS, "rgb", cam)


def depth_tokens(cam: str) -> tuple[str, str, str]:
    """Proj_depth output from real depth, [K, D]."""
    return (TOKENS, "depth", cam)


def depth_pred_tokens(cam: str) -> tuple[str, str, str]:
    """DCM output: depth tokens predicted from RGB tokens, [K, D]."""
    return (TOKENS, "depth_pred", cam)


def depth_q_tokens(cam: str) -> tuple[str, str, str]:
    """Depth tokens after the Depth-Aware Codebook, [K, D]."""
    return (TOKENS, "depth_q", cam)


TEXT_TOKENS = (TOKENS, "text")  # [L, D_text]
TEXT_MASK = (TOKENS, "text_mask")  # bool [L]
VISUAL_TOKENS = (TOKENS, "visual")  # [M, D]: the tokens the fusion attends to
FUSED = (FEATURES, "fused")  # [D]: pooled fusion output per frame
POSE = (PRED, "pose")  # [6] in [-1, 1]
GRIPPER_LOGIT = (PRED, "gripper_logit")  # [1]

# --- appended by the modules/policies issue ---------------------------------------------------
VISUAL_MASK = (TOKENS, "visual_mask")  # bool [M]: False on tokens a modality dropout removed
MODALITY = (TOKENS, "modality")  # int64 []: 0 RGB only, 1 depth only, 2 RGB-D (modality dropout)
LM_HIDDEN = (FEATURES, "lm_hidden")  # [L, D]: the fusion's last hidden states over the text tokens
HEAD_IN = (FEATURES, "head_in")  # [D_in]: per-frame input of the LSTM head (fused [+ proprio])
PROPRIO_IN = (FEATURES, "proprio")  # [P_sel]: the proprio dims the head reads, normalised (head.proprio_*)
HISTORY = "history"
HISTORY_FEATURES = (HISTORY, "head_in")  # [T, D_in]: rolling window of head inputs, oldest first
HISTORY_LEN = (HISTORY, "len")  # int64 [1]: number of valid entries in the window
HISTORY_CHUNKS = (HISTORY, "chunks")  # [k, k, 7]: the chunks predicted 0..k-1 steps ago, entry 0 = this step's
HISTORY_AGE = (HISTORY, "age")  # int64 [1]: steps since the episode started (the chunk head's deployment)
# --- action chunks and normalisation (the chunk head) -------------------------------------------
ACTION_CHUNK = "action_chunk"  # float32 [k, 7]: the label of this step and the k-1 after it (same episode)
ACTION_CHUNK_MASK = "action_chunk_mask"  # bool [k]: False past the episode's end
POSE_NORM = (PRED, "pose_norm")  # the predicted pose in the normalised action space (training chain)
IS_INIT = "is_init"  # bool [1]: written by torchrl's InitTracker on reset


def codebook_index(cam: str) -> tuple[str, str, str]:
    """Index of the codeword chosen for each depth token, int64 [K]."""
    return (TOKENS, "code_index", cam)

# --- written by the codebook slot (batch-level scalars, broadcast over the batch dims) ----------
CODEBOOK = "codebook"
CODEBOOK_LOSS = (CODEBOOK, "loss_vq")  # float: the quantiser's loss of this call over all cameras' tokens
CODEBOOK_STATS = (CODEBOOK, "stats")  # nested: scalar statistics (DAC: perplexity, used_codes, dead_codes)
