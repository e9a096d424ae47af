stage: pretrain
variant: rgb
datasets:
- /work/runs/base50
- /work/runs/base50_dart03
window:
  window: 12
  stride: 6
  pad: 11
  include_last: true
  frame_skip: 1
  batch_size: 32
  val_fraction: 0.1
  split_seed: 0
  sample_seed: 0
  depth_preprocess: false
  depth_noise: 0.0
  instruction: true
  rgb_float: true
  depth: true
  prefetch: 0
  random_shift: {}
model:
  cameras:
  - front
  - wrist
  width: 64
  vit:
    image_size: 64
    patch: 8
    width: 64
    depth: 2
    heads: 2
    mlp_ratio: 4.0
    freeze: true
    weights: /work/runs/mae/vit.safetensors
    init_seed: 0
  preprocess:
    mean:
    - 0.48145466
    - 0.4578275
    - 0.40821073
    std:
    - 0.26862954
    - 0.26130258
    - 0.27577711
    depth_min: 0.01
    depth_max: 5.0
  text:
    kind: hashed
    max_len: 16
    vocab_size: 4096
    minilm_device: cpu
  perceiver:
    layers: 1
    latents: 8
    heads: 2
    dim_head: 32
    ff_mult: 4
  dcm:
    kind: null
    tokens: null
    layers: 1
    heads: 2
    dim_head: 32
    ff_mult: 4
    input: proj_rgb
    detach_input: true
  codebook:
    num_codes: 512
    distance: cosine
    decay: 0.99
    anchor: probrandom
    beta: 0.25
    reinit: true
    dead_threshold: 0.001
  fusion:
    layers: 1
    heads: 2
    dim_head: 32
    ff_mult: 4
    gate_init: 1.0
  head:
    hidden: 128
    layers: 1
    dropout: 0.1
    pool: max
    pool_queries: 1
    use_proprio: false
    proprio_dim: 15
    proprio_select: []
    proprio_normalize: false
    proprio_low: []
    proprio_high: []
    proprio_dropout: 0.0
    window: 12
    chunk: 8
    ensemble_m: 0.01
    execute: 0
    normalize: false
    pose_low: []
    pose_high: []
  dropout_p_rgb: 0.3
  dropout_p_depth: 0.3
  warmup_train_rgb_perceiver: true
  finetune_lm: false
  di2_train_depth: real
  components: {}
model_overrides: []
train:
  steps: 12000
  batch_size: 16
  ckpt_every: 2000
  keep_checkpoints: 10
  val_every: 2000
  val_batches: 4
  log_every: 10
  logger: csv
  seed: 0
  num_threads: 2
  deterministic: true
  device: auto
  precision: fp32
  optim:
    name: adamw
    lr: 0.0003
    weight_decay: 0.1
    decay: all
    betas:
    - 0.9
    - 0.999
    schedule: cosine
    min_lr_ratio: 0.0
    warmup_steps: 50
    grad_clip: 1.0
  ema_decay: 0.999
loss:
  pose_loss: huber
  gripper_weight: 0.01
  kd_weight: 1.0
  kd_camera_reduction: sum
  crd_weight: 1.0
  crd_temperature: 0.07
  crd_objective: nce
  crd_negatives: 4096
  crd_momentum: 0.5
  crd_dim: 128
init_from: ''
teacher_from: ''
use_cache: true
cache_batch_size: 64
out_dir: /work/runs/s20_long
