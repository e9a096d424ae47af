# Stage 3: the codebook only (depth branch frozen), with CVQ re-initialisation; Adam lr 3e-4.
# di2 train codebook datasets=[DIR] [key=value ...]
stage: codebook
variant: di2
datasets: []
init_from: runs/di2/align
use_cache: true
out_dir: runs/di2/codebook
window: {window: 12, stride: 6, val_fraction: 0.1}
train:
  steps: 1000
  batch_size: 8
  ckpt_every: 250
  val_every: 250
  val_batches: 4
  optim: {name: adam, lr: 3.0e-4, schedule: constant, warmup_steps: 0}
