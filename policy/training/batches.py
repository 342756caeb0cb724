"""Glue between ``policy.data`` batches and the model's batch contract (``policy.models.batch``), and micro-batching.

``policy.data.collate`` already produces the contract's keys, dtypes and cloud layout ((sum N, 4) int32 coords with
the batch index first); it also carries bookkeeping keys (``pad_valid``, ``episode_index``, ``frame_index``) the
model does not read. ``model_batch`` keeps exactly the contract's keys and checks them, so a
change on either side fails here with a message instead of deep inside the model.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import torch

from policy.models import batch as contract

MODEL_KEYS = (
    contract.CLOUD_COORDS,
    contract.CLOUD_FEATS,
    contract.TACTILE,
    contract.OBS_NET_FORCE,
    contract.FUTURE_NET_FORCE,
    contract.ACTION,
    contract.CONTACT_LABEL,
    contract.ACTION_IS_PAD,
    contract.FUTURE_NET_FORCE_IS_PAD,
    contract.CLASSIFIER_IMAGE,
)
STACKED_KEYS = tuple(k for k in MODEL_KEYS if k not in (contract.CLOUD_COORDS, contract.CLOUD_FEATS))


def model_batch(batch: Mapping[str, Any]) -> dict[str, Any]:
    """A dataset batch -> the model's batch (contract keys only, validated)."""
    for key in (contract.CLOUD_COORDS, contract.CLOUD_FEATS):
        if key not in batch:
            raise KeyError(f"the data batch lacks {key!r}; build batches with policy.data.collate")
    coords, feats = batch[contract.CLOUD_COORDS], batch[contract.CLOUD_FEATS]
    if coords.dim() != 2 or coords.shape[1] != 4:
        raise ValueError(f"cloud_coords must be (sum N, 4) (batch, x, y, z); got {tuple(coords.shape)}")
    if coords.shape[0] != feats.shape[0]:
        raise ValueError(f"{coords.shape[0]} cloud coords but {feats.shape[0]} feature rows")
    out = {
        contract.CLOUD_COORDS: coords.to(torch.int32),
        contract.CLOUD_FEATS: feats.to(torch.float32),
        contract.BATCH_SIZE: contract.batch_size_of(batch),
    }
    for key in STACKED_KEYS:
        if key in batch:
            value = batch[key]
            out[key] = value.to(contract.stacked_dtype(key))
    return out


def split_batch(batch: Mapping[str, Any], parts: int) -> list[dict[str, Any]]:
    """Split a model batch into ``parts`` micro-batches, sample j going to micro-batch j % parts (the way
    DistributedSampler strides samples over ranks, so micro-batch m of one process holds what rank m would)."""
    if parts == 1:
        return [dict(batch)]
    b = contract.batch_size_of(batch)
    if b % parts:
        raise ValueError(f"a batch of {b} samples does not split into {parts} equal micro-batches")
    coords = batch[contract.CLOUD_COORDS]
    owner = coords[:, 0].long()
    out = []
    for m in range(parts):
        rows = (owner % parts) == m
        part_coords = coords[rows].clone()
        part_coords[:, 0] = torch.div(part_coords[:, 0], parts, rounding_mode="floor")
        micro = {
            contract.CLOUD_COORDS: part_coords,
            contract.CLOUD_FEATS: batch[contract.CLOUD_FEATS][rows],
            contract.BATCH_SIZE: b // parts,
        }
        for key in STACKED_KEYS:
            if key in batch:
                micro[key] = batch[key][m::parts]
        out.append(micro)
    return out
