"""CPU inference fast paths for the matrix products of batch-1 policy inference (used by the sparse convolutions
and the diffusion heads).

At batch 1 the diffusion heads multiply 10-20 rows by large weight matrices. On the CPUs measured here PyTorch's
default float32 GEMM (MKL) is 2-2.5x slower for such shapes than oneDNN's, and Conv1d falls back to a slow im2col
kernel. These layers keep the standard nn.Linear / nn.Conv1d parameters and state dicts and only change how the
product is computed, and only where it is safe: float32 on CPU with no gradient to record. Everywhere else (training,
CUDA) they are the stock modules. Results equal the stock modules within float32 rounding (tested).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn


def _probe_onednn_linear() -> bool:
    op = getattr(getattr(torch.ops, "mkldnn", None), "_linear_pointwise", None)
    if op is None or not torch.backends.mkldnn.is_available():
        return False
    try:
        x, w, b = torch.randn(3, 5), torch.randn(4, 5), torch.randn(4)
        return bool(torch.allclose(op(x, w, b, "none", [], ""), F.linear(x, w, b), atol=1e-5))
    except RuntimeError:
        return False


ONEDNN_LINEAR_AVAILABLE = _probe_onednn_linear()


def _fast_path(x: torch.Tensor, weight: torch.Tensor) -> bool:
    if not ONEDNN_LINEAR_AVAILABLE or x.device.type != "cpu" or x.dtype != torch.float32:
        return False
    return not (torch.is_grad_enabled() and (x.requires_grad or weight.requires_grad))


def linear(x: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor | None = None) -> torch.Tensor:
    """F.linear, through oneDNN for float32 CPU inference."""
    if not _fast_path(x, weight) or not weight.is_contiguous():
        return F.linear(x, weight, bias)
    rows = x.reshape(-1, x.shape[-1])
    if not rows.is_contiguous():
        rows = rows.contiguous()
    out = torch.ops.mkldnn._linear_pointwise(rows, weight, bias, "none", [], "")
    return out.view(*x.shape[:-1], weight.shape[0])


class Linear(nn.Linear):
    """nn.Linear with the CPU inference fast path."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return linear(x, self.weight, self.bias)


class Conv1d(nn.Conv1d):
    """nn.Conv1d (zero padding, no groups/dilation) computed as unfold + GEMM on the CPU inference fast path."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if not _fast_path(x, self.weight) or self.groups != 1 or self.dilation[0] != 1 or self.padding_mode != "zeros":
            return super().forward(x)
        (k,), (stride,), (pad,) = self.kernel_size, self.stride, self.padding
        if pad:
            x = F.pad(x, (pad, pad))
        cols = x.unfold(2, k, stride)  # (B, C, T_out, k)
        b, c, t_out, _ = cols.shape
        rows = cols.permute(0, 2, 1, 3).reshape(b * t_out, c * k)
        out = linear(rows, self.weight.reshape(self.out_channels, c * k), self.bias)
        return out.view(b, t_out, self.out_channels).transpose(1, 2)


class ConvTranspose1d(nn.ConvTranspose1d):
    """nn.ConvTranspose1d (no groups/dilation/output padding) as GEMM + overlap-add on the CPU inference fast path."""

    def forward(self, x: torch.Tensor, output_size=None) -> torch.Tensor:
        if (
            not _fast_path(x, self.weight)
            or output_size is not None
            or self.groups != 1
            or self.dilation[0] != 1
            or self.output_padding[0] != 0
        ):
            return super().forward(x, output_size)
        (k,), (stride,), (pad,) = self.kernel_size, self.stride, self.padding
        b, c, t = x.shape
        out_ch = self.out_channels
        # Each input step j writes W[:, :, kk] x_j to output position j * stride + kk (before cropping the padding).
        w = self.weight.permute(1, 2, 0).reshape(out_ch * k, c)  # rows (o, kk)
        contrib = linear(x.transpose(1, 2), w).view(b, t, out_ch, k)
        full = x.new_zeros(b, out_ch, (t - 1) * stride + k)
        positions = (torch.arange(t, device=x.device)[:, None] * stride + torch.arange(k, device=x.device)).reshape(-1)
        full.index_add_(2, positions, contrib.permute(0, 2, 1, 3).reshape(b, out_ch, t * k))
        out = full[:, :, pad : full.shape[2] - pad]
        if self.bias is not None:
            out = out + self.bias[:, None]
        return out
