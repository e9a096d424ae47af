# Stage 0: pre-train the RGB policy on the `base` suite — the recipe of the shipped checkpoint
# (di2_trl/assets/pretrained_rgb), sized for a 2-core CPU.
#   di2 collect --suite base --demos 3 --size 64 --out runs/data/base_64
#   di2 train pretrain datasets=[runs/data/base_64] out_dir=runs/pretrain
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
  steps: 1000
  batch_size: 8
  ckpt_every: 100
  val_every: 100
  val_batches: 4
  log_every: 10
  optim: {name: adamw, lr: 3.0e-4, weight_decay: 0.1, schedule: constant, warmup_steps: 50}
