"""The machine stall monitor (benchmarks/machine_stalls.py): the interval arithmetic it splits skew with, and real
probe processes that must see a CPU taken from them.

No stall count or length is asserted for an undisturbed machine: that is what the monitor measures, and machines differ.
"""

from __future__ import annotations

import importlib.util
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st


@pytest.fixture(scope="module")
def stalls():
    # Appended, not prepended: benchmarks/ also holds retarget.py, which must not shadow the package.
    sys.path.append(str(Path(__file__).resolve().parents[1] / "benchmarks"))
    return importlib.import_module("machine_stalls")


intervals = st.lists(st.tuples(st.integers(0, 400), st.integers(0, 60)).map(lambda t: (t[0], t[0] + t[1])),
                     max_size=12)


def covered(points: np.ndarray, rows) -> np.ndarray:
    inside = np.zeros(len(points), bool)
    for s, e in rows:
        inside |= (points >= s) & (points < e)
    return inside


@settings(max_examples=200, deadline=None)
@given(intervals)
def test_merged_intervals_are_sorted_disjoint_and_cover_the_same_time(stalls, rows):
    merged = stalls.merge_intervals(rows)
    assert np.all(merged[:, 0] < merged[:, 1])
    assert np.all(merged[1:, 0] > merged[:-1, 1])
    grid = np.arange(0, 500)
    np.testing.assert_array_equal(covered(grid, merged), covered(grid, rows))


@settings(max_examples=200, deadline=None)
@given(intervals, st.lists(st.tuples(st.integers(0, 450), st.integers(-30, 80)), min_size=1, max_size=10))
def test_lateness_outside_stalls_is_the_window_less_its_stalled_part(stalls, rows, samples):
    merged = stalls.merge_intervals(rows)
    due = np.array([d for d, _ in samples], np.int64)
    stamped = np.array([d + late for d, late in samples], np.int64)
    outside = stalls.lateness_outside_stalls(due, stamped, merged)
    for d, s, o in zip(due, stamped, outside):
        lo, hi = min(d, s), max(d, s)
        grid = np.arange(lo, hi)  # unit steps: the intervals have integer ends, so this counts their overlap exactly
        assert o == int((~covered(grid, merged)).sum())
        assert 0 <= o <= hi - lo
    np.testing.assert_array_equal(stalls.lateness_outside_stalls(due, stamped, stalls.merge_intervals([])),
                                  np.abs(stamped - due))


def _can_run_realtime() -> bool:
    try:
        param = os.sched_getparam(0)
        policy = os.sched_getscheduler(0)
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(1))
        os.sched_setscheduler(0, policy, param)
        return True
    except (OSError, AttributeError):
        return False


HOG = """
import os, sys, time
os.sched_setaffinity(0, {0})
os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(int(sys.argv[1])))
start = time.monotonic_ns()
while time.monotonic_ns() - start < int(sys.argv[2]):
    pass
print(start, time.monotonic_ns())
"""


@pytest.mark.skipif(not hasattr(os, "sched_setaffinity"), reason="needs Linux CPU affinity")
def test_a_probe_sees_its_cpu_taken_by_a_higher_priority_thread(stalls):
    """A SCHED_FIFO busy loop above the probes' priority, pinned to CPU 0 for 40 ms, is what a hypervisor taking the
    vCPU looks like to the probes: the probe on CPU 0 must report a stall of about that length, at that time."""
    if not _can_run_realtime():
        pytest.skip("SCHED_FIFO is not permitted here (no CAP_SYS_NICE): the probes would not be real-time")
    if 0 not in os.sched_getaffinity(0):
        pytest.skip("CPU 0 is not available to this process")
    monitor = stalls.MachineStallMonitor(device_priority=10)
    monitor.start()
    try:
        time.sleep(0.2)
        hog = subprocess.run([sys.executable, "-c", HOG, str(monitor.priority + 10), str(40_000_000)],
                             capture_output=True, text=True, timeout=60, check=True)
        time.sleep(0.2)
    finally:
        report = monitor.stop()
    start, end = map(int, hog.stdout.split())
    assert report.realtime, report.describe()
    assert {p.cpu for p in report.probes} == set(os.sched_getaffinity(0))
    assert all(p.wakeups > 0 for p in report.probes)
    cpu0 = next(p for p in report.probes if p.cpu == 0)
    during = [(a, b) for a, b in cpu0.stalls_ns if a < end and b > start]
    assert during, f"no stall on cpu 0 during the 40 ms hog: {cpu0.stalls_ns}"
    longest = max(b - a for a, b in during)
    assert longest >= 30_000_000, (longest, during)
    # The hog's whole run is counted as stalled time and comes off a sample's lateness in full.
    outside = stalls.lateness_outside_stalls(np.array([start]), np.array([end]), report.merged_ns)
    assert outside[0] <= 10_000_000, outside
    assert report.stalled_ms >= 30 and "probes (SCHED_FIFO, pinned)" in report.describe()
