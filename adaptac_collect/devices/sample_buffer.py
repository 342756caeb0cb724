"""The bounded sample buffer between a device's producer thread and its readers.

A full buffer drops its oldest sample and counts it (a live device never waits for a slow reader). `finish()` lets
readers drain what is left before they get DeviceDisconnected; `close()` discards it at once.
"""

from __future__ import annotations

import collections
import threading

from adaptac_collect.devices.base import DeviceDisconnected, DeviceTimeout


class SampleBuffer:
    def __init__(self, capacity: int, device_name: str, timeout_hint: str = "",
                 closed_reason: str = "the device was closed"):
        if capacity < 1:
            raise ValueError(f"{device_name}: buffer capacity must be at least 1, got {capacity}")
        self._items: collections.deque = collections.deque()
        self._capacity = capacity
        self._name = device_name
        self._timeout_hint = timeout_hint
        self._cond = threading.Condition()
        self._ended = False
        self._reason = closed_reason
        self.dropped = 0
        self.published = 0

    def put(self, sample) -> None:
        with self._cond:
            if self._ended:
                return
            if len(self._items) >= self._capacity:
                self._items.popleft()
                self.dropped += 1
            self._items.append(sample)
            self.published += 1
            self._cond.notify_all()

    def get(self, timeout_s: float):
        with self._cond:
            if not self._items and not self._ended and timeout_s > 0:
                self._cond.wait_for(lambda: self._items or self._ended, timeout=timeout_s)
            if self._items:
                return self._items.popleft()
            if self._ended:
                raise DeviceDisconnected(f"{self._name}: {self._reason}")
            hint = f" ({self._timeout_hint})" if self._timeout_hint else ""
            raise DeviceTimeout(f"{self._name}: no sample within {timeout_s:.3f} s{hint}")

    def pending(self) -> int:
        with self._cond:
            return len(self._items)

    def finish(self, reason: str | None = None) -> None:
        """No more samples will come: readers get what is buffered, then DeviceDisconnected(reason)."""
        with self._cond:
            if reason and not self._ended:
                self._reason = reason
            self._ended = True
            self._cond.notify_all()

    def close(self, reason: str | None = None) -> None:
        """Gone now: pending samples are discarded and readers get DeviceDisconnected(reason)."""
        with self._cond:
            self.finish(reason)
            self._items.clear()

    @property
    def closed(self) -> bool:
        return self._ended
