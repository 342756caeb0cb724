"""Slots for RGB frames in memory two processes share: a memfd (anonymous, Linux) that both map.

The memory has no name, so nothing can be left behind: the kernel frees it once the last process holding the file
descriptor or a mapping has exited, killed or not. One slot holds one frame; every slot has the size of the frames
being sent (resized when the image size changes)."""

from __future__ import annotations

import mmap
import os

import numpy as np

MEMFD_NAME = "adaptac-tracker-frames"  # shown in /proc/<pid>/fd and maps; no file anywhere


def memfd_supported() -> bool:
    return hasattr(os, "memfd_create")


class FrameRing:
    """`slots` frames in the memfd `fd`; `create` makes a new one (the side that sends frames), `FrameRing(fd, ...)`
    maps one received from the other side. Frames are uint8 (H, W, 3)."""

    def __init__(self, fd: int, slots: int):
        if slots < 1:
            raise ValueError(f"a frame ring needs at least one slot, got {slots}")
        self.fd, self.slots = fd, slots
        self.slot_bytes = 0
        self._map: mmap.mmap | None = None

    @classmethod
    def create(cls, slots: int) -> FrameRing:
        if not memfd_supported():
            raise RuntimeError("sharing frames with the MediaPipe tracker process needs os.memfd_create (Linux); "
                               "set mediapipe.process.enabled: false to track in this process")
        return cls(os.memfd_create(MEMFD_NAME, os.MFD_CLOEXEC), slots)

    def resize(self, slot_bytes: int) -> None:
        """The sender: every slot `slot_bytes` long from now (no slot may be in use by the other side)."""
        os.ftruncate(self.fd, slot_bytes * self.slots)
        self.map(slot_bytes)

    def map(self, slot_bytes: int) -> None:
        """Map the memory as slots of `slot_bytes` (the receiver, once told the sender resized it)."""
        self._unmap()
        self.slot_bytes = slot_bytes
        self._map = mmap.mmap(self.fd, slot_bytes * self.slots)

    def view(self, slot: int, shape: tuple[int, int, int]) -> np.ndarray:
        """Slot `slot` as a uint8 frame of `shape` (no copy: drop it before the ring is resized or closed)."""
        nbytes = int(np.prod(shape))
        if self._map is None or nbytes != self.slot_bytes or not 0 <= slot < self.slots:
            raise ValueError(f"frame ring: no slot {slot} of {nbytes} bytes (slots: {self.slots} of "
                             f"{self.slot_bytes} bytes)")
        return np.ndarray(shape, dtype=np.uint8, buffer=self._map, offset=slot * self.slot_bytes)

    def write(self, slot: int, image: np.ndarray) -> None:
        np.copyto(self.view(slot, image.shape), image)

    def _unmap(self) -> None:
        if self._map is not None:
            self._map.close()
            self._map = None
        self.slot_bytes = 0

    def close(self) -> None:
        self._unmap()
        if self.fd >= 0:
            os.close(self.fd)
            self.fd = -1
