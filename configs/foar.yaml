# Paper row "FoAR" (variant foar): + tactile gated by a contact classifier (its own network: FoAR's ResNet18 on the
#   224 x 224 RGB frame plus MLPs on the observed taxel forces and net force); contact labels from a per-task net-force threshold chosen from the data at the start of training
#   (Otsu's split of the force magnitudes; set model.overrides.contact_gating.force_threshold_newton to fix it), and
#   FoAR's evaluation-time switch to the contact buffer at p >= 0.9.
# Full-size model and the released training recipe (POLICY.md: AdapTac/RISE train.py). Train with
#   adaptac-train --config configs/foar.yaml data.dataset_root=episodes/<task>
#   torchrun --nproc_per_node <GPUs> -m policy.train --config configs/foar.yaml data.dataset_root=...
model:
  variant: foar
  size: full
  # Net forces enter the model divided by this; null = from the data (largest net force x 1.1), so that the force
  # head's clipped range covers every force of the task. AdapTac's code fixes it at 5 N.
  net_force_scale_newton: null
  # The tactile GAT starts 3DTacDex-pretrained: "auto" pretrains it on every episode of the dataset (failed and
  # unlabelled ones included; see tactile_pretraining) as the run's first step; or the path of an encoder from
  # `adaptac-collect pretrain-tactile`. null = random, which with tactile_lr 1e-5 stays nearly random (warned).
  tactile_pretrained: auto
  # FoAR's RGB ResNet18 starts from torchvision's ImageNet weights: the path of resnet18-f37072fd.pth (IMAGENET1K_V1,
  # https://download.pytorch.org/models/resnet18-f37072fd.pth). null = random weights (warned at the start).
  image_encoder_weights: null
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
tactile_pretraining:  # 3DTacDex's recipe (Adam 1e-3, batch 512); model.tactile_pretrained: auto runs it
  steps: 10000
  batch_size: 512
force_loss_schedule:  # AdapTac: force-loss weight 0 until 50 % of training, linear to 1 at 75 %
  start_fraction: 0.5
  full_fraction: 0.75
seed: 233
checkpoint_every: 5000
keep_checkpoints: 3
log_every: 50
plot_every: 1000
output_dir: runs/foar
device: auto
find_unused_parameters: true
