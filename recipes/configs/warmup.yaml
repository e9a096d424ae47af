# Stage 1: RGB + real depth from the pre-trained RGB policy; new depth perceiver (ViT frozen, cached).
# di2 train warmup datasets=[DIR] [key=value ...]
stage: warmup
variant: di2
datasets: []
init_from: shipped
use_cache: true
out_dir: runs/di2/warmup
# the codebook is born here (the pre-trained RGB policy has none): N = 512 codes, the paper's and the release's
model_overrides: [codebook.num_codes=512]
window: {window: 12, stride: 6, val_fraction: 0.1}
train:
  steps: 1000
  batch_size: 8
  ckpt_every: 250
  val_every: 250
  val_batches: 4
  optim: {name: adamw, lr: 1.0e-4, weight_decay: 0.1, schedule: constant, warmup_steps: 50}
