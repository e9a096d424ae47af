# Stage 2: the DCM only, MSE to the stop-gradient depth tokens. Start from the warm-up run.
# di2 train align datasets=[DIR] [key=value ...]
stage: align
variant: di2
datasets: []
init_from: runs/di2/warmup
use_cache: true
out_dir: runs/di2/align
window: {window: 12, stride: 6, val_fraction: 0.1}
train:
  steps: 1000
  batch_size: 8
  ckpt_every: 250
  val_every: 250
  val_batches: 4
  # lr 1e-3: what the small study ran (docs/RESULTS.md) and the quickstart runs; the paper scale states 1e-4
  optim: {name: adamw, lr: 1.0e-3, weight_decay: 0.1, schedule: constant, warmup_steps: 50}
