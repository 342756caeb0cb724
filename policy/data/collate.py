"""Samples -> one training batch: clouds concatenated with a leading batch column, every other key stacked.

In a DataLoader worker the batch is written straight into a recycled shared-memory slot (``shared_batches``), so it
reaches the training process without torch's per-batch shared-memory allocation and copy; elsewhere it is a dict of
ordinary tensors. Either way the training process gets the same dict.
"""

from __future__ import annotations

import numpy as np
import torch

from policy.data import shared_batches

CLOUD_COORDS = "cloud_coords"
CLOUD_FEATS = "cloud_feats"
CONCATENATED_KEYS = (CLOUD_COORDS, CLOUD_FEATS)
BATCH_SIZE = "batch_size"


def _batch_arrays(samples) -> list[tuple[str, np.dtype, tuple[int, ...]]]:
    total = sum(len(s[CLOUD_COORDS]) for s in samples)
    first = samples[0]
    feats = np.asarray(first[CLOUD_FEATS])
    arrays = [(CLOUD_COORDS, np.dtype(np.int32), (total, 4)), (CLOUD_FEATS, feats.dtype, (total, *feats.shape[1:]))]
    for key in first:
        if key not in CONCATENATED_KEYS:
            value = np.asarray(first[key])
            arrays.append((key, value.dtype, (len(samples), *value.shape)))
    return arrays


def _fill(samples, out: dict[str, np.ndarray]) -> None:
    sizes = [len(s[CLOUD_COORDS]) for s in samples]
    coords = out[CLOUD_COORDS]
    coords[:, 0] = np.repeat(np.arange(len(samples), dtype=np.int32), sizes)
    # Column by column into the (N, 4) rows: a (N, 3) block copy runs numpy's inner loop 3 elements at a time
    # (0.30 -> 0.17 ms per sample of ~31k voxels, measured), and no concatenated intermediate is built.
    start = 0
    for sample, size in zip(samples, sizes):
        block = sample[CLOUD_COORDS]
        for axis in range(3):
            coords[start:start + size, axis + 1] = block[:, axis]
        start += size
    np.concatenate([s[CLOUD_FEATS] for s in samples], out=out[CLOUD_FEATS])
    for key, array in out.items():
        if key not in CONCATENATED_KEYS:
            np.stack([np.asarray(s[key]) for s in samples], out=array)


def collate(samples):
    """Samples -> {cloud_coords (sum N, 4) int32 = (b, x, y, z), cloud_feats (sum N, C), every other key stacked,
    batch_size} as tensors (in a DataLoader worker: a ``shared_batches.PooledBatch`` that unpickles to that dict)."""
    if not samples:
        raise ValueError("cannot collate an empty list of samples")
    specs, nbytes = shared_batches.layout(_batch_arrays(samples))
    extras = {BATCH_SIZE: len(samples)}
    leased = shared_batches.lease(nbytes)
    if leased is not None:
        pool, slot = leased
        batch = shared_batches.PooledBatch(pool, slot, specs, extras)
        _fill(samples, batch.arrays())
        return batch
    out = {spec.key: np.empty(spec.shape, np.dtype(spec.dtype)) for spec in specs}
    _fill(samples, out)
    return {**{key: torch.from_numpy(array) for key, array in out.items()}, **extras}
