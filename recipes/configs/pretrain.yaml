# Stage 0: pre-train the RGB policy on the `base` suite — the recipe of the shipped checkpoint
# (di2_trl/assets/pretrained_rgb, session 21: its MODEL_CARD.md gives the datasets and the encoder), sized for a
# 2-core CPU (6,000 steps ≈ 11 min at 2 threads on the cached features):
#   di2 train pretrain 'datasets=[R/base50,R/base50_dart03]' model.vit.weights=R/mae/vit.safetensors out_dir=R/pre
# The weights it ships are the EMA average (train.ema_decay) under a cosine over 12,000 steps, stopped at 6,000
# (train.optim.cosine_steps: the rate ends at half its peak). The policy is there to be fine-tuned: RGB-RF from this
# recipe's draws made 38.8 % on the study's tasks against 27.4 % from the full cosine over 6,000 steps, at 39.6 %
# zero-shot on `base` against 31.9 % (MODEL_CARD.md, "Why this policy"; a cosine over 24,000 steps made 49.2 %
# zero-shot and 46.6 % RGB-RF over two draws, sessions 22-23: the next recipe to ship, after the #31 study).
# The DCM / codebook sizes below are not used here; the later stages inherit them from the checkpoint
# (the codebook: 512 codes, the paper's and the release's N).
stage: pretrain
variant: rgb
datasets: []
init_from: ""          # a fresh model built from `model` below
use_cache: true        # the ViT is frozen: its features come from the dataset's cache
out_dir: runs/pretrain
window: {window: 12, stride: 6, val_fraction: 0.1}
model:
  width: 64
  vit: {image_size: 64, patch: 8, width: 64, depth: 2, heads: 2, freeze: true}
  perceiver: {layers: 1, latents: 8, heads: 2, dim_head: 32}
  dcm: {layers: 1, heads: 2, dim_head: 32}
  codebook: {num_codes: 512}
  # trained from scratch: open tanh gates (Flamingo's closed ones starve the visual path, see
  # GatedCrossAttentionBlock); no proprioception, as in RoboFlamingo — with it the policy copied its
  # own motion and stalled next to the cube (0/10 against 2/10 without, docs/TRAINING.md)
  fusion: {layers: 1, heads: 2, dim_head: 32, gate_init: 1.0}
  head: {hidden: 128, layers: 1, dropout: 0.1, use_proprio: false, window: 12}
  text: {kind: hashed, max_len: 16}
train:
  steps: 6000
  batch_size: 16
  ckpt_every: 2000
  val_every: 2000
  val_batches: 4
  log_every: 10
  keep_checkpoints: 10
  ema_decay: 0.999
  optim: {name: adamw, lr: 3.0e-4, weight_decay: 0.1, decay: all, schedule: cosine, cosine_steps: 12000,
          warmup_steps: 50}
