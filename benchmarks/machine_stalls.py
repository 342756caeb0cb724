"""When did this machine, not the recorder, make a thread late? A stall monitor that runs beside a benchmark.

    python benchmarks/machine_stalls.py --seconds 20        # alone: the machine's own stalls, counted by length

One probe process per CPU (processes, so no interpreter lock is shared with the process being measured or between
the probes), each pinned to its CPU at a SCHED_FIFO priority above the recorder's device loops, sleeps 1 ms over and
over. Nothing of ours can then keep it from running, so a wake-up later than ``record_over_ms`` means the CPU itself
was taken away: the hypervisor ran another guest (steal), or the kernel ran something above every thread. Each such
stall is kept as the interval [asked, woke] on CLOCK_MONOTONIC, which every process on the machine shares.

`lateness_outside_stalls` then splits a recorded sample's lateness (host stamp - device stamp) into the part that fell
inside a stall of any CPU and the rest: the rest is what the measured program itself added. The split is generous to
the program only while stalls are rare; `StallReport.stalled_fraction` says how rare, so that a reader can judge how
often a stall overlaps a sample by chance.
"""

from __future__ import annotations

import argparse
import json
import os
import select
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

PROBE_PERIOD_S = 0.001
RECORD_OVER_MS = 0.5  # a wake-up later than this is kept as a stall (a normal VM wake-up is ~0.05-0.2 ms late)
PRIORITY_ABOVE_DEVICE_LOOPS = 10  # the probes' SCHED_FIFO priority = the device loops' + this
START_TIMEOUT_S = 30.0


@dataclass
class CpuProbe:
    cpu: int
    realtime: bool
    pinned: bool
    wakeups: int
    max_late_ms: float
    stalls_ns: list[tuple[int, int]]  # (asked to wake, woke), CLOCK_MONOTONIC ns


@dataclass
class StallReport:
    probes: list[CpuProbe]
    wall_s: float
    steal_ms: float | None  # what /proc/stat counted as stolen over the same span, all CPUs (10 ms resolution)
    merged_ns: np.ndarray = field(default_factory=lambda: np.zeros((0, 2), np.int64))  # union of all CPUs' stalls

    def __post_init__(self):
        self.merged_ns = merge_intervals([s for p in self.probes for s in p.stalls_ns])

    @property
    def realtime(self) -> bool:
        return bool(self.probes) and all(p.realtime and p.pinned for p in self.probes)

    @property
    def count(self) -> int:
        return sum(len(p.stalls_ns) for p in self.probes)

    @property
    def worst_ms(self) -> float:
        return max((p.max_late_ms for p in self.probes), default=0.0)

    @property
    def stalled_ms(self) -> float:
        return float((self.merged_ns[:, 1] - self.merged_ns[:, 0]).sum()) / 1e6

    @property
    def stalled_fraction(self) -> float:
        return self.stalled_ms / 1e3 / self.wall_s if self.wall_s > 0 else 0.0

    def describe(self) -> str:
        kind = "SCHED_FIFO, pinned" if self.realtime else "NOT real-time or not pinned: stalls include our own load"
        steal = f"; /proc/stat counted {self.steal_ms:.0f} ms of steal" if self.steal_ms is not None else ""
        return (f"{len(self.probes)} probes ({kind}): {self.count} stalls over {RECORD_OVER_MS:g} ms, worst "
                f"{self.worst_ms:.2f} ms, {self.stalled_ms:.1f} ms stalled in all ({100 * self.stalled_fraction:.3f} % "
                f"of {self.wall_s:.1f} s){steal}")


def merge_intervals(intervals) -> np.ndarray:
    """The union of [start, end] intervals as sorted, disjoint rows."""
    rows = sorted((int(s), int(e)) for s, e in intervals if e > s)
    merged: list[list[int]] = []
    for s, e in rows:
        if merged and s <= merged[-1][1]:
            merged[-1][1] = max(merged[-1][1], e)
        else:
            merged.append([s, e])
    return np.asarray(merged, np.int64).reshape(-1, 2)


