"""The batch contract between the dataset and the models: key names, per-sample shapes, collation.

One sample (a dict; numpy arrays or tensors):

================== ======================== =====================================================================
key                shape                    content
================== ======================== =====================================================================
cloud_coords       (N, 3) int               unique voxel indices (x, y, z) of the cropped cloud (``voxelize``)
cloud_feats        (N, C) float             per-voxel features: xyz in metres (C=3) or xyz + normalised rgb (C=6)
tactile            (120, 12) float          canonical taxel features, pads in ``tactile_layout`` order
obs_net_force      (3,) float, newtons      observed net force in the camera frame
future_net_force   (H_f, 3) float, newtons  net force of the next H_f frames (training only)
action             (H_a, 25) float          normalised action chunk (training only)
action_is_pad      (H_a,) bool, optional    action frames past the episode end (left out of the action loss)
future_net_force_is_pad (H_f,) bool, opt.   future force frames past the end or without a valid reading (left out
                                            of the force loss and of FoAR's contact labels)
contact_label      () bool, optional        FoAR contact label; derived from the forces when absent
classifier_image   (3, S, S) uint8, FoAR    the camera's RGB frame resized to S x S (``PolicyConfig.
                                            classifier_image_size``; FoAR: 224) for the classifier's ResNet18, which
                                            scales it to [0, 1] and applies ImageNet's mean/std; only FoAR's samples
================== ======================== =====================================================================

The taxel graph is fixed (4-neighbour grid per pad) and lives in the model, so samples do not carry it.
``collate`` stacks samples into a batch: clouds are concatenated with a batch column -> ``cloud_coords`` (sum N, 4).
"""

from __future__ import annotations

from typing import Any, Mapping, Sequence

import numpy as np
import torch

from policy.sparse import SparseTensor, sparse_collate

CLOUD_COORDS = "cloud_coords"
CLOUD_FEATS = "cloud_feats"
TACTILE = "tactile"
OBS_NET_FORCE = "obs_net_force"
FUTURE_NET_FORCE = "future_net_force"
ACTION = "action"
CONTACT_LABEL = "contact_label"
ACTION_IS_PAD = "action_is_pad"
FUTURE_NET_FORCE_IS_PAD = "future_net_force_is_pad"
CLASSIFIER_IMAGE = "classifier_image"
BATCH_SIZE = "batch_size"

BOOL_KEYS = (CONTACT_LABEL, ACTION_IS_PAD, FUTURE_NET_FORCE_IS_PAD)
UINT8_KEYS = (CLASSIFIER_IMAGE,)  # stays uint8 on the wire (4x smaller); the model converts it
_STACKED_KEYS = (TACTILE, OBS_NET_FORCE, FUTURE_NET_FORCE, ACTION, *BOOL_KEYS, *UINT8_KEYS)


def stacked_dtype(key: str) -> torch.dtype:
    """The dtype of a stacked key in a batch."""
    if key in BOOL_KEYS:
        return torch.bool
    return torch.uint8 if key in UINT8_KEYS else torch.float32


def _as_tensor(value: Any, dtype: torch.dtype | None = None) -> torch.Tensor:
    if isinstance(value, np.ndarray):
        value = torch.from_numpy(np.ascontiguousarray(value))
    elif not isinstance(value, torch.Tensor):
        value = torch.as_tensor(value)
    return value if dtype is None else value.to(dtype)


def collate(samples: Sequence[Mapping[str, Any]]) -> dict[str, Any]:
    """Samples (see module docstring) -> one batch dict of tensors (+ ``batch_size``)."""
    if not samples:
        raise ValueError("cannot collate an empty list of samples")
    missing = [k for k in (CLOUD_COORDS, CLOUD_FEATS) if k not in samples[0]]
    if missing:
        raise KeyError(f"samples lack {missing}; every sample needs cloud_coords and cloud_feats")
    coords, feats = sparse_collate(
        [_as_tensor(s[CLOUD_COORDS], torch.int32) for s in samples],
        [_as_tensor(s[CLOUD_FEATS], torch.float32) for s in samples],
    )
    batch: dict[str, Any] = {CLOUD_COORDS: coords, CLOUD_FEATS: feats, BATCH_SIZE: len(samples)}
    for key in _STACKED_KEYS:
        present = [key in s for s in samples]
        if not any(present):
            continue
        if not all(present):
            raise KeyError(f"key {key!r} is present in some samples but not all")
        batch[key] = torch.stack([_as_tensor(s[key], stacked_dtype(key)) for s in samples])
    return batch


def to_device(batch: Mapping[str, Any], device: torch.device | str) -> dict[str, Any]:
    return {k: v.to(device, non_blocking=True) if isinstance(v, torch.Tensor) else v for k, v in batch.items()}


def batch_size_of(batch: Mapping[str, Any]) -> int:
    if BATCH_SIZE in batch:
        return int(batch[BATCH_SIZE])
    for key in (OBS_NET_FORCE, TACTILE, ACTION):
        if key in batch:
            return int(batch[key].shape[0])
    coords = batch[CLOUD_COORDS]
    return int(coords[:, 0].max()) + 1


def cloud_of(batch: Mapping[str, Any]) -> SparseTensor:
    """The batched stride-1 SparseTensor of a batch (a fresh coordinate manager per call)."""
    for key in (CLOUD_COORDS, CLOUD_FEATS):
        if key not in batch:
            raise KeyError(f"batch lacks {key!r}; build batches with policy.models.batch.collate")
    return SparseTensor.from_coords(batch[CLOUD_COORDS], batch[CLOUD_FEATS], batch_size=batch_size_of(batch))
