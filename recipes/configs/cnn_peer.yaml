# The peer on the same data (issue 34 item 7): what a user would pick instead of a frozen-ViT policy — a small CNN
# (di2_trl/modules/cnn.py, the vit slot's `cnn`) trained end to end from scratch with the policy, on images with a
# ±4 px random shift, and the chunk head (k = 8, L1 pose loss, ACT's temporal ensembling at deployment). Everything
# else is the shipped recipe's: recipes/configs/pretrain.yaml's model sizes, budget and optimiser (6,000 steps ×
# 16 windows, AdamW decaying every parameter, cosine, EMA 0.999), with the cosine over its own 6,000 steps as the
# policy it was measured against (d212dbc5…, shipped in sessions 19-20) — see di2_trl/assets/pretrained_rgb/MODEL_CARD.md.
#   di2 train pretrain --config recipes/configs/cnn_peer.yaml datasets=[R/base50] out_dir=R/cnn_peer
#   di2 eval R/cnn_peer/model --suite base --trials 10 --workers 2 --envs-per-worker 4 --out R/eval_cnn_peer
# robomimic's spatial-softmax form instead: model.components.vit.form=spatial_softmax (32 keypoint tokens).
# The later stages start from its checkpoint as from the shipped one (init_from=R/cnn_peer/model): they freeze the
# CNN (model.vit.freeze becomes true) and cache its features of RGB and of the 3-channel depth image.
stage: pretrain
variant: rgb
datasets: []
init_from: ""          # a fresh model built from `model` below: the CNN starts from its seeded random init
use_cache: false       # the CNN trains: every step encodes the images (no feature cache)
out_dir: runs/cnn_peer
window: {window: 12, stride: 6, val_fraction: 0.1, random_shift: {front: 4, wrist: 4}}
model:
  width: 64
  # every key of the CNN given, so that each can be overridden (model.components.vit.widths=[16,32], ...)
  components:
    head: chunk
    vit: {target: cnn, form: resnet, widths: [32, 64], blocks: 2, stem_stride: 4, groups: 8, keypoints: 32,
          temperature: 1.0}
  # the CNN reads image_size, width (its tokens' width: what the perceiver reads), freeze and init_seed; patch,
  # depth, heads and mlp_ratio are the ViT's and unused here
  vit: {image_size: 64, patch: 8, width: 64, depth: 2, heads: 2, freeze: false}
  perceiver: {layers: 1, latents: 8, heads: 2, dim_head: 32}
  dcm: {layers: 1, heads: 2, dim_head: 32}
  codebook: {num_codes: 512}
  fusion: {layers: 1, heads: 2, dim_head: 32, gate_init: 1.0}
  head: {hidden: 128, layers: 1, dropout: 0.1, use_proprio: false, window: 12, chunk: 8, ensemble_m: 0.01}
  text: {kind: hashed, max_len: 16}
loss: {pose_loss: l1}
train:
  steps: 6000
  batch_size: 16
  ckpt_every: 2000
  val_every: 2000
  val_batches: 4
  log_every: 10
  keep_checkpoints: 10
  ema_decay: 0.999
  optim: {name: adamw, lr: 3.0e-4, weight_decay: 0.1, decay: all, schedule: cosine, warmup_steps: 50}