def _covered_before(merged: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Total length of the merged intervals that lies before each time in t."""
    if len(merged) == 0:
        return np.zeros(len(t), np.int64)
    lengths = merged[:, 1] - merged[:, 0]
    cumulative = np.concatenate([[0], np.cumsum(lengths)])
    k = np.searchsorted(merged[:, 0], t, side="right")  # intervals starting at or before t
    inside = np.zeros(len(t), np.int64)
    has = k > 0
    last = k[has] - 1
    inside[has] = np.minimum(t[has], merged[last, 1]) - merged[last, 0]
    return cumulative[np.maximum(k - 1, 0)] * has + inside


def lateness_outside_stalls(due_ns: np.ndarray, stamped_ns: np.ndarray, merged: np.ndarray) -> np.ndarray:
    """Each sample's lateness (stamped - due, ns) less the part of [due, stamped] that some CPU spent stalled."""
    due = np.asarray(due_ns, np.int64)
    stamped = np.asarray(stamped_ns, np.int64)
    lo, hi = np.minimum(due, stamped), np.maximum(due, stamped)
    overlap = _covered_before(merged, hi) - _covered_before(merged, lo)
    return (hi - lo) - overlap


def _steal_jiffies() -> int | None:
    try:
        fields = Path("/proc/stat").read_text().splitlines()[0].split()
        return int(fields[8])  # cpu user nice system idle iowait irq softirq steal
    except (OSError, IndexError, ValueError):
        return None


class MachineStallMonitor:
    """Probe processes, one per CPU this process may run on, from `start()` to `stop()`."""

    def __init__(self, device_priority: int, period_s: float = PROBE_PERIOD_S, record_over_ms: float = RECORD_OVER_MS):
        self.priority = device_priority + PRIORITY_ABOVE_DEVICE_LOOPS
        self.period_s = period_s
        self.record_over_ms = record_over_ms
        self._procs: list[tuple[subprocess.Popen, Path, Path]] = []
        self._tmp: tempfile.TemporaryDirectory | None = None
        self._t0 = 0.0
        self._steal0: int | None = None

    def start(self) -> None:
        self._tmp = tempfile.TemporaryDirectory(prefix="stall-monitor-")
        cpus = sorted(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else list(range(os.cpu_count() or 1))
        for cpu in cpus:
            out = Path(self._tmp.name) / f"cpu{cpu}.json"
            ready = Path(self._tmp.name) / f"cpu{cpu}.ready"
            proc = subprocess.Popen([sys.executable, str(Path(__file__).resolve()), "--probe-cpu", str(cpu),
                                     "--priority", str(self.priority), "--period", str(self.period_s),
                                     "--record-over-ms", str(self.record_over_ms), "--out", str(out),
                                     "--ready", str(ready)], stdin=subprocess.PIPE)
            self._procs.append((proc, out, ready))
        deadline = time.monotonic() + START_TIMEOUT_S
        for proc, _out, ready in self._procs:
            while not ready.exists():
                if proc.poll() is not None or time.monotonic() > deadline:
                    self.stop()
                    raise RuntimeError(f"machine stall probe did not start (exit {proc.poll()}); run "
                                       f"`{sys.executable} {Path(__file__).name} --seconds 1` to see why")
                time.sleep(0.01)
        self._t0 = time.monotonic()
        self._steal0 = _steal_jiffies()

    def stop(self) -> StallReport:
        wall = time.monotonic() - self._t0
        steal1 = _steal_jiffies()
        probes = []
        for proc, out, _ready in self._procs:
            if proc.stdin is not None:
                proc.stdin.close()  # end of input is the probe's signal to stop and write what it saw
            proc.wait(timeout=START_TIMEOUT_S)
            if out.exists():
                probes.append(CpuProbe(**json.loads(out.read_text())))
        self._procs.clear()
        if self._tmp is not None:
            self._tmp.cleanup()
        steal_ms = None
        if self._steal0 is not None and steal1 is not None:
            steal_ms = (steal1 - self._steal0) * 1e3 / os.sysconf("SC_CLK_TCK")
        return StallReport(probes, wall, steal_ms)


def _probe(cpu: int, priority: int, period_s: float, record_over_ms: float, out: Path, ready: Path) -> None:
    pinned = realtime = False
    try:
        os.sched_setaffinity(0, {cpu})
        pinned = True
    except (OSError, AttributeError):
        pass
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
        realtime = True
    except (OSError, AttributeError):
        pass
    threshold = int(record_over_ms * 1e6)
    period_ns = int(period_s * 1e9)
    stalls: list[tuple[int, int]] = []
    wakeups = 0
    worst = 0
    ready.touch()
    stdin = sys.stdin.fileno()
    while True:
        asked = time.monotonic_ns() + period_ns
        readable, _, _ = select.select([stdin], [], [], period_s)  # the 1 ms sleep; the parent closing stdin ends it
        woke = time.monotonic_ns()
        if readable:
            if not os.read(stdin, 4096):
                break
            continue
        wakeups += 1
        late = woke - asked
        worst = max(worst, late)
        if late > threshold:
            stalls.append((asked, woke))
    out.write_text(json.dumps({"cpu": cpu, "realtime": realtime, "pinned": pinned, "wakeups": wakeups,
                               "max_late_ms": worst / 1e6, "stalls_ns": stalls}))


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--seconds", type=float, default=20.0, help="run the probes alone this long and list stalls")
    parser.add_argument("--device-priority", type=int, default=10, help="the device loops' SCHED_FIFO priority")
    parser.add_argument("--probe-cpu", type=int, help=argparse.SUPPRESS)
    parser.add_argument("--priority", type=int, help=argparse.SUPPRESS)
    parser.add_argument("--period", type=float, default=PROBE_PERIOD_S, help=argparse.SUPPRESS)
    parser.add_argument("--record-over-ms", type=float, default=RECORD_OVER_MS, help=argparse.SUPPRESS)
    parser.add_argument("--out", type=Path, help=argparse.SUPPRESS)
    parser.add_argument("--ready", type=Path, help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.probe_cpu is not None:
        _probe(args.probe_cpu, args.priority, args.period, args.record_over_ms, args.out, args.ready)
        return
    monitor = MachineStallMonitor(args.device_priority)
    monitor.start()
    time.sleep(args.seconds)
    report = monitor.stop()
    print(report.describe())
    lengths_ms = np.array([(woke - asked) / 1e6 for probe in report.probes for asked, woke in probe.stalls_ns])
    for lo, hi in ((RECORD_OVER_MS, 1), (1, 2), (2, 5), (5, 10), (10, 20), (20, np.inf)):
        print(f"  stalls of {lo:g}-{hi:g} ms: {int(((lengths_ms > lo) & (lengths_ms <= hi)).sum())}")


if __name__ == "__main__":
    main()
