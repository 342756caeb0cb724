# benchmarks/paper_tables.py --mode cpu: the training recipe of every row (model.variant is set per row). The tiny
# CPU recipe of configs/tiny_cpu.yaml (clean-action prediction, Adam beta1 0.9, constant LR, force loss from the
# start, 2 cm voxels, the sim camera's crop), the tactile encoder trained from scratch (no 3DTacDex pretraining:
# minutes on 2 cores). The paper's recipe is the full-size configs/<variant>.yaml (--mode gpu).
model:
  variant: ours
  size: tiny
  tactile_pretrained: null
  overrides:
    action_head:
      diffusion:
        prediction_type: sample
data:
  dataset_root: episodes
  cache_dir: cache
  workspace: sim
  num_workers: 0
  config:
    voxel_size_m: 0.02
batch_size: 8
steps: 2000
optimizer:
  lr: 1.0e-3
  tactile_lr: 1.0e-3
  betas: [0.9, 0.999]
schedule:
  warmup_steps: 20
  min_lr_ratio: 1.0
force_loss_schedule:
  start_fraction: 0.0
  full_fraction: 0.0
grad_clip_value: 5.0
ema_enabled: true
seed: 0
checkpoint_every: 500
log_every: 50
plot_every: 500
output_dir: runs/paper_cpu
device: cpu
find_unused_parameters: false
