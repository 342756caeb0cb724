# A tiny AdapTac ("ours", tiny widths) that trains on a 2-core CPU in about a minute on sim-rig episodes:
#   adaptac-collect record --rig sim --duration 5.2 --out episodes --task pick      (two or more times)
#   adaptac-train --config configs/tiny_cpu.yaml data.dataset_root=episodes/pick
#   adaptac-collect run-policy --rig sim --checkpoint runs/tiny_cpu/checkpoints/last.pt --duration 10
# It departs from the paper recipe (configs/ours.yaml) where a short CPU run needs it; measured on two 6 s scripted
# sim episodes (58 samples), with the paper recipe the tiny model does not beat the constant-mean action predictor
# within 1000 steps; with these settings it explains 80-90 % of that predictor's error after 1000 (test_policy_e2e):
# - the action head predicts the clean action (x0, "sample") instead of the noise (RISE: epsilon);
# - Adam beta1 0.9 (RISE: 0.95), a constant learning rate after warmup (RISE: cosine to 0);
# - the force loss is weighted from the start (AdapTac: 0 until 50 % of training, full at 75 %);
# - 2 cm voxels (the sim scene has ~30k voxels at 5 mm, ~2.5k at 2 cm) and the sim camera's workspace crop;
# - a short tactile pretraining step (300 steps) and the tactile encoder trained at the policy's rate.
# Like the paper configs it uses the paper's fusion equations, the data-derived force scale and the pretraining step.
model:
  variant: ours
  size: tiny
  tactile_pretrained: auto  # null: a random encoder (trained at tactile_lr below)
  net_force_scale_newton: null
  overrides:
    action_head:
      diffusion:
        prediction_type: sample
data:
  dataset_root: episodes
  cache_dir: cache
  workspace: sim
  num_workers: 0  # on 2 cores the cache is fast enough in-process (policy.data serves > 300 samples/s)
  config:
    voxel_size_m: 0.02
batch_size: 8
steps: 1000
optimizer:
  lr: 1.0e-3
  tactile_lr: 1.0e-3  # a short pretraining: fine-tune the encoder at the policy's rate
  betas: [0.9, 0.999]
schedule:
  warmup_steps: 20
  min_lr_ratio: 1.0
force_loss_schedule:
  start_fraction: 0.0
  full_fraction: 0.0
grad_clip_value: 5.0
ema_enabled: true  # averages the BatchNorm statistics with the weights (policy.models.ema)
tactile_pretraining:
  steps: 300
  batch_size: 64
  eval_every: 50
seed: 233
checkpoint_every: 250
log_every: 10
plot_every: 250
output_dir: runs/tiny_cpu
device: cpu
find_unused_parameters: false
