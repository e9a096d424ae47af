# Encoder pre-training: the shared ViT learnt by masked autoencoding on the `base` suite's RGB frames
# (recipes/encoder.py). Its ViT is the shipped policy's (recipes/configs/pretrain.yaml `model.vit`).
#   di2 train encoder datasets=[runs/data/base50] out_dir=runs/encoder
#   di2 train pretrain datasets=[runs/data/base50] model.vit.weights=runs/encoder/vit.safetensors
stage: encoder
datasets: []
out_dir: runs/encoder
vit: {image_size: 64, patch: 8, width: 64, depth: 2, heads: 2, freeze: false}
mae: {mask_ratio: 0.75, decoder_width: 64, decoder_depth: 1, decoder_heads: 2, norm_pix: true}
cameras: []            # every camera of the data
frame_stride: 2
random_shift: 4
val_fraction: 0.1      # = the policy's window.val_fraction / split_seed: the same held-out episodes
split_seed: 0
train:
  steps: 6000
  batch_size: 128
  ckpt_every: 500
  val_every: 500
  val_batches: 4
  log_every: 10
  optim: {name: adamw, lr: 1.0e-3, weight_decay: 0.05, betas: [0.9, 0.95], schedule: cosine, warmup_steps: 200}
