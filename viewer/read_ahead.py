"""Reading an episode ahead of its consumer, on a second thread.

Most of reading is chunk decompression (zstd, CRC), which releases the GIL: on its own thread it overlaps with the
viewer's main thread, which turns samples into Rerun columns. Samples cross over in batches (one queue operation per
batch, not per message); an error while reading is raised in the consumer, where it would have been raised anyway.
"""

from __future__ import annotations

import queue
import threading
from collections.abc import Iterable, Iterator

READ_AHEAD_BATCH = 256  # samples handed over at a time
READ_AHEAD_BATCHES = 4  # batches read ahead at most (bounds the memory: depth frames are large)
_PUT_POLL_S = 0.1
_DONE = object()


def read_ahead(samples: Iterable, batch: int = READ_AHEAD_BATCH, depth: int = READ_AHEAD_BATCHES) -> Iterator:
    """The items of `samples`, in order, read on a background thread."""
    handover: queue.Queue = queue.Queue(maxsize=depth)
    stop = threading.Event()

    def put(item) -> bool:
        while not stop.is_set():
            try:
                handover.put(item, timeout=_PUT_POLL_S)
                return True
            except queue.Full:
                continue
        return False

    def produce() -> None:
        try:
            pending = []
            for sample in samples:
                pending.append(sample)
                if len(pending) >= batch:
                    if not put(pending):
                        return  # the consumer stopped early
                    pending = []
            if pending and not put(pending):
                return
            put(_DONE)
        except BaseException as exc:  # noqa: BLE001 - handed to the consumer, which raises it
            put(exc)

    thread = threading.Thread(target=produce, name="episode-read-ahead", daemon=True)
    thread.start()
    try:
        while True:
            item = handover.get()
            if item is _DONE:
                return
            if isinstance(item, BaseException):
                raise item
            yield from item
    finally:
        stop.set()
        thread.join()
