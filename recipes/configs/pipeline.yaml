# The whole DI² sequence from the shipped pre-trained RGB policy, and the baselines on the same data.
# di2 train pipeline datasets=[DIR] out_dir=runs/di2 baselines=[rgb,rgbd,data_aug,mm_prompt,cmkd,crd]
variant: di2
datasets: []
init_from: shipped
use_cache: true
out_dir: runs/di2
window: {window: 12, stride: 6, val_fraction: 0.1}
warmup:   {steps: 1000, batch_size: 8, ckpt_every: 250, val_every: 250, optim: {name: adamw, lr: 1.0e-4}}
align:    {steps: 1000, batch_size: 8, ckpt_every: 250, val_every: 250, optim: {name: adamw, lr: 1.0e-4}}
codebook: {steps: 500, batch_size: 8, ckpt_every: 250, val_every: 250, optim: {name: adam, lr: 3.0e-4, warmup_steps: 0}}
finetune: {steps: 1000, batch_size: 8, ckpt_every: 250, val_every: 250, optim: {name: adamw, lr: 1.0e-4}}
baselines: []
baseline: null         # null: the DI² action-loss budget (warm-up + fine-tune steps)
