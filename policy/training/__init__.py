"""Training of the AdapTac policy (``adaptac-train``): config, keyed randomness, resumable sampling, checkpoints,
metrics and the DDP-ready loop.

- ``config``: ``TrainConfig`` (YAML/TOML + overrides) and the model / data configs it implies
- ``trainer``: ``Trainer`` / ``train`` (AdamW, warmup + cosine, clipping, NaN guard, EMA, checkpoints, resume)
- ``seeding``: every random draw keyed by (seed, step, shard) or (seed, epoch, sample), so resume is exact and a
  step does not depend on how the global batch is split over ranks or micro-batches
- ``sampling``: ``ResumableDistributedSampler`` and ``KeyedDataset``
- ``checkpoint``, ``metrics``, ``schedule``, ``distributed``, ``batches`` (dataset batch -> model batch)
"""

from policy.training.config import TrainConfig, build_data_config, build_policy_config, load_train_config
from policy.training.trainer import Trainer, TrainingDiverged, TrainResult, train

__all__ = [
    "TrainConfig",
    "TrainResult",
    "Trainer",
    "TrainingDiverged",
    "build_data_config",
    "build_policy_config",
    "load_train_config",
    "train",
]
