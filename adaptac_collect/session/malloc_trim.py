"""Return freed heap memory to the OS often, off the interpreter lock, so that protobuf never does it holding the lock.

protobuf's Python runtime (upb) calls glibc's `malloc_trim(0)` from a message's deallocation after every 10,000 freed
arena blocks, with the GIL held. A recorder frees ~1,000 a second, so every ~10 s one device loop's message release
walks every malloc arena and hands back whatever was freed since the last trim: measured 7-8 ms on a 2-core VM with
720p RGB-D in flight (perf: `PyUpb_Message_Dealloc -> upb_Arena_Free -> malloc_trim -> madvise`), during which every
device loop waited for the lock and stamped late. `MallocTrimmer` calls `malloc_trim(0)` itself every
`interval_s` from a thread of its own through ctypes, which releases the GIL for the call; upb's trim then finds
almost nothing left to do. Nothing happens where there is no glibc `malloc_trim` (macOS, musl).
"""

from __future__ import annotations

import ctypes
import functools
import os
import threading


@functools.cache
def _malloc_trim():
    """glibc's malloc_trim from the symbols already loaded in this process (no library search, no subprocess)."""
    try:
        return getattr(ctypes.CDLL(None), "malloc_trim", None)
    except OSError:
        return None


class MallocTrimmer:
    def __init__(self, interval_s: float, niceness: int = 0):
        self.interval_s = interval_s
        self.niceness = niceness
        self.trims = 0
        self._trim = _malloc_trim() if interval_s > 0 else None
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    @property
    def available(self) -> bool:
        return self._trim is not None

    def start(self) -> None:
        if self._trim is None or self._thread is not None:
            return
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, name="malloc-trim", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        if self.niceness > 0 and hasattr(os, "setpriority"):
            try:
                os.setpriority(os.PRIO_PROCESS, threading.get_native_id(), self.niceness)
            except OSError:
                pass
        while not self._stop.wait(self.interval_s):
            self._trim(0)  # a ctypes call: the GIL is released while glibc trims
            self.trims += 1

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join()
            self._thread = None
