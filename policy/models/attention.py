"""Batch-first multi-head attention with nn.MultiheadAttention's parameters, on the CPU inference fast path.

nn.MultiheadAttention computes its projections with the default GEMM on every call; at batch 1 that is most of the
readout transformer's time. This module has the same parameters and state-dict keys (``in_proj_weight``,
``in_proj_bias``, ``out_proj``), the same initialisation and the same results, and computes the projections
through ``fast_ops``' packed weights where that path applies (float32 CPU inference).
"""

from __future__ import annotations

import functools

import torch
import torch.nn.functional as F
from torch import nn

from policy.sparse import fast_ops


def _rows_of(weight: torch.Tensor, start: int, stop: int) -> torch.Tensor:
    return weight[start:stop]


class MultiheadAttention(nn.Module):
    """softmax(q k^T / sqrt(d_h)) v per head, then the output projection. Inputs (B, L, D); returns (B, L_q, D)."""

    def __init__(self, dim: int, heads: int, dropout: float = 0.0):
        super().__init__()
        if dim % heads:
            raise ValueError(f"attention dim {dim} must be divisible by heads {heads}")
        self.dim, self.heads, self.dropout = dim, heads, dropout
        self.in_proj_weight = nn.Parameter(torch.empty(3 * dim, dim))
        self.in_proj_bias = nn.Parameter(torch.zeros(3 * dim))
        self.out_proj = fast_ops.Linear(dim, dim)
        nn.init.xavier_uniform_(self.in_proj_weight)
        nn.init.zeros_(self.out_proj.bias)
        # Packed (query), (key), (value) and (query+key) row blocks of in_proj_weight.
        self._packed = {
            name: fast_ops.PackedWeightCache(functools.partial(_rows_of, start=a * dim, stop=b * dim))
            for name, (a, b) in {"q": (0, 1), "k": (1, 2), "v": (2, 3), "qk": (0, 2)}.items()
        }

    def _project(self, x: torch.Tensor, name: str, start: int, stop: int) -> torch.Tensor:
        w, b = self.in_proj_weight, self.in_proj_bias[start * self.dim : stop * self.dim]
        if fast_ops.packed_path(x, w[start * self.dim : stop * self.dim]):
            return fast_ops.packed_linear(x, w, b, self._packed[name], (stop - start) * self.dim)
        return F.linear(x, w[start * self.dim : stop * self.dim], b)

    def _split(self, x: torch.Tensor) -> torch.Tensor:
        b, n, d = x.shape
        return x.view(b, n, self.heads, d // self.heads).transpose(1, 2)

    def forward(
        self,
        query: torch.Tensor,
        key: torch.Tensor,
        value: torch.Tensor,
        key_padding_mask: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """key_padding_mask (B, L_k): True marks padded keys (nn.MultiheadAttention's convention)."""
        if query is key:
            q, k = self._project(query, "qk", 0, 2).chunk(2, dim=-1)
        else:
            q, k = self._project(query, "q", 0, 1), self._project(key, "k", 1, 2)
        v = self._project(value, "v", 2, 3)
        mask = None if key_padding_mask is None else ~key_padding_mask[:, None, None, :]
        p = self.dropout if self.training else 0.0
        out = F.scaled_dot_product_attention(
            self._split(q), self._split(k), self._split(v), attn_mask=mask, dropout_p=p
        )
        b, h, n, hd = out.shape
        return self.out_proj(out.transpose(1, 2).reshape(b, n, h * hd))
