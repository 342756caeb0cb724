"""The one process-wide clock every device stamps with.

Time is UNIX-epoch nanoseconds, but it advances with the monotonic clock so that NTP steps during a recording never
reorder samples. The epoch anchor is taken once, at import.
"""

from __future__ import annotations

import time

_EPOCH_ANCHOR_NS = time.time_ns()
_MONOTONIC_ANCHOR_NS = time.monotonic_ns()


def now_ns() -> int:
    """Nanoseconds since the UNIX epoch on the process-wide monotonic clock."""
    return _EPOCH_ANCHOR_NS + (time.monotonic_ns() - _MONOTONIC_ANCHOR_NS)


def monotonic_to_clock_ns(monotonic_ns: int) -> int:
    """Map a `time.monotonic_ns()` reading (e.g. taken by a driver thread) onto the process clock."""
    return _EPOCH_ANCHOR_NS + (monotonic_ns - _MONOTONIC_ANCHOR_NS)


class DeviceClockMapper:
    """Maps a device's own timestamps onto the process clock.

    Keeps the smallest observed (host - device) offset, which is the one least delayed by transport, so a device
    stamp maps to `device + offset`. Robust to jitter; drift is followed because the minimum is taken over a sliding
    window of `window` samples.
    """

    def __init__(self, window: int = 512):
        self._window = window
        self._offsets: list[int] = []

    def map(self, device_ns: int, host_ns: int) -> int:
        self._offsets.append(host_ns - device_ns)
        if len(self._offsets) > self._window:
            del self._offsets[0]
        return device_ns + min(self._offsets)
