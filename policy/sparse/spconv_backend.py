"""Optional spconv 2.x compute backend.

Coordinates and kernel maps still come from this package (MinkowskiEngine semantics, which spconv's own strided
convolution does not share: spconv emits every output site its kernel reaches). spconv only runs the
gather-GEMM-scatter on our pair lists through its native kernels, so both backends give the same outputs within float
tolerance and share one weight layout. Install with ``pip install spconv`` (CPU) or ``spconv-cu12x`` (CUDA).
"""

from __future__ import annotations

import functools
import importlib.util

import torch

from policy.sparse.tensor import KernelMap

# Guarded: spconv is an optional accelerator, imported (slowly: it loads its C++ runtime) only when first used.
SPCONV_AVAILABLE = importlib.util.find_spec("spconv") is not None
_CACHE_KEY = "spconv_native_pairs"


@functools.cache
def _spconv():
    import spconv.pytorch.functional as functional
    from spconv.core import ConvAlgo

    return functional, ConvAlgo


def require_spconv() -> None:
    if not SPCONV_AVAILABLE:
        raise RuntimeError(
            "sparse backend 'spconv' requested but spconv is not installed; `pip install spconv` (CPU) or "
            "`pip install spconv-cu126` (CUDA 12.6), or use backend='plain'"
        )
    try:
        _spconv()
    except ImportError as error:
        raise RuntimeError(
            f"spconv is installed but fails to import ({error}); reinstall it or use backend='plain'"
        ) from error


def _native_pairs(kmap: KernelMap) -> tuple[torch.Tensor, torch.Tensor]:
    """spconv's Native pair table: (2, K, max_pairs) int32 (row 0 inputs, row 1 outputs, -1 padded) and counts (K,)."""
    if _CACHE_KEY not in kmap.backend_cache:
        k_volume = kmap.kernel_volume
        per_offset = [kmap.pairs(k) for k in range(k_volume)]
        counts = torch.tensor([p[0].numel() for p in per_offset], dtype=torch.int32)
        width = max(int(counts.max()), 1)
        table = torch.full((2, k_volume, width), -1, dtype=torch.int32, device=kmap.neighbours.device)
        for k, (in_rows, out_rows) in enumerate(per_offset):
            table[0, k, : in_rows.numel()] = in_rows.to(torch.int32)
            table[1, k, : out_rows.numel()] = out_rows.to(torch.int32)
        kmap.backend_cache[_CACHE_KEY] = (table, counts.to(kmap.neighbours.device))
    return kmap.backend_cache[_CACHE_KEY]


def spconv_conv(feats: torch.Tensor, kmap: KernelMap, weight: torch.Tensor, *, submanifold: bool) -> torch.Tensor:
    """Convolution over ``kmap`` with spconv's native kernels; ``weight`` is (C_out, K, C_in) (spconv's KRSC)."""
    require_spconv()
    table, counts = _native_pairs(kmap)
    filters = weight.contiguous()
    feats = feats.contiguous()
    functional, algo = _spconv()
    if submanifold:
        return functional.indice_subm_conv(feats, filters, table, counts, kmap.num_outputs, algo.Native)
    return functional.indice_conv(feats, filters, table, counts, kmap.num_outputs, algo.Native)
