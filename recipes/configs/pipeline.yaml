# The whole DI² sequence from the shipped pre-trained RGB policy, and the baselines on the same data.
# di2 train pipeline datasets=[DIR] out_dir=runs/di2 baselines=[rgb,rgbd,data_aug,mm_prompt,cmkd,crd]
variant: di2
datasets: []
init_from: shipped
use_cache: true
out_dir: runs/di2
window: {window: 12, stride: 6, val_fraction: 0.1}
# each stage trains as its own config says (recipes/configs/<stage>.yaml); here only what the pipeline changes
warmup: {}
align: {}
codebook: {steps: 500}   # half of codebook.yaml's 1000: the pipeline's budget for the codebook
finetune: {}
baselines: []
baseline: null         # null: the DI² action-loss budget (warm-up + fine-tune steps)
