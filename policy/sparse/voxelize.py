"""Points -> unique voxels, and batching of per-sample voxel sets into one SparseTensor."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal, Sequence

import torch

from policy.sparse.hashing import MAX_ABS_INPUT_COORDINATE, decode, encode
from policy.sparse.tensor import SparseTensor

Rounding = Literal["floor", "trunc"]


@dataclass
class Voxels:
    coords: torch.Tensor  # (M, 3) int32 voxel indices, unique, in (x, y, z) lexicographic order
    feats: torch.Tensor  # (M, C) mean of the features of the points in each voxel
    inverse: torch.Tensor  # (N,) int64 voxel row of each input point
    counts: torch.Tensor  # (M,) int64 points per voxel


def voxelize(
    points: torch.Tensor,
    feats: torch.Tensor | None,
    voxel_size: float,
    rounding: Rounding = "floor",
) -> Voxels:
    """Quantise (N, 3) points (metres) to voxels of ``voxel_size`` and average ``feats`` (default: the points) per voxel.

    ``rounding='floor'`` gives equal-size cells everywhere. ``'trunc'`` reproduces RISE's int cast, where the cells
    either side of 0 merge into one of double width; use it only to match RISE-trained data exactly.
    """
    if points.dim() != 2 or points.shape[1] != 3:
        raise ValueError(f"points must have shape (N, 3); got {tuple(points.shape)}")
    if voxel_size <= 0:
        raise ValueError(f"voxel_size must be positive, got {voxel_size}")
    if feats is None:
        feats = points
    if feats.shape[0] != points.shape[0]:
        raise ValueError(f"{points.shape[0]} points but {feats.shape[0]} feature rows")
    if not torch.isfinite(points).all():
        raise ValueError("points contain NaN or inf; drop invalid depth pixels before voxelising")
    scaled = points / voxel_size
    if rounding == "floor":
        grid = torch.floor(scaled)
    elif rounding == "trunc":
        grid = torch.trunc(scaled)
    else:
        raise ValueError(f"unknown rounding {rounding!r}; use 'floor' or 'trunc'")
    if points.shape[0] and float(grid.abs().max()) >= MAX_ABS_INPUT_COORDINATE:
        raise ValueError(
            f"a point lies {float(grid.abs().max()):.0f} voxels from the origin (limit {MAX_ABS_INPUT_COORDINATE}); "
            "crop the cloud to the workspace or use a larger voxel size"
        )
    grid = grid.long()
    with_batch = torch.cat([torch.zeros_like(grid[:, :1]), grid], dim=1)
    keys, inverse, counts = torch.unique(encode(with_batch), return_inverse=True, return_counts=True)
    summed = feats.new_zeros(keys.numel(), feats.shape[1]).index_add(0, inverse, feats)
    mean = summed / counts[:, None].to(feats.dtype)
    return Voxels(coords=decode(keys)[:, 1:], feats=mean, inverse=inverse, counts=counts)


def sparse_collate(
    coords_list: Sequence[torch.Tensor], feats_list: Sequence[torch.Tensor]
) -> tuple[torch.Tensor, torch.Tensor]:
    """Per-sample (N_i, 3) integer coords and (N_i, C) feats -> batched (sum N_i, 4) coords and (sum N_i, C) feats."""
    if len(coords_list) != len(feats_list):
        raise ValueError(f"{len(coords_list)} coordinate arrays but {len(feats_list)} feature arrays")
    if not coords_list:
        raise ValueError("cannot collate an empty batch")
    batched = []
    for b, (coords, feats) in enumerate(zip(coords_list, feats_list)):
        if coords.dim() != 2 or coords.shape[1] != 3:
            raise ValueError(f"sample {b}: coords must have shape (N, 3); got {tuple(coords.shape)}")
        if feats.shape[0] != coords.shape[0]:
            raise ValueError(f"sample {b}: {coords.shape[0]} coords but {feats.shape[0]} feature rows")
        column = torch.full((coords.shape[0], 1), b, dtype=torch.int32, device=coords.device)
        batched.append(torch.cat([column, coords.to(torch.int32)], dim=1))
    return torch.cat(batched, dim=0), torch.cat(list(feats_list), dim=0)


def batch_voxelize(
    points_list: Sequence[torch.Tensor],
    feats_list: Sequence[torch.Tensor | None],
    voxel_size: float,
    rounding: Rounding = "floor",
) -> SparseTensor:
    """Voxelise each cloud and batch them into a stride-1 SparseTensor."""
    voxels = [voxelize(p, f, voxel_size, rounding) for p, f in zip(points_list, feats_list, strict=True)]
    coords, feats = sparse_collate([v.coords for v in voxels], [v.feats for v in voxels])
    return SparseTensor.from_coords(coords, feats, batch_size=len(voxels))
