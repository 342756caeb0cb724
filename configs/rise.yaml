# Paper row "RISE" (variant rise): point cloud only: sparse encoder -> readout -> U-Net action head.
# Full-size model and the released training recipe (POLICY.md: AdapTac/RISE train.py). Train with
#   adaptac-train --config configs/rise.yaml data.dataset_root=episodes/<task>
#   torchrun --nproc_per_node <GPUs> -m policy.train --config configs/rise.yaml data.dataset_root=...
model:
  variant: rise
  size: full
  # Net forces enter the model divided by this; null = from the data (largest net force x 1.1), so that the force
  # head's clipped range covers every force of the task. AdapTac's code fixes it at 5 N.
  net_force_scale_newton: null
data:
  dataset_root: episodes
  cache_dir: cache
  workspace: adaptac_l515  # AdapTac's L515 camera-frame crop; use `sim` for sim-rig episodes
  num_workers: 8  # per rank
  config:
    voxel_size_m: 0.005
# Per-rank batch; the global batch is batch_size x world size (AdapTac's config: 240, its launch script: 16).
batch_size: 16
epochs: 1000
optimizer:
  lr: 3.0e-4
  tactile_lr: 1.0e-5
  betas: [0.95, 0.999]
  weight_decay: 1.0e-6
schedule:
  warmup_steps: 1000
  min_lr_ratio: 0.0
grad_clip_value: 5.0
ema_enabled: false  # RISE / AdapTac train without EMA (their BatchNorm encoder); true averages BN statistics too
force_loss_schedule:  # AdapTac: force-loss weight 0 until 50 % of training, linear to 1 at 75 %
  start_fraction: 0.5
  full_fraction: 0.75
seed: 233
checkpoint_every: 5000
keep_checkpoints: 3
log_every: 50
plot_every: 1000
output_dir: runs/rise
device: auto
find_unused_parameters: true
