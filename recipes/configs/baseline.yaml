# Baselines, fine-tuned from the same pre-trained RGB policy on the same data and step budget as DI².
# di2 train baseline variant=rgb datasets=[DIR]      (also: di2 train rgbd|data_aug|mm_prompt|cmkd|crd ...)
# cmkd / crd need teacher_from=<warm-up run> (its trained depth branch is the frozen teacher)
stage: baseline
variant: rgb
datasets: []
init_from: shipped
teacher_from: ""
use_cache: true
out_dir: runs/baselines/rgb
window: {window: 12, stride: 6, val_fraction: 0.1}
train:
  steps: 2000
  batch_size: 8
  ckpt_every: 250
  val_every: 250
  val_batches: 4
  optim: {name: adamw, lr: 1.0e-4, weight_decay: 0.1, schedule: constant, warmup_steps: 50}
