"""Batches that go from a DataLoader worker to the training process through recycled shared memory.

torch sends every tensor a worker returns through fresh shared memory: a new shared file per tensor, its pages
faulted in and zeroed by the kernel, the batch copied there, and the pages freed again once the training process
drops the batch. For an augmented 5 mm cloud batch (16 x ~31k voxels, ~16 MB) that was ~0.5 ms of worker CPU per
sample, a quarter of building the sample itself (issue 11, ``benchmarks/policy_data.py``); fresh shared pages cost
about 10x what reused private ones do.

Here each worker owns a few slots in one anonymous shared-memory file (``memfd``), and ``collate`` writes a batch's
arrays straight into a free slot. The training process maps the file once per worker and gets tensors that view the
slot, so after the first batches nothing is faulted, zeroed or copied. A slot is free again only when every tensor
and view of its batch is gone: the arrays carry a finalizer that clears the slot's flag in the file's header. A batch
that finds no free slot (the consumer keeps batches) or does not fit goes the usual way, so nothing waits and nothing
in use is overwritten. Outside a DataLoader worker, or where ``os.memfd_create`` does not exist, nothing changes.
"""

from __future__ import annotations

import collections
import mmap
import os
import threading
import uuid
import warnings
import weakref
from dataclasses import dataclass
from multiprocessing.reduction import DupFd

import numpy as np
import torch
from torch.utils.data import get_worker_info

SLOTS_PER_WORKER = 4  # the DataLoader's prefetch (2 per worker) + the batch in use + the one being replaced
SLOT_HEADROOM = 1.5  # a slot holds this many times the batch that sized it: cloud sizes vary from batch to batch
ALIGNMENT = 64  # every array starts on a cache line (and satisfies any dtype's alignment)


