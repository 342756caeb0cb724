"""Coordinate hashing: integer voxel coordinates (batch, x, y, z) <-> one int64 key, and sorted-key lookup.

A key packs the batch index into the top bits and each spatial coordinate, shifted to be non-negative, into a
fixed-width field. Keys sort in (batch, x, y, z) lexicographic order, so a sorted key array doubles as a hash table
queried with ``torch.searchsorted``: no Python loops, identical on CPU and CUDA.
"""

from __future__ import annotations

import torch

# Field widths: 3 spatial fields of 17 bits and a 12-bit batch field fill the 63 non-sign bits of an int64.
SPATIAL_FIELD_BITS = 17
BATCH_FIELD_BITS = 63 - 3 * SPATIAL_FIELD_BITS
# Spatial values are stored as c + SPATIAL_FIELD_OFFSET, so a field holds [-2**16, 2**16).
SPATIAL_FIELD_OFFSET = 1 << (SPATIAL_FIELD_BITS - 1)
# Inputs are limited to half the field range so that kernel offsets and strided rounding never leave the field.
MAX_ABS_INPUT_COORDINATE = 1 << (SPATIAL_FIELD_BITS - 2)
MAX_BATCH_SIZE = 1 << BATCH_FIELD_BITS
_SPATIAL_MASK = (1 << SPATIAL_FIELD_BITS) - 1
NOT_FOUND = -1


def check_coordinates(coords: torch.Tensor) -> None:
    """Raise a clear error unless ``coords`` is an (N, 4) integer tensor of in-range (batch, x, y, z)."""
    if coords.dim() != 2 or coords.shape[1] != 4:
        raise ValueError(f"coordinates must have shape (N, 4) = (batch, x, y, z); got {tuple(coords.shape)}")
    if coords.dtype.is_floating_point or coords.dtype == torch.bool:
        raise TypeError(
            f"coordinates must be an integer tensor, got {coords.dtype}; voxelise points first (policy.sparse.voxelize)"
        )
    if coords.shape[0] == 0:
        return
    batch = coords[:, 0]
    if int(batch.min()) < 0 or int(batch.max()) >= MAX_BATCH_SIZE:
        raise ValueError(f"batch indices must lie in [0, {MAX_BATCH_SIZE}); split the batch")
    if int(coords[:, 1:].abs().max()) >= MAX_ABS_INPUT_COORDINATE:
        raise ValueError(
            f"voxel coordinates must satisfy |c| < {MAX_ABS_INPUT_COORDINATE}; crop the cloud to the workspace or "
            "use a larger voxel size"
        )


def encode(coords: torch.Tensor) -> torch.Tensor:
    """(..., 4) integer coordinates -> (...) int64 keys. Values must already be in range (see check_coordinates)."""
    c = coords.long()
    key = c[..., 0]
    for axis in (1, 2, 3):
        key = (key << SPATIAL_FIELD_BITS) | (c[..., axis] + SPATIAL_FIELD_OFFSET)
    return key


def decode(keys: torch.Tensor) -> torch.Tensor:
    """(...) int64 keys -> (..., 4) int32 coordinates (batch, x, y, z)."""
    fields = []
    k = keys
    for _ in range(3):
        fields.append((k & _SPATIAL_MASK) - SPATIAL_FIELD_OFFSET)
        k = k >> SPATIAL_FIELD_BITS
    fields.append(k)
    return torch.stack(fields[::-1], dim=-1).to(torch.int32)


class CoordinateIndex:
    """Lookup table from coordinates to row indices for one set of unique coordinates."""

    def __init__(self, coords: torch.Tensor, *, validate: bool = True):
        if validate:
            check_coordinates(coords)
        self.coords = coords.to(torch.int32)
        keys = encode(self.coords)
        self.sorted_keys, order = torch.sort(keys)
        # None marks rows already in key order (every set this package derives), saving a gather per lookup.
        is_sorted = bool(torch.equal(order, torch.arange(order.numel(), device=order.device)))
        self.order = None if is_sorted else order
        if self.sorted_keys.numel() > 1 and bool((self.sorted_keys[1:] == self.sorted_keys[:-1]).any()):
            raise ValueError(
                "duplicate voxel coordinates in one sample; merge points per voxel first (policy.sparse.voxelize)"
            )

    @classmethod
    def from_sorted_keys(cls, sorted_keys: torch.Tensor) -> "CoordinateIndex":
        """Build from strictly increasing keys (e.g. the output of torch.unique) without re-sorting."""
        index = cls.__new__(cls)
        index.sorted_keys = sorted_keys
        index.order = None
        index.coords = decode(sorted_keys)
        return index

    def __len__(self) -> int:
        return self.sorted_keys.numel()

    def lookup_keys(self, query_keys: torch.Tensor) -> torch.Tensor:
        """Row index of each query key, or NOT_FOUND (-1)."""
        n = self.sorted_keys.numel()
        if n == 0:
            return torch.full_like(query_keys, NOT_FOUND)
        pos = torch.searchsorted(self.sorted_keys, query_keys).clamp_(max=n - 1)
        found = self.sorted_keys[pos] == query_keys
        rows = pos if self.order is None else self.order[pos]
        return torch.where(found, rows, torch.full_like(rows, NOT_FOUND))

    def lookup(self, query_coords: torch.Tensor) -> torch.Tensor:
        """(..., 4) coordinates -> (...) row indices (int64), NOT_FOUND where absent."""
        return self.lookup_keys(encode(query_coords))
