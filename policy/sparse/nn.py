"""nn.Module layers over SparseTensor: convolution, batch norm, ReLU, pooling."""

from __future__ import annotations

import math
from typing import Literal

import torch
from torch import nn

from policy.sparse import ops
from policy.sparse.spconv_backend import require_spconv, spconv_conv
from policy.sparse.tensor import SparseTensor

SparseBackend = Literal["plain", "spconv"]
SPARSE_BACKENDS: tuple[str, ...] = ("plain", "spconv")


def check_backend(backend: str) -> None:
    if backend not in SPARSE_BACKENDS:
        raise ValueError(f"unknown sparse backend {backend!r}; choose one of {SPARSE_BACKENDS}")
    if backend == "spconv":
        require_spconv()


class SparseConv3d(nn.Module):
    """MinkowskiConvolution equivalent: stride 1 is submanifold (keeps coordinates), stride > 1 downsamples.

    ``weight`` is (C_out, K, C_in), K = kernel_size**3 in ``kernel_offsets`` order (x-major; spconv's KRSC layout),
    so a dense ``nn.Conv3d`` weight ``w`` maps to it as ``w.permute(0, 2, 3, 4, 1).reshape(C_out, K, C_in)``.
    """

    def __init__(
        self,
        in_channels: int,
        out_channels: int,
        kernel_size: int = 3,
        stride: int = 1,
        dilation: int = 1,
        bias: bool = False,
        backend: SparseBackend = "plain",
        algorithm: ops.ConvAlgorithm = "auto",
    ):
        super().__init__()
        check_backend(backend)
        self.in_channels, self.out_channels = in_channels, out_channels
        self.kernel_size, self.stride, self.dilation = kernel_size, stride, dilation
        self.backend, self.algorithm = backend, algorithm
        self.weight = nn.Parameter(torch.empty(out_channels, kernel_size**3, in_channels))
        self.bias = nn.Parameter(torch.empty(out_channels)) if bias else None
        self.reset_parameters()

    def reset_parameters(self) -> None:
        # Uniform in +-1/sqrt(fan_in), fan_in = C_in * K (MinkowskiEngine's initialisation).
        bound = 1.0 / math.sqrt(self.in_channels * self.weight.shape[1])
        nn.init.uniform_(self.weight, -bound, bound)
        if self.bias is not None:
            nn.init.uniform_(self.bias, -bound, bound)

    def forward(self, x: SparseTensor) -> SparseTensor:
        if self.backend == "plain" or (self.kernel_size == 1 and self.stride == 1):
            return ops.sparse_conv3d(
                x,
                self.weight,
                self.bias,
                kernel_size=self.kernel_size,
                stride=self.stride,
                dilation=self.dilation,
                algorithm=self.algorithm,
            )
        if (
            x.feats.device.type == "cpu"
            and torch.is_grad_enabled()
            and (x.feats.requires_grad or self.weight.requires_grad)
        ):
            # spconv 2.3's CPU backward queries a CUDA stream and fails; say so before the backward pass does.
            raise RuntimeError(
                "spconv's backward pass needs CUDA; train on CPU with backend='plain' (spconv on CPU is inference-only)"
            )
        out_stride = ops.output_stride(x, self.stride)
        kmap = x.manager.kernel_map(x.stride, out_stride, self.kernel_size, self.dilation)
        submanifold = out_stride == x.stride and self.kernel_size % 2 == 1
        out = spconv_conv(x.feats, kmap, self.weight, submanifold=submanifold)
        if self.bias is not None:
            out = out + self.bias
        return SparseTensor(out, x.manager, out_stride)

    def extra_repr(self) -> str:
        return (
            f"{self.in_channels}, {self.out_channels}, kernel_size={self.kernel_size}, stride={self.stride}, "
            f"bias={self.bias is not None}, backend={self.backend}"
        )


class SparseBatchNorm(nn.Module):
    """BatchNorm1d over the feature rows (all voxels of the batch are the normalisation population)."""

    def __init__(self, num_channels: int, momentum: float = 0.1, eps: float = 1e-5):
        super().__init__()
        self.bn = nn.BatchNorm1d(num_channels, eps=eps, momentum=momentum)

    def forward(self, x: SparseTensor) -> SparseTensor:
        bn = self.bn
        if bn.training or bn.running_mean is None:
            return x.replace(bn(x.feats))
        # Inference: one fused multiply-add over contiguous rows (BatchNorm1d's kernel strides over channels).
        scale = bn.weight * torch.rsqrt(bn.running_var + bn.eps)
        shift = bn.bias - bn.running_mean * scale
        return x.replace(torch.addcmul(shift, x.feats, scale))


class SparseReLU(nn.Module):
    def forward(self, x: SparseTensor) -> SparseTensor:
        return x.replace(torch.relu(x.feats))


class SparsePool3d(nn.Module):
    """Sum / mean / max pooling with MinkowskiEngine output coordinates (sum = MinkowskiSumPooling)."""

    def __init__(self, kernel_size: int = 2, stride: int = 2, mode: Literal["sum", "mean", "max"] = "sum"):
        super().__init__()
        self.kernel_size, self.stride, self.mode = kernel_size, stride, mode

    def forward(self, x: SparseTensor) -> SparseTensor:
        return ops.sparse_pool3d(x, kernel_size=self.kernel_size, stride=self.stride, mode=self.mode)

    def extra_repr(self) -> str:
        return f"kernel_size={self.kernel_size}, stride={self.stride}, mode={self.mode}"


class SparseGlobalPool(nn.Module):
    """(B, C) per-sample mean / sum / max over all voxels."""

    def __init__(self, mode: Literal["mean", "sum", "max"] = "mean"):
        super().__init__()
        self.mode = mode

    def forward(self, x: SparseTensor) -> torch.Tensor:
        return ops.global_pool(x, self.mode)