def _round_up(n: int, to: int) -> int:
    return -(-n // to) * to


@dataclass(frozen=True)
class ArraySpec:
    """Where one array of a batch lies in its slot."""

    key: str
    dtype: str
    shape: tuple[int, ...]
    offset: int  # bytes from the slot's start

    @property
    def nbytes(self) -> int:
        return int(np.prod(self.shape, dtype=np.int64)) * np.dtype(self.dtype).itemsize


def layout(arrays: list[tuple[str, np.dtype, tuple[int, ...]]]) -> tuple[list[ArraySpec], int]:
    """(key, dtype, shape) of each array -> their places in a slot and the bytes the slot needs."""
    specs, offset = [], 0
    for key, dtype, shape in arrays:
        spec = ArraySpec(key, np.dtype(dtype).str, tuple(int(s) for s in shape), offset)
        specs.append(spec)
        offset = _round_up(offset + spec.nbytes, ALIGNMENT)
    return specs, max(offset, ALIGNMENT)


class SlotPool:
    """A worker's slots: one memfd, a header of one flag byte per slot (1 = the training process holds it)."""

    def __init__(self, slot_bytes: int, slots: int = SLOTS_PER_WORKER):
        self.slot_bytes = _round_up(slot_bytes, mmap.PAGESIZE)
        self.slots = slots
        self.header_bytes = _round_up(slots, mmap.PAGESIZE)
        self.size = self.header_bytes + slots * self.slot_bytes
        self.token = uuid.uuid4().hex  # names this file in the training process's table of mapped pools
        self.fd = os.memfd_create("adaptac-batches", os.MFD_CLOEXEC)
        os.ftruncate(self.fd, self.size)
        self.mapping = mmap.mmap(self.fd, self.size)
        self.flags = np.frombuffer(self.mapping, np.uint8, slots, 0)

    def acquire(self) -> int | None:
        """A free slot, now marked held; None when every slot is held."""
        free = np.flatnonzero(self.flags == 0)
        if not len(free):
            return None
        slot = int(free[0])
        self.flags[slot] = 1
        return slot

    def slot_offset(self, slot: int) -> int:
        return self.header_bytes + slot * self.slot_bytes

    def view(self, slot: int, spec: ArraySpec) -> np.ndarray:
        start = self.slot_offset(slot) + spec.offset
        return np.frombuffer(self.mapping, np.dtype(spec.dtype), int(np.prod(spec.shape, dtype=np.int64)),
                             start).reshape(spec.shape)


class PooledBatch:
    """A batch written into a slot, as a worker returns it; unpickled in the training process as a dict of tensors
    that view the slot (``_rebuild``)."""

    def __init__(self, pool: SlotPool, slot: int, specs: list[ArraySpec], extras: dict):
        self.pool, self.slot, self.specs, self.extras = pool, slot, specs, extras

    def arrays(self) -> dict[str, np.ndarray]:
        return {spec.key: self.pool.view(self.slot, spec) for spec in self.specs}

    def __reduce__(self):
        pool = self.pool
        return _rebuild, (DupFd(pool.fd), pool.token, pool.size, pool.slots, pool.slot_offset(self.slot),
                          pool.slot_bytes, self.slot, self.specs, self.extras)


_pool_lock = threading.Lock()
_pool: dict[int, SlotPool | None] = {}  # by worker pid (a forked worker must not use its parent's pool); None: failed


def lease(specs_bytes: int) -> tuple[SlotPool, int] | None:
    """In a DataLoader worker on Linux: (pool, slot) with room for ``specs_bytes``; None elsewhere or when every
    slot is held. A batch larger than the slots replaces the pool by a larger one (the old file lives on in the
    training process while its batches do)."""
    if get_worker_info() is None or not hasattr(os, "memfd_create"):
        return None
    pid = os.getpid()
    with _pool_lock:
        if pid in _pool and _pool[pid] is None:
            return None
        pool = _pool.get(pid)
        if pool is None or specs_bytes > pool.slot_bytes:
            try:
                pool = _pool[pid] = SlotPool(int(specs_bytes * SLOT_HEADROOM))
            except OSError as exc:  # no memfd (sandbox), no fds or memory left: batches go torch's usual way
                warnings.warn(f"shared batch slots unavailable in DataLoader worker {pid} ({exc}); batches are "
                              "copied into fresh shared memory instead (slower, same data)", RuntimeWarning)
                _pool[pid] = None
                return None
        slot = pool.acquire()
    return None if slot is None else (pool, slot)


# ---- the training process ------------------------------------------------------------------------------------------
_mapped: weakref.WeakValueDictionary[str, mmap.mmap] = weakref.WeakValueDictionary()
# The pools of the last few batches stay mapped even when the consumer drops every batch before the next arrives
# (else each batch would map its pool again and fault its pages in); a gone worker's pool drops out of it.
_recent: collections.deque[mmap.mmap] = collections.deque(maxlen=2 * SLOTS_PER_WORKER)
received_slots: list[tuple[str, int]] = []  # (pool token, slot) of recent batches, for tests and diagnostics
_RECEIVED_KEPT = 64


def _release(flags: np.ndarray, slot: int) -> None:
    flags[slot] = 0


def _rebuild(dup, token: str, size: int, slots: int, slot_offset: int, slot_bytes: int, slot: int,
             specs: list[ArraySpec], extras: dict) -> dict:
    fd = dup.detach()  # always taken, so the worker's copy of the descriptor is not kept waiting for us
    try:
        mapping = _mapped.get(token)
        if mapping is None:
            mapping = mmap.mmap(fd, size)
            _mapped[token] = mapping
    finally:
        os.close(fd)
    _recent.append(mapping)
    flags = np.frombuffer(mapping, np.uint8, slots, 0)
    region = np.frombuffer(mapping, np.uint8, slot_bytes, slot_offset)
    # Every array below is a view of `region` (numpy keeps `region` as their base), and torch keeps the array it
    # was given alive as long as any tensor or view of it lives: when the last goes, the slot is free again.
    weakref.finalize(region, _release, flags, slot)
    batch = dict(extras)
    for spec in specs:
        array = region[spec.offset:spec.offset + spec.nbytes].view(np.dtype(spec.dtype)).reshape(spec.shape)
        batch[spec.key] = torch.from_numpy(array)
    received_slots.append((token, slot))
    del received_slots[:-_RECEIVED_KEPT]
    return batch
