"""The recorder's malloc trimmer (adaptac_collect.session.malloc_trim): it really hands freed heap back to the OS, runs
until stopped, and runs beside every recording."""

from __future__ import annotations

import threading
import time
from pathlib import Path

import pytest

from adaptac_collect.session.malloc_trim import MallocTrimmer

WAIT_S = 60.0  # a bound for a slow machine, never a measured duration


def _resident_bytes() -> int:
    pages = int(Path("/proc/self/statm").read_text().split()[1])
    import os

    return pages * os.sysconf("SC_PAGE_SIZE")


def _wait_for(condition) -> bool:
    deadline = time.monotonic() + WAIT_S
    while time.monotonic() < deadline:
        if condition():
            return True
        time.sleep(0.01)
    return condition()


def test_the_trimmer_runs_until_stopped():
    trimmer = MallocTrimmer(0.01)
    if not trimmer.available:
        pytest.skip("no glibc malloc_trim here: the trimmer does nothing, by design")
    trimmer.start()
    assert _wait_for(lambda: trimmer.trims >= 3), trimmer.trims
    trimmer.stop()
    after = trimmer.trims
    assert not any(t.name == "malloc-trim" for t in threading.enumerate())
    time.sleep(0.05)
    assert trimmer.trims == after


def test_an_interval_of_zero_turns_it_off():
    trimmer = MallocTrimmer(0.0)
    trimmer.start()
    assert not trimmer.available and not any(t.name == "malloc-trim" for t in threading.enumerate())
    trimmer.stop()


@pytest.mark.skipif(not Path("/proc/self/statm").exists(), reason="needs /proc to read the resident size")
def test_freed_heap_memory_goes_back_to_the_os():
    """Holes freed inside a malloc arena stay resident (free() only trims the arena's top); a trim hands them back."""
    trimmer = MallocTrimmer(0.01)
    if not trimmer.available:
        pytest.skip("no glibc malloc_trim here")
    kept = []

    def fragment():  # in a thread of its own: its own malloc arena, as a recorder thread has
        blocks = [bytearray(64 * 1024) for _ in range(3000)]  # 192 MB, below the mmap threshold: inside the arena
        for block in blocks:
            block[::4096] = b"\x01" * len(block[::4096])  # touch every page
        kept.extend(blocks[1::2])  # every other block stays: the freed ones are holes, not the arena's top
        blocks.clear()

    thread = threading.Thread(target=fragment)
    thread.start()
    thread.join()
    before = _resident_bytes()
    trimmer.start()
    assert _wait_for(lambda: trimmer.trims >= 2)
    trimmer.stop()
    freed = before - _resident_bytes()
    assert freed > 50 * 1024 * 1024, f"resident size fell by only {freed / 1e6:.1f} MB"
    assert len(kept) == 1500
