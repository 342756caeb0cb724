"""CPU inference fast paths for the matrix products of batch-1 policy inference (used by the sparse convolutions
and the diffusion heads).

At batch 1 the diffusion heads multiply 10-20 rows by large weight matrices, 20 times per control step, so their
cost is reading the weights. On the CPUs measured here PyTorch's default float32 GEMM (MKL) is 2-2.5x slower for
such shapes than oneDNN's, Conv1d falls back to a slow im2col kernel, and oneDNN reads a plain row-major weight
~1.8x slower than one already reordered into its blocked layout. So the head layers (``Linear``, ``Conv1d``,
``ConvTranspose1d``) compute their products through oneDNN with the weight reordered once and cached
(``PackedWeightCache``), re-packed whenever the parameter changes (optimiser step, ``load_state_dict``, EMA update),
with ReLU/GELU fused into the product where a layer asks (``Linear.forward_activated``). Layers with weights under
``PACKED_MIN_WEIGHT_ELEMENTS`` keep the stock GEMM, which is faster there. ``disabled()`` turns all of it off.

These layers keep the standard nn.Linear / nn.Conv1d parameters and state dicts and only change how the product is
computed, and only where it is safe: float32 on CPU with no gradient to record. Everywhere else (training, CUDA)
they are the stock modules. Results equal the stock modules within float32 rounding (tested).
"""

from __future__ import annotations

import contextlib
import weakref
from collections.abc import Callable

import torch
import torch.nn.functional as F
from torch import nn

# oneDNN's reorder takes the expected number of rows as a layout hint; the heads multiply 10-40 rows.
PACKING_ROWS_HINT = 16
# Smallest weight (elements) worth the packed path: at 10-20 rows the two break even at 256 x 256 on the CPUs measured.
PACKED_MIN_WEIGHT_ELEMENTS = 256 * 256


def _probe_operands() -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Small fixed operands for the import-time probes (no draw from the global RNG)."""
    return torch.linspace(-1, 1, 15).view(3, 5), torch.linspace(-2, 1, 20).view(4, 5), torch.linspace(-1, 2, 4)


def _probe_onednn_linear() -> bool:
    op = getattr(getattr(torch.ops, "mkldnn", None), "_linear_pointwise", None)
    if op is None or not torch.backends.mkldnn.is_available():
        return False
    try:
        x, w, b = _probe_operands()
        return bool(torch.allclose(op(x, w, b, "none", [], ""), F.linear(x, w, b), atol=1e-5))
    except RuntimeError:
        return False


def _probe_onednn_packing() -> bool:
    if not ONEDNN_LINEAR_AVAILABLE or not hasattr(torch.ops.mkldnn, "_reorder_linear_weight"):
        return False
    try:
        x, w, b = _probe_operands()
        packed = torch.ops.mkldnn._reorder_linear_weight(w, PACKING_ROWS_HINT)
        out = torch.ops.mkldnn._linear_pointwise(x, packed, b, "none", [], "")
        return bool(torch.allclose(out, F.linear(x, w, b), atol=1e-5))
    except RuntimeError:
        return False


ONEDNN_LINEAR_AVAILABLE = _probe_onednn_linear()
ONEDNN_PACKING_AVAILABLE = _probe_onednn_packing()

# Activations oneDNN applies inside the product (a "post-op"): (oneDNN attribute, algorithm, reference).
_FUSED_ACTIVATIONS = {"relu": ("relu", "", F.relu), "gelu": ("gelu", "none", F.gelu)}  # gelu "none" = exact erf


def _probe_fused(activation: str) -> bool:
    if not ONEDNN_PACKING_AVAILABLE:
        return False
    attr, algorithm, reference = _FUSED_ACTIVATIONS[activation]
    try:
        x, w, b = _probe_operands()
        packed = torch.ops.mkldnn._reorder_linear_weight(w, PACKING_ROWS_HINT)
        out = torch.ops.mkldnn._linear_pointwise(x, packed, b, attr, [], algorithm)
        return bool(torch.allclose(out, reference(F.linear(x, w, b)), atol=1e-5))
    except RuntimeError:
        return False


FUSED_ACTIVATIONS_AVAILABLE = {name: _probe_fused(name) for name in _FUSED_ACTIVATIONS}


_enabled = True


@contextlib.contextmanager
def disabled():
    """Run the stock PyTorch kernels instead of the fast paths (process-wide; for benchmarks and comparisons)."""
    global _enabled
    previous, _enabled = _enabled, False
    try:
        yield
    finally:
        _enabled = previous


def fast_path(x: torch.Tensor, weight: torch.Tensor) -> bool:
    """True where the oneDNN path applies: enabled, float32 on CPU, no gradient to record."""
    if not (_enabled and ONEDNN_LINEAR_AVAILABLE) or x.device.type != "cpu" or x.dtype != torch.float32:
        return False
    return not (torch.is_grad_enabled() and (x.requires_grad or weight.requires_grad))


def packed_path(x: torch.Tensor, weight: torch.Tensor) -> bool:
    """True where a head layer should use its packed weight: the fast path applies and the weight is large enough
    for oneDNN's fixed per-call cost (~15-20 us here) to pay off; below that the stock GEMM is faster."""
    return weight.numel() >= PACKED_MIN_WEIGHT_ELEMENTS and fast_path(x, weight)


