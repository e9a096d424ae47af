scale: small
out_dir: /work/runs/seeds3/seed1
tasks:
- object/red_can_in_basket
- spatial/bowl_behind_plate
- goal/open_drawer
- goal/red_cube_in_bowl
- long/open_drawer_push_can
demos: 20
trials: 20
size: 0
init_from: shipped
workers: 2
envs_per_worker: 4
batch_size: 16
warmup_steps: 600
align_steps: 600
codebook_steps: 300
finetune_steps: 600
lr: 0.0003
align_lr: 0.001
codebook_codes: 512
random_shift: {}
seed: 1
max_steps: null
videos: 2
analysis_episodes: 10
closed_loop_trials: 2
noise_tasks: 0
noise_trials: 10
noise_severities:
- 0.0
- 1.0
- 3.0
seeds: 1
methods:
- rgb
- di2
