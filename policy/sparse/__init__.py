"""Sparse 3D convolution in plain PyTorch (MinkowskiEngine semantics), with an optional spconv compute backend.

A SparseTensor is integer voxel coordinates (N, 4) = (batch, x, y, z) plus features (N, C). Coordinates are hashed to
int64 keys and looked up with ``torch.searchsorted``; kernel maps (for each output voxel and kernel offset, the input
voxel it reads) are cached per coordinate set and stride in a CoordinateManager shared by every tensor derived from
one input. See ``tensor.py`` for the exact convolution semantics.
"""

from policy.sparse.hashing import CoordinateIndex, decode, encode
from policy.sparse.nn import (
    SPARSE_BACKENDS,
    SparseBatchNorm,
    SparseConv3d,
    SparseGlobalPool,
    SparsePool3d,
    SparseReLU,
)
from policy.sparse.ops import global_pool, sparse_conv3d, sparse_pool3d
from policy.sparse.spconv_backend import SPCONV_AVAILABLE
from policy.sparse.tensor import CoordinateManager, KernelMap, SparseTensor, kernel_offsets
from policy.sparse.voxelize import Voxels, batch_voxelize, sparse_collate, voxelize

__all__ = [
    "SPARSE_BACKENDS",
    "SPCONV_AVAILABLE",
    "CoordinateIndex",
    "CoordinateManager",
    "KernelMap",
    "SparseBatchNorm",
    "SparseConv3d",
    "SparseGlobalPool",
    "SparsePool3d",
    "SparseReLU",
    "SparseTensor",
    "Voxels",
    "batch_voxelize",
    "decode",
    "encode",
    "global_pool",
    "kernel_offsets",
    "sparse_collate",
    "sparse_conv3d",
    "sparse_pool3d",
    "voxelize",
]