def _rows(x: torch.Tensor) -> torch.Tensor:
    rows = x.reshape(-1, x.shape[-1])
    return rows if rows.is_contiguous() else rows.contiguous()


def linear(x: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor | None = None) -> torch.Tensor:
    """F.linear, through oneDNN for float32 CPU inference (``weight`` plain, as stored)."""
    if not fast_path(x, weight) or not weight.is_contiguous():
        return F.linear(x, weight, bias)
    out = torch.ops.mkldnn._linear_pointwise(_rows(x), weight, bias, "none", [], "")
    return out.view(*x.shape[:-1], weight.shape[0])


class PackedWeightCache:
    """A layer's weight as a (out, in) matrix in oneDNN's blocked layout, rebuilt when the parameter changes.

    Validity is the parameter object itself, its storage and its in-place version counter, which every optimiser
    step, ``copy_`` in ``load_state_dict`` and EMA update advances (a parameter replaced, or given new ``.data``,
    is a different object or storage). Not part of the state dict, and dropped on pickling/deepcopy (it is an opaque
    oneDNN tensor)."""

    def __init__(self, as_matrix: Callable[[torch.Tensor], torch.Tensor]):
        self.as_matrix = as_matrix
        self._weight: weakref.ref | None = None
        self._key: tuple[int, int] | None = None
        self._packed: torch.Tensor | None = None

    def get(self, weight: torch.Tensor) -> torch.Tensor:
        key = (weight.data_ptr(), weight._version)
        if self._packed is None or self._key != key or self._weight is None or self._weight() is not weight:
            with torch.inference_mode(False), torch.no_grad():
                matrix = self.as_matrix(weight.detach()).contiguous()
                self._packed = torch.ops.mkldnn._reorder_linear_weight(matrix, PACKING_ROWS_HINT)
            self._weight, self._key = weakref.ref(weight), key
        return self._packed

    def __getstate__(self):
        return {"as_matrix": self.as_matrix, "_weight": None, "_key": None, "_packed": None}


def packed_linear(
    x: torch.Tensor,
    weight: torch.Tensor,
    bias: torch.Tensor | None,
    cache: PackedWeightCache,
    out_features: int,
    activation: str | None = None,
) -> torch.Tensor:
    """activation(x (..., in) @ as_matrix(weight).T + bias) for the fast path (the caller checks ``fast_path``),
    through the cached packed weight with the activation fused where oneDNN can; plain oneDNN without packing or
    for a weight created under inference_mode (it has no version counter to tell when it changes)."""
    fused = activation is None or FUSED_ACTIVATIONS_AVAILABLE[activation]
    if not ONEDNN_PACKING_AVAILABLE or weight.is_inference() or not fused:
        out = linear(x, cache.as_matrix(weight).contiguous(), bias)
        return out if activation is None else _FUSED_ACTIVATIONS[activation][2](out)
    attr, algorithm = ("none", "") if activation is None else _FUSED_ACTIVATIONS[activation][:2]
    out = torch.ops.mkldnn._linear_pointwise(_rows(x), cache.get(weight), bias, attr, [], algorithm)
    return out.view(*x.shape[:-1], out_features)


