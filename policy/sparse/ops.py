"""Functional sparse convolution and pooling on a SparseTensor (plain PyTorch; CPU and CUDA).

Two equivalent convolution algorithms:
- ``im2col``: gather each output's K neighbours into an (N_out, K * C_in) matrix (missing neighbours read a zero row)
  and do one matmul. Fastest on CPU and for small inputs, but the buffer grows with N_out * K * C_in.
- ``gather_scatter``: per kernel offset, gather the matching input rows, matmul by that offset's weight and
  index_add into the output. Memory scales with the number of actual pairs.
``auto`` picks im2col while the buffer stays under ``IM2COL_MAX_ELEMENTS``.
"""

from __future__ import annotations

from typing import Literal

import torch

from policy.sparse.fast_ops import linear
from policy.sparse.hashing import NOT_FOUND
from policy.sparse.tensor import KernelMap, SparseTensor

ConvAlgorithm = Literal["auto", "im2col", "gather_scatter"]
# 32 Mi elements (128 MiB in float32): beyond this the per-offset path's lower peak memory wins.
IM2COL_MAX_ELEMENTS = 1 << 25


def output_stride(x: SparseTensor, stride: int) -> int:
    if stride < 1:
        raise ValueError(f"stride must be >= 1, got {stride}")
    return x.stride * stride


def _im2col_conv(feats: torch.Tensor, kmap: KernelMap, weight: torch.Tensor) -> torch.Tensor:
    c_out, k, c_in = weight.shape
    padded = torch.cat([feats, feats.new_zeros(1, c_in)], dim=0)
    gathered = padded.index_select(0, kmap.padded_rows().reshape(-1)).reshape(kmap.num_outputs, k * c_in)
    return linear(gathered, weight.reshape(c_out, k * c_in))


def _gather_scatter_conv(feats: torch.Tensor, kmap: KernelMap, weight: torch.Tensor, same_coords: bool) -> torch.Tensor:
    c_out, k_total, _ = weight.shape
    center = k_total // 2
    # A stride-1 odd kernel's centre offset maps every row to itself: a plain matmul, no gather.
    if same_coords and k_total % 2 == 1:
        out = linear(feats, weight[:, center])
        skip = center
    else:
        out = feats.new_zeros(kmap.num_outputs, c_out)
        skip = -1
    for k in range(k_total):
        if k == skip:
            continue
        in_rows, out_rows = kmap.pairs(k)
        if in_rows.numel():
            out = out.index_add(0, out_rows, linear(feats.index_select(0, in_rows), weight[:, k]))
    return out


def sparse_conv3d(
    x: SparseTensor,
    weight: torch.Tensor,
    bias: torch.Tensor | None = None,
    *,
    kernel_size: int,
    stride: int = 1,
    dilation: int = 1,
    algorithm: ConvAlgorithm = "auto",
) -> SparseTensor:
    """Sparse 3D convolution; ``weight`` is (C_out, K, C_in), K = kernel_size**3 in kernel_offsets order."""
    k_volume = kernel_size**3
    if weight.dim() != 3 or weight.shape[1] != k_volume or weight.shape[2] != x.num_channels:
        raise ValueError(
            f"weight must be (C_out, {k_volume}, {x.num_channels}) for kernel {kernel_size} on {x.num_channels} "
            f"input channels; got {tuple(weight.shape)}"
        )
    out_stride = output_stride(x, stride)
    if kernel_size == 1 and stride == 1:
        out = linear(x.feats, weight[:, 0])
    else:
        kmap = x.manager.kernel_map(x.stride, out_stride, kernel_size, dilation)
        if algorithm == "auto":
            fits = kmap.num_outputs * k_volume * x.num_channels <= IM2COL_MAX_ELEMENTS
            algorithm = "im2col" if fits else "gather_scatter"
        if algorithm == "im2col":
            out = _im2col_conv(x.feats, kmap, weight)
        elif algorithm == "gather_scatter":
            out = _gather_scatter_conv(x.feats, kmap, weight, same_coords=out_stride == x.stride)
        else:
            raise ValueError(f"unknown convolution algorithm {algorithm!r}; use 'auto', 'im2col' or 'gather_scatter'")
    if bias is not None:
        out = out + bias
    return SparseTensor(out, x.manager, out_stride)


def sparse_pool3d(
    x: SparseTensor, *, kernel_size: int, stride: int, mode: Literal["sum", "mean", "max"] = "sum"
) -> SparseTensor:
    """Pooling over each output's kernel neighbourhood (MinkowskiSumPooling for mode='sum')."""
    out_stride = output_stride(x, stride)
    kmap = x.manager.kernel_map(x.stride, out_stride, kernel_size, 1)
    in_rows, out_rows = kmap.flat_pairs()
    n_out, channels = kmap.num_outputs, x.num_channels
    gathered = x.feats[in_rows]
    if mode == "max":
        out = x.feats.new_full((n_out, channels), float("-inf"))
        index = out_rows[:, None].expand(-1, channels)
        out = out.scatter_reduce(0, index, gathered, reduce="amax", include_self=True)
    else:
        out = x.feats.new_zeros(n_out, channels).index_add(0, out_rows, gathered)
        if mode == "mean":
            counts = (kmap.neighbours != NOT_FOUND).sum(dim=1).clamp(min=1)
            out = out / counts[:, None].to(out.dtype)
        elif mode != "sum":
            raise ValueError(f"unknown pooling mode {mode!r}; use 'sum', 'mean' or 'max'")
    return SparseTensor(out, x.manager, out_stride)


def global_pool(x: SparseTensor, mode: Literal["mean", "sum", "max"] = "mean") -> torch.Tensor:
    """(B, C) per-sample pooling over all voxels; an empty sample pools to zeros."""
    batch = x.batch_indices
    b, channels = x.batch_size, x.num_channels
    if mode == "max":
        out = x.feats.new_full((b, channels), float("-inf"))
        out = out.scatter_reduce(0, batch[:, None].expand(-1, channels), x.feats, reduce="amax", include_self=True)
        return torch.where(torch.isinf(out), torch.zeros_like(out), out)
    out = x.feats.new_zeros(b, channels).index_add(0, batch, x.feats)
    if mode == "mean":
        counts = torch.bincount(batch, minlength=b).clamp(min=1)
        return out / counts[:, None].to(out.dtype)
    if mode != "sum":
        raise ValueError(f"unknown pooling mode {mode!r}; use 'mean', 'sum' or 'max'")
    return out
