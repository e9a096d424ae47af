# Stage 0: pre-train the RGB policy on the `base` suite (the shipped checkpoint's recipe; CPU size).
# di2 train pretrain datasets=[runs/data/base_64] out_dir=runs/pretrain
stage: pretrain
variant: rgb
datasets: []
init_from: ""          # a fresh model built from `model` below
use_cache: true        # the ViT is frozen: read its features from the dataset's cache
out_dir: runs/pretrain
window: {window: 12, stride: 6, val_fraction: 0.1}
model:
  width: 128
  vit: {image_size: 64, patch: 8, width: 128, depth: 4, heads: 4, freeze: true}
  perceiver: {layers: 2, latents: 16, heads: 4, dim_head: 32}
  fusion: {layers: 2, heads: 4, dim_head: 32}
  head: {hidden: 256, layers: 2, dropout: 0.1, use_proprio: true, window: 12}
  text: {kind: hashed, max_len: 16}
train:
  steps: 3000
  batch_size: 16
  ckpt_every: 250
  val_every: 250
  val_batches: 4
  optim: {name: adamw, lr: 3.0e-4, weight_decay: 0.1, schedule: cosine, warmup_steps: 100}
