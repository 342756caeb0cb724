"""The newest reading of each pad, turned into TactileFrames in a SampleBuffer (shared by both generations).

A pad is valid in a frame when its newest reading is at most `stale_after_s` old (or, for GEN3, when it was
updated by the push that emitted the frame). The first `end()` wins: readers drain the frames emitted before it,
then get DeviceDisconnected with its reason; frames emitted after it (e.g. by a second, still-working port) are
discarded, so a sensor that lost part of its pads ends instead of streaming on half-blind.
"""

from __future__ import annotations

import threading
from collections.abc import Sequence

import numpy as np

from adaptac_collect.devices.base import TactileFrame
from adaptac_collect.devices.paxini.zero_offset import ZERO_OFFSET_SHAPE, apply_zero_offset
from adaptac_collect.devices.sample_buffer import SampleBuffer
from retarget.tactile_layout import NUM_PADS


class TactileFrameAssembler:
    def __init__(self, device_name: str, stale_after_s: float, queue_size: int, zero_offset: np.ndarray | None):
        self._stale_ns = int(stale_after_s * 1e9)
        self._zero_offset = zero_offset
        self._forces = np.zeros(ZERO_OFFSET_SHAPE, dtype=np.float32)
        self._times = np.full(NUM_PADS, -1, dtype=np.int64)
        self._lock = threading.Lock()  # ports update pads from their own threads
        self.frames = SampleBuffer(queue_size, device_name, timeout_hint="is the board streaming?")

    def update(self, pad: int, forces: np.ndarray, host_time_ns: int) -> None:
        if self._zero_offset is not None:
            forces = apply_zero_offset(forces, self._zero_offset[pad])
        with self._lock:
            self._forces[pad] = forces
            self._times[pad] = host_time_ns

    def emit(self, host_time_ns: int, only_pads: Sequence[int] | None = None) -> None:
        with self._lock:
            fresh = (self._times >= 0) & (host_time_ns - self._times <= self._stale_ns)
            if only_pads is not None:
                mask = np.zeros(NUM_PADS, dtype=bool)
                mask[list(only_pads)] = True
                fresh &= mask
            frame = TactileFrame(self._forces.copy(), fresh, host_time_ns, host_time_ns)
            self.frames.put(frame)  # under the lock, so frames of two ports enter in time order

    def end(self, reason: str) -> None:
        self.frames.finish(reason)

    def read(self, timeout_s: float) -> TactileFrame:
        return self.frames.get(timeout_s)

    @property
    def emitted(self) -> int:
        return self.frames.published

    @property
    def dropped(self) -> int:
        return self.frames.dropped