def _identity(weight: torch.Tensor) -> torch.Tensor:
    return weight


def _conv_matrix(weight: torch.Tensor) -> torch.Tensor:
    return weight.reshape(weight.shape[0], -1)  # (out, in * k), rows of unfolded input are (in, k)


def _transposed_conv_matrix(weight: torch.Tensor) -> torch.Tensor:
    return weight.permute(1, 2, 0).reshape(weight.shape[1] * weight.shape[2], weight.shape[0])  # rows (o, kk)


class Linear(nn.Linear):
    """nn.Linear with the CPU inference fast path (packed weight)."""

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        self.packed = PackedWeightCache(_identity)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if not packed_path(x, self.weight):
            return F.linear(x, self.weight, self.bias)
        return packed_linear(x, self.weight, self.bias, self.packed, self.out_features)

    def forward_activated(self, x: torch.Tensor, activation: str) -> torch.Tensor:
        """``activation``("relu" or "gelu" (exact)) of the product, fused into it on the fast path."""
        if not packed_path(x, self.weight):
            return _FUSED_ACTIVATIONS[activation][2](F.linear(x, self.weight, self.bias))
        return packed_linear(x, self.weight, self.bias, self.packed, self.out_features, activation)


class Conv1d(nn.Conv1d):
    """nn.Conv1d (zero padding, no groups/dilation) computed as unfold + GEMM on the CPU inference fast path."""

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        self.packed = PackedWeightCache(_conv_matrix)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if not packed_path(x, self.weight) or self.groups != 1 or self.dilation[0] != 1 or self.padding_mode != "zeros":
            return super().forward(x)
        (k,), (stride,), (pad,) = self.kernel_size, self.stride, self.padding
        if pad:
            x = F.pad(x, (pad, pad))
        cols = x.unfold(2, k, stride)  # (B, C, T_out, k)
        b, c, t_out, _ = cols.shape
        rows = cols.permute(0, 2, 1, 3).reshape(b * t_out, c * k)
        out = packed_linear(rows, self.weight, self.bias, self.packed, self.out_channels)
        return out.view(b, t_out, self.out_channels).transpose(1, 2)


class ConvTranspose1d(nn.ConvTranspose1d):
    """nn.ConvTranspose1d (no groups/dilation/output padding) as GEMM + overlap-add on the CPU inference fast path."""

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        self.packed = PackedWeightCache(_transposed_conv_matrix)

    def forward(self, x: torch.Tensor, output_size=None) -> torch.Tensor:
        if (
            not packed_path(x, self.weight)
            or output_size is not None
            or self.groups != 1
            or self.dilation[0] != 1
            or self.output_padding[0] != 0
        ):
            return super().forward(x, output_size)
        (k,), (stride,), (pad,) = self.kernel_size, self.stride, self.padding
        b, _, t = x.shape
        out_ch = self.out_channels
        # Each input step j writes W[:, :, kk] x_j to output position j * stride + kk (before cropping the padding).
        contrib = packed_linear(x.transpose(1, 2), self.weight, None, self.packed, out_ch * k).view(b, t, out_ch, k)
        full = x.new_zeros(b, out_ch, (t - 1) * stride + k)
        positions = (torch.arange(t, device=x.device)[:, None] * stride + torch.arange(k, device=x.device)).reshape(-1)
        full.index_add_(2, positions, contrib.permute(0, 2, 1, 3).reshape(b, out_ch, t * k))
        out = full[:, :, pad : full.shape[2] - pad]
        if self.bias is not None:
            out = out + self.bias[:, None]
        return out


def feed_forward(ff: nn.Sequential, x: torch.Tensor, activation: str) -> torch.Tensor:
    """A transformer FFN ``Sequential(Linear, activation, Dropout, Linear)`` (first/last ``fast_ops.Linear``); in eval
    the dropout is skipped and the activation fused into the first product."""
    if ff.training:
        return ff(x)
    return ff[3](ff[0].forward_activated(x, activation))
