"""Keep a DataLoader worker's freed heap memory instead of handing it back to the OS after every sample.

An augmented sample allocates and frees a few MB of numpy temporaries (keys, sort, gathers of ~30k points). glibc's
default policy returns the freed top of the heap to the OS once it exceeds its trim threshold (dynamically twice the
largest freed block, here well under 1 MB), so the next sample page-faults the same memory back in: ~500 minor
faults, about 0.6 ms of a 2.5 ms sample on the 2-core benchmark machine (issue 11, benchmarks/policy_data.py).
Raising the mmap and trim thresholds keeps that memory in the worker. What a worker keeps is bounded by its own
peak use, and only DataLoader workers (processes that exist to serve the dataset) are changed: the training process's
allocator is left as it is.
"""

from __future__ import annotations

import ctypes
import os

from torch.utils.data import get_worker_info

# glibc mallopt parameters (malloc.h).
_M_TRIM_THRESHOLD = -1
_M_MMAP_THRESHOLD = -3
# Blocks below this come from the heap, so they are reused rather than mapped and unmapped per sample (a 720p
# frame's per-point arrays are ~11 MB; an augmented 5 mm cloud's are under 1 MB). glibc caps it at 32 MiB on 64-bit.
MMAP_THRESHOLD_BYTES = 16 << 20
# Free memory at the top of the heap is returned to the OS only beyond this.
TRIM_THRESHOLD_BYTES = 64 << 20

_result_by_pid: dict[int, bool] = {}


def _glibc():
    """The running process's C library when it is glibc (its symbols are already loaded: no library search)."""
    try:
        libc = ctypes.CDLL(None)
    except (OSError, TypeError):  # Windows: no global symbol table to open
        return None
    return libc if hasattr(libc, "mallopt") and hasattr(libc, "gnu_get_libc_version") else None


def retain_freed_memory() -> bool:
    """Set this process's glibc thresholds (once per process); False where the C library is not glibc."""
    pid = os.getpid()
    if pid not in _result_by_pid:
        libc = _glibc()
        ok = libc is not None
        if ok:
            ok = libc.mallopt(_M_MMAP_THRESHOLD, MMAP_THRESHOLD_BYTES) == 1
            ok = libc.mallopt(_M_TRIM_THRESHOLD, TRIM_THRESHOLD_BYTES) == 1 and ok
        _result_by_pid[pid] = ok
    return _result_by_pid[pid]


def retain_freed_memory_in_worker() -> bool:
    """``retain_freed_memory`` inside a torch DataLoader worker; a no-op (False) in any other process."""
    if get_worker_info() is None:
        return False
    return retain_freed_memory()
