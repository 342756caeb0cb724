"""Recorder throughput on this machine: replayed 1280x720 RGB-D at 30 Hz, tactile/hand/arm at 100 Hz.

    python benchmarks/recorder.py                   # 60 s, the figures in BENCHMARKS.md
    python benchmarks/recorder.py --duration 10     # quicker (--seconds is the same option)
    python benchmarks/recorder.py --no-sim          # skip the sim rig's real-time factor
    python benchmarks/recorder.py --json out.json   # the figures as JSON too

What is measured is the recorder, not its sources: a small ring of frames (colour 1280x720 RGB and 16UC1 depth of a
tabletop scene: a tilted table, boxes, an arm, a wall, the depth camera's invalid band and shadows, range-dependent
noise) and of tactile/hand/arm samples is rendered BEFORE the timed run. During it the sources only wait for each
sample's due time (all streams start at one shared instant: their wake-ups coincide, the worst case) and hand the next
ring entry over with fresh stamps: device stamp = due time, host stamp = when the read returned. Each stream delivers
exactly round(duration x rate) samples, never skipping one, then ends like a finished replay; the recorder stops when
every stream has ended. The sources' own CPU time (thread time outside their waits) is reported separately.

Goals (issue 2): 0 drops, <= 1 core of CPU for the recorder process (process CPU time / wall time over the run),
worst stamp skew <= 5 ms (as `adaptac_collect.contract.summary.summarize` computes it from the episode); MB per
minute reported. Anchor for the skew: the machine's own wake-up lateness, probed before the run by one thread at the
device loops' priority that only sleeps (``machine_wakeup_floor``); the recorder cannot be steadier than that.
During the run, `machine_stalls.MachineStallMonitor` (one real-time probe process per CPU, pinned, above the device
loops' priority) marks every moment the machine itself took a CPU away; each sample's skew is then split into the
time inside those stalls and the rest, the part the recorder added ("worst skew outside machine stalls"). On a VM
whose host takes a vCPU for 5-50 ms now and then, only that second figure says anything about the recorder.
Also the simulated rig's real-time factor (physics + 30 Hz camera) and its physics-only rate.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import platform
import sys
import tempfile
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.append(str(Path(__file__).resolve().parent))  # machine_stalls, beside this file (last: retarget.py here)

import machine_stalls  # noqa: E402

from adaptac_collect import clock  # noqa: E402
from adaptac_collect.contract import codec, schema  # noqa: E402
from adaptac_collect.contract.reader import Episode  # noqa: E402
from adaptac_collect.contract.summary import summarize  # noqa: E402
from adaptac_collect.devices.base import (  # noqa: E402
    Arm,
    ArmState,
    Camera,
    CameraIntrinsics,
    DeviceDisconnected,
    DeviceTimeout,
    Hand,
    HandState,
    RGBDFrame,
    TactileFrame,
    TactileSensor,
)
from adaptac_collect.devices.rig import Rig, RigDevices, finish_rig  # noqa: E402
from adaptac_collect.session.recorder import Recorder, RecorderConfig  # noqa: E402
from adaptac_collect.session.rigs import new_episode_info  # noqa: E402
from retarget.tactile_layout import FORCE_AXES, NUM_PADS, TAXELS_PER_PAD  # noqa: E402

GOAL_DROPS = 0
GOAL_CORES = 1.0
GOAL_SKEW_MS = 5.0
HAND_JOINTS = tuple(str(i) for i in range(16))


@dataclass(frozen=True)
class ReplayConfig:
    duration_s: float = 60.0
    width: int = 1280
    height: int = 720
    camera_hz: float = 30.0
    tactile_hz: float = 100.0
    hand_hz: float = 100.0
    arm_hz: float = 100.0
    ring_frames: int = 8  # distinct camera frames cycled through (the encoder sees changing content)
    ring_samples: int = 100  # distinct tactile/hand/arm samples cycled through (1 s at 100 Hz)
    seed: int = 0

    def expected(self, rate_hz: float) -> int:
        """Samples a stream at `rate_hz` delivers over the duration: sample i is due at start + i / rate."""
        return max(1, int(round(self.duration_s * rate_hz)))


# ---- pre-rendered content ------------------------------------------------------------------------------------------
def render_frames(config: ReplayConfig) -> tuple[list[np.ndarray], list[np.ndarray], CameraIntrinsics]:
    """A ring of RGB-D frames of a tabletop seen from a camera tilted down by 55 degrees, objects moving a little."""
    w, h = config.width, config.height
    f = 0.9 * w
    intrinsics = CameraIntrinsics(w, h, f, f, w / 2, h / 2)
    rng = np.random.default_rng(config.seed)
    v, u = np.mgrid[0:h, 0:w].astype(np.float32)
    tilt = np.deg2rad(55.0)
    denom = np.sin(tilt) * (v - h / 2) / f + np.cos(tilt)
    table = np.where(denom > 0.05, 500.0 / np.maximum(denom, 1e-3), np.inf)  # mm, a plane 0.5 m from the camera
    wall_mm = 1700.0
    on_table = table < 1250.0  # the table's far edge; behind it the wall
    base_depth = np.where(on_table, table, wall_mm + 0.02 * (u - w / 2))
    # Colour: wood-like table with low-frequency grain and lighting fall-off, a grey wall with a poster.
    grain = 0.5 + 0.25 * np.sin(u / (w / 55.0) + 3 * np.sin(v / (h / 9.0))) + 0.1 * np.sin(u / (w / 310.0))
    light = 1.0 - 0.35 * ((u - 0.45 * w) ** 2 + (v - 0.6 * h) ** 2) / (w * w)
    table_rgb = np.stack([150 + 60 * grain, 105 + 45 * grain, 70 + 25 * grain], -1) * light[..., None]
    wall_rgb = np.stack([np.full_like(u, 175), np.full_like(u, 178), np.full_like(u, 182)], -1) * light[..., None]
    base_rgb = np.where(on_table[..., None], table_rgb, wall_rgb)
    poster = (np.abs(u - 0.72 * w) < 0.08 * w) & (v < 0.22 * h) & ~on_table
    base_rgb[poster] = np.stack([40 + 180 * (np.sin(u[poster] / 6.0) > 0), 60 + 0 * u[poster], 140 + 0 * u[poster]], -1)
    boxes = [  # (centre u, centre v, half width, half height, height above table mm, colour)
        (0.35, 0.62, 0.08, 0.10, 90.0, (200, 40, 35)),
        (0.60, 0.55, 0.05, 0.12, 140.0, (40, 120, 200)),
        (0.75, 0.72, 0.06, 0.06, 60.0, (230, 200, 40)),
    ]
    colors, depths = [], []
    for k in range(config.ring_frames):
        shift = 3.0 * k * w / 1280  # a few pixels per frame, like objects being pushed
        depth = base_depth.copy()
        rgb = base_rgb.copy()
        for cu, cv, hw, hh, height_mm, colour in boxes:
            uu, vv = cu * w + shift, cv * h
            inside = (np.abs(u - uu) < hw * w) & (np.abs(v - vv) < hh * h)
            depth[inside] = table[inside] - height_mm * np.cos(tilt)
            shade = 0.85 + 0.15 * (v[inside] - (vv - hh * h)) / (2 * hh * h)
            rgb[inside] = np.array(colour, np.float32) * shade[:, None]
            shadow = (u - uu >= hw * w) & (u - uu < hw * w + 0.006 * w) & (np.abs(v - vv) < hh * h)
            depth[shadow] = 0  # the projector's shadow beside each box: no depth there
        # The robot arm/hand coming in from the bottom right: a long ellipse, closer to the camera.
        au, av = 0.85 * w - 4.0 * k * w / 1280, 0.92 * h - 2.0 * k * h / 720
        arm = ((u - au) / (0.07 * w)) ** 2 + ((v - av) / (0.2 * h)) ** 2 < 1.0
        depth[arm] = 420.0 + 0.05 * (v[arm] - av)
        rgb[arm] = np.array([70, 72, 78], np.float32) + 40 * (np.sin(v[arm] / 9.0) > 0)[:, None]
        noise_mm = rng.normal(0.0, 1.0, depth.shape) * np.clip(depth, 0, 4000) * 1e-3  # ~0.1 % of range
        depth_mm = np.where(depth > 0, depth + noise_mm, 0)
        depth_mm[:, : int(0.03 * w)] = 0  # the stereo camera's invalid band on the left
        depths.append(np.clip(np.rint(depth_mm), 0, 65535).astype(np.uint16))
        colour_noise = rng.normal(0.0, 2.0, rgb.shape)
        colors.append(np.ascontiguousarray(np.clip(rgb + colour_noise, 0, 255).astype(np.uint8)))
    return colors, depths, intrinsics


def render_tactile(config: ReplayConfig) -> list[tuple[np.ndarray, np.ndarray]]:
    rng = np.random.default_rng(config.seed + 1)
    ring = []
    for i in range(config.ring_samples):
        phase = 2 * np.pi * i / config.ring_samples
        contact = np.clip(np.sin(phase + np.linspace(0, np.pi, NUM_PADS)), 0, None)  # pads touching in turn
        forces = rng.normal(0, 0.05, (NUM_PADS, TAXELS_PER_PAD, FORCE_AXES))
        forces[..., 2] += 2.0 * contact[:, None] * np.exp(-np.linspace(-1, 1, TAXELS_PER_PAD) ** 2)[None, :]
        ring.append((forces.astype(np.float32), np.ones(NUM_PADS, bool)))
    return ring


def render_hand(config: ReplayConfig) -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
    ring = []
    for i in range(config.ring_samples):
        phase = 2 * np.pi * i / config.ring_samples
        q = 0.6 + 0.5 * np.sin(phase + np.arange(16) * 0.3)
        ring.append((q, 0.5 * np.cos(phase + np.arange(16) * 0.3), 0.05 * np.sin(phase + np.arange(16))))
    return ring


def render_arm(config: ReplayConfig) -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
    ring = []
    for i in range(config.ring_samples):
        phase = 2 * np.pi * i / config.ring_samples
        half = 0.5 * 0.2 * np.sin(phase)  # a small yaw about z
        pose = np.array([0.5 + 0.05 * np.cos(phase), 0.05 * np.sin(phase), 0.3, np.cos(half), 0.0, 0.0, np.sin(half)])
        joints = np.array([0.0, -0.7, 0.0, 1.6, 0.0, 0.8, 0.0]) + 0.05 * np.sin(phase + np.arange(7))
        wrench = np.array([0.2 * np.sin(phase), 0.1, -1.5, 0.0, 0.01, 0.0])
        ring.append((pose, joints, wrench))
    return ring


# ---- replay sources ------------------------------------------------------------------------------------------------
class ReplayClock:
    """The shared start of every stream: set once, `lead_s` after the first device starts."""

    def __init__(self, lead_s: float = 0.05):
        self.lead_ns = int(lead_s * 1e9)
        self.start_ns: int | None = None
        self._lock = threading.Lock()

    def start(self) -> None:
        with self._lock:
            if self.start_ns is None:
                self.start_ns = clock.now_ns() + self.lead_ns


class _ReplaySource:
    """Sample i is due at start + i / rate; `_next` waits for it (like a driver waiting on hardware) and returns
    (i, due_ns, host_ns). Never skips a sample; ends with DeviceDisconnected after `count` samples."""

    def __init__(self, name: str, rate_hz: float, count: int, replay_clock: ReplayClock):
        self.name = name
        self.rate_hz = rate_hz
        self.count = count
        self.index = 0
        self.dropped = 0
        self.cpu_ns = 0  # this source's own thread time outside its waits
        self._clock = replay_clock
        self._closed = threading.Event()

    def start(self) -> None:
        self._clock.start()

    def close(self) -> None:
        self._closed.set()

    def _next(self, timeout_s: float) -> tuple[int, int, int]:
        t0 = time.thread_time_ns()
        if self._closed.is_set():
            raise DeviceDisconnected(f"{self.name} is closed")
        if self.index >= self.count:
            raise DeviceDisconnected(f"{self.name}: replay finished after {self.count} samples")
        if self._clock.start_ns is None:
            self.start()
        due = self._clock.start_ns + round(self.index * 1e9 / self.rate_hz)
        delay = (due - clock.now_ns()) / 1e9
        self.cpu_ns += time.thread_time_ns() - t0
        if delay > timeout_s:
            self._closed.wait(timeout_s)
            raise DeviceTimeout(f"{self.name}: no sample within {timeout_s} s")
        if delay > 0 and self._closed.wait(delay):
            raise DeviceDisconnected(f"{self.name} is closed")
        host = clock.now_ns()
        i = self.index
        self.index += 1
        return i, due, host

    def _account(self, t1: int) -> None:
        self.cpu_ns += time.thread_time_ns() - t1


class ReplayCamera(_ReplaySource, Camera):
    def __init__(self, colors, depths, intrinsics: CameraIntrinsics, rate_hz, count, replay_clock):
        super().__init__("replay camera main", rate_hz, count, replay_clock)
        self._colors, self._depths, self._intrinsics = colors, depths, intrinsics

    @property
    def intrinsics(self) -> CameraIntrinsics:
        return self._intrinsics

    def read(self, timeout_s: float) -> RGBDFrame:
        i, due, host = self._next(timeout_s)
        t1 = time.thread_time_ns()
        k = i % len(self._colors)
        frame = RGBDFrame(self._colors[k], self._depths[k], host, due, i)
        self._account(t1)
        return frame


class ReplayTactile(_ReplaySource, TactileSensor):
    def __init__(self, ring, rate_hz, count, replay_clock):
        super().__init__("replay tactile", rate_hz, count, replay_clock)
        self._ring = ring

    def read(self, timeout_s: float) -> TactileFrame:
        i, due, host = self._next(timeout_s)
        t1 = time.thread_time_ns()
        forces, valid = self._ring[i % len(self._ring)]
        frame = TactileFrame(forces, valid, host, due)
        self._account(t1)
        return frame


class ReplayHand(_ReplaySource, Hand):
    def __init__(self, ring, rate_hz, count, replay_clock):
        super().__init__("replay hand", rate_hz, count, replay_clock)
        self._ring = ring

    @property
    def joint_names(self) -> tuple[str, ...]:
        return HAND_JOINTS

    def read_state(self, timeout_s: float) -> HandState:
        i, due, host = self._next(timeout_s)
        t1 = time.thread_time_ns()
        q, dq, effort = self._ring[i % len(self._ring)]
        state = HandState(q, dq, effort, host, due)
        self._account(t1)
        return state

    def command(self, joint_positions: np.ndarray) -> None:
        return None


class ReplayArm(_ReplaySource, Arm):
    def __init__(self, ring, rate_hz, count, replay_clock):
        super().__init__("replay arm", rate_hz, count, replay_clock)
        self._ring = ring

    def read_state(self, timeout_s: float) -> ArmState:
        i, due, host = self._next(timeout_s)
        t1 = time.thread_time_ns()
        pose, joints, wrench = self._ring[i % len(self._ring)]
        state = ArmState(pose, joints, wrench, host, due)
        self._account(t1)
        return state

    def command_tcp(self, tcp_pose: np.ndarray) -> None:
        return None


def build_replay_rig(config: ReplayConfig) -> tuple[Rig, dict[str, int], dict[str, float]]:
    """The rig of replay sources, the samples each sensor stream will deliver and its configured rate."""
    colors, depths, intrinsics = render_frames(config)
    replay_clock = ReplayClock()
    n_cam, n_tac, n_hand, n_arm = (config.expected(r) for r in (config.camera_hz, config.tactile_hz, config.hand_hz,
                                                                 config.arm_hz))
    devices = RigDevices(
        cameras={"main": ReplayCamera(colors, depths, intrinsics, config.camera_hz, n_cam, replay_clock)},
        tactile=ReplayTactile(render_tactile(config), config.tactile_hz, n_tac, replay_clock),
        hand=ReplayHand(render_hand(config), config.hand_hz, n_hand, replay_clock),
        arm=ReplayArm(render_arm(config), config.arm_hz, n_arm, replay_clock),
    )
    rig = finish_rig(Rig(name="benchmark-replay", devices=devices, robot={"hand": "replay", "arm": "replay"}))
    color, depth = schema.camera_color_topic("main"), schema.camera_depth_topic("main")
    expected = {color: n_cam, depth: n_cam, schema.TOPIC_TACTILE: n_tac, schema.TOPIC_HAND_STATE: n_hand,
                schema.TOPIC_ARM_STATE: n_arm}
    rates = {color: config.camera_hz, depth: config.camera_hz, schema.TOPIC_TACTILE: config.tactile_hz,
             schema.TOPIC_HAND_STATE: config.hand_hz, schema.TOPIC_ARM_STATE: config.arm_hz}
    return rig, expected, rates


# ---- the benchmark -------------------------------------------------------------------------------------------------
def bench_recorder(config: ReplayConfig, out_dir: Path, recorder_config: RecorderConfig = RecorderConfig(),
                   taps: list | None = None, stall_monitor: machine_stalls.MachineStallMonitor | None = None) -> dict:
    render0 = time.monotonic()
    rig, expected, rates = build_replay_rig(config)
    render_s = time.monotonic() - render0
    info = new_episode_info("benchmark", "benchmark", rig)
    recorder = Recorder(out_dir / "bench.mcap", info, rig.devices, None, config=recorder_config,
                        calibration=rig.calibration, robot=rig.robot, static_transforms=rig.static_transforms,
                        taps=taps)
    # The streams end themselves after their samples; the deadline is only a guard.
    guard_s = config.duration_s + max(30.0, config.duration_s)
    if stall_monitor is not None:
        try:
            stall_monitor.start()
        except RuntimeError as exc:  # the figures without the split are still worth having
            print(f"machine stall monitor not running: {exc}", flush=True)
            stall_monitor = None
    cpu0, wall0 = time.process_time(), time.monotonic()
    try:
        path = recorder.run(guard_s, progress_interval_s=0.02)
    finally:
        cpu, wall = time.process_time() - cpu0, time.monotonic() - wall0
        stalls = stall_monitor.stop() if stall_monitor is not None else None
    source_cpu_s = sum(d.cpu_ns for d in rig.devices.all()) / 1e9
    size_bytes = path.stat().st_size
    with Episode(path) as episode:
        summary = summarize(episode)
        stats = list(episode.messages(schema.TOPIC_RECORDER_STATS))[-1].message
        realtime = (episode.end_record or {}).get("realtime_device_loops", "unknown")
        skews: dict[str, list[int]] = {t: [] for t in expected}
        stamps, stamp_topics = [], []  # (device stamp = due, host stamp) of every sensor sample, and its topic
        for sample in episode.messages(list(expected), decode=False):
            skews[sample.topic].append(abs(sample.log_time_ns - sample.publish_time_ns))
            stamps.append((sample.publish_time_ns, sample.log_time_ns))
            stamp_topics.append(sample.topic)
    received = {s.topic: s.received for s in stats.streams}
    dropped = {s.topic: s.dropped + s.device_dropped for s in stats.streams}
    streams = {}
    for topic, n in expected.items():
        t = summary.topics.get(topic)
        streams[topic] = {
            "expected": n, "received": received.get(topic, 0), "written": t.count if t else 0,
            "dropped": dropped.get(topic, 0), "target_hz": rates[topic], "rate_hz": t.rate_hz if t else 0.0,
            "max_skew_ms": t.stamp_skew_max_ms if t else 0.0,
            "p99_skew_ms": float(np.percentile(skews[topic], 99)) / 1e6 if skews[topic] else 0.0,
        }
    cores = cpu / wall if wall > 0 else 0.0
    worst_skew = summary.inter_stream_skew_ms
    drops = summary.total_dropped
    results = {
        "duration_s": config.duration_s, "width": config.width, "height": config.height,
        "ring_frames": config.ring_frames, "render_s": render_s,
        "wall_s": wall, "cpu_s": cpu, "cpu_cores": cores, "source_cpu_s": source_cpu_s,
        "source_cores": source_cpu_s / wall if wall > 0 else 0.0,
        "drops": drops, "worst_skew_ms": worst_skew,
        "worst_p99_skew_ms": max(s["p99_skew_ms"] for s in streams.values()),
        "size_bytes": size_bytes, "size_mb": size_bytes / 1e6,
        "bytes_per_min": size_bytes / config.duration_s * 60, "mb_per_min": size_bytes / 1e6 / config.duration_s * 60,
        "realtime": realtime, "streams": streams,
        "goals": {
            "drops": {"value": drops, "goal": f"== {GOAL_DROPS}", "pass": drops == GOAL_DROPS},
            "cpu_cores": {"value": cores, "goal": f"<= {GOAL_CORES}", "pass": cores <= GOAL_CORES},
            "worst_skew_ms": {"value": worst_skew, "goal": f"<= {GOAL_SKEW_MS}", "pass": worst_skew <= GOAL_SKEW_MS},
        },
    }
    if stalls is not None:
        results["machine_stalls"] = stall_attribution(np.asarray(stamps, np.int64).reshape(-1, 2), stamp_topics,
                                                      stalls)
    return results


def stall_attribution(stamps: np.ndarray, topics: list[str], stalls: machine_stalls.StallReport,
                      listed: int = 5) -> dict:
    """Each sample's skew less the time some CPU was stalled within it: what the recorder itself added. The `listed`
    samples with the most of it are named (time into the recording, topic), to find what delayed them."""
    merged = stalls.merged_ns + clock.monotonic_to_clock_ns(0)  # CLOCK_MONOTONIC -> the recorder's clock: an offset
    raw_ms = np.abs(stamps[:, 1] - stamps[:, 0]) / 1e6 if len(stamps) else np.zeros(0)
    own_ms = machine_stalls.lateness_outside_stalls(stamps[:, 0], stamps[:, 1], merged) / 1e6 if len(stamps) \
        else np.zeros(0)
    worst_own = float(own_ms.max()) if len(own_ms) else 0.0
    start_ns = int(stamps[:, 0].min()) if len(stamps) else 0
    worst = [{"t_s": (int(stamps[i, 0]) - start_ns) / 1e9, "topic": topics[i], "skew_ms": float(raw_ms[i]),
              "outside_stalls_ms": float(own_ms[i]), "due_ns": int(stamps[i, 0]), "stamped_ns": int(stamps[i, 1])}
             for i in np.argsort(-own_ms)[:listed] if own_ms[i] > GOAL_SKEW_MS]
    return {
        "realtime": stalls.realtime, "stalls": stalls.count, "worst_stall_ms": stalls.worst_ms,
        "stalled_ms": stalls.stalled_ms, "stalled_fraction": stalls.stalled_fraction, "steal_ms": stalls.steal_ms,
        "samples_over_goal": int((raw_ms > GOAL_SKEW_MS).sum()),
        "samples_over_goal_outside_stalls": int((own_ms > GOAL_SKEW_MS).sum()),
        "worst_skew_outside_stalls_ms": worst_own,
        "p99_skew_outside_stalls_ms": float(np.percentile(own_ms, 99)) if len(own_ms) else 0.0,
        "goal": {"value": worst_own, "goal": f"<= {GOAL_SKEW_MS}", "pass": worst_own <= GOAL_SKEW_MS,
                 "valid": stalls.realtime},
        "description": stalls.describe(),
        "worst_outside_stalls": worst,
    }


def machine_wakeup_floor(seconds: float, realtime_priority: int, period_s: float = 0.001) -> dict:
    """How late this machine wakes a thread that does nothing else: a thread at the device loops' priority
    (SCHED_FIFO where allowed) sleeps ``period_s`` over and over and records how much later than asked it wakes.
    Measured alone, before the recorder runs, it is the anchor for the recorder's worst stamp skew: a device loop is
    stamped on waking, so no recorder can be stamped more steadily than the machine wakes a thread (a VM whose vCPU
    the host pauses for 6 ms shows 6 ms here, with Python, GIL and recorder out of the picture)."""
    lateness_ms: list[float] = []
    granted = []

    def probe():
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(realtime_priority))
            granted.append(True)
        except (OSError, AttributeError):
            granted.append(False)
        end = time.perf_counter() + seconds
        while time.perf_counter() < end:
            t = time.perf_counter()
            time.sleep(period_s)
            lateness_ms.append((time.perf_counter() - t - period_s) * 1e3)

    thread = threading.Thread(target=probe, name="wakeup-floor")
    thread.start()
    thread.join()
    late = np.asarray(lateness_ms)
    return {"seconds": seconds, "wakeups": len(late), "realtime": bool(granted and granted[0]),
            "max_ms": float(late.max()) if len(late) else 0.0,
            "p99_ms": float(np.percentile(late, 99)) if len(late) else 0.0,
            "over_goal": int((late > GOAL_SKEW_MS).sum())}


def bench_sim(seconds: float) -> dict:
    os.environ.setdefault("MUJOCO_GL", "egl")
    from adaptac_collect.sim import SimRig, SimRigConfig

    results = {}
    config = SimRigConfig()
    rig = SimRig(config)
    start = time.monotonic()
    rig.advance(seconds)  # lockstep: physics + camera + sensors as fast as the CPU allows
    results["lockstep_rtf"] = seconds / (time.monotonic() - start)
    rig.close()
    physics = SimRig(config)
    steps = int(seconds / physics.model.opt.timestep)
    import mujoco

    start = time.monotonic()
    for _ in range(steps):
        mujoco.mj_step(physics.model, physics.data)
    results["physics_only_rtf"] = seconds / (time.monotonic() - start)
    results["physics_hz"] = 1.0 / physics.model.opt.timestep
    physics.close()
    return results


def cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def format_table(r: dict) -> str:
    lines = [
        f"recorder, replayed {r['width']}x{r['height']} RGB-D 30 Hz + tactile/hand/arm 100 Hz: "
        f"{r['duration_s']:.1f} s of samples, recorded in {r['wall_s']:.2f} s wall "
        f"(ring of {r['ring_frames']} frames pre-rendered in {r['render_s']:.1f} s, not timed)",
        f"{'metric':36s} {'value':>12s} {'goal':>10s} {'result':>7s}",
    ]
    g = r["goals"]
    verdict = {True: "PASS", False: "FAIL"}
    lines.append(f"{'drops':36s} {r['drops']:12d} {g['drops']['goal']:>10s} {verdict[g['drops']['pass']]:>7s}")
    lines.append(f"{'recorder process CPU (cores)':36s} {r['cpu_cores']:12.3f} {g['cpu_cores']['goal']:>10s} "
                 f"{verdict[g['cpu_cores']['pass']]:>7s}")
    lines.append(f"{'  of which the replayed sources':36s} {r['source_cores']:12.4f}")
    lines.append(f"{'worst stamp skew (ms)':36s} {r['worst_skew_ms']:12.2f} {g['worst_skew_ms']['goal']:>10s} "
                 f"{verdict[g['worst_skew_ms']['pass']]:>7s}")
    lines.append(f"{'  worst p99 stamp skew (ms)':36s} {r['worst_p99_skew_ms']:12.2f}")
    lines.append(f"{'MB per minute':36s} {r['mb_per_min']:12.1f} {'report':>10s}")
    lines.append(f"{'bytes per minute':36s} {r['bytes_per_min']:12.0f} {'report':>10s}")
    lines.append(f"device loops with SCHED_FIFO priority: {r['realtime']} (denied = no CAP_SYS_NICE: skew then grows)")
    lines.append("")
    lines.append(f"{'topic':22s} {'expected':>8s} {'received':>8s} {'written':>8s} {'dropped':>7s} {'target Hz':>9s} "
                 f"{'rate Hz':>8s} {'p99 skew ms':>11s} {'max skew ms':>11s}")
    for topic, s in r["streams"].items():
        lines.append(f"{topic:22s} {s['expected']:8d} {s['received']:8d} {s['written']:8d} {s['dropped']:7d} "
                     f"{s['target_hz']:9.1f} {s['rate_hz']:8.2f} {s['p99_skew_ms']:11.2f} {s['max_skew_ms']:11.2f}")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--duration", "--seconds", dest="duration", type=float, default=60.0,
                        help="seconds of samples each stream delivers (default 60)")
    parser.add_argument("--no-sim", action="store_true", help="skip the sim rig's real-time factor")
    parser.add_argument("--width", type=int, default=1280)
    parser.add_argument("--height", type=int, default=720)
    parser.add_argument("--ring", type=int, default=ReplayConfig.ring_frames, help="distinct camera frames replayed")
    parser.add_argument("--json", type=Path, help="also write the figures to this file")
    parser.add_argument("--background-niceness", type=int, default=RecorderConfig.background_niceness,
                        help="niceness of the recorder's encoders and writer (RecorderConfig.background_niceness)")
    parser.add_argument("--depth-encoding", choices=codec.DEPTH_ENCODINGS, default=RecorderConfig.depth_encoding,
                        help="how depth is written (RecorderConfig.depth_encoding): raw 16UC1 or 16-bit PNG")
    parser.add_argument("--floor-seconds", type=float, default=None,
                        help="seconds of the machine's own wake-up lateness probe before the run (default: the "
                             "duration, at most 20; 0 = skip)")
    parser.add_argument("--live-view", action="store_true",
                        help="with the live view on (viewer.live.LiveView, as `record --view`), its stream saved to a "
                             "temporary .rrd by the view's own process: no viewer window")
    parser.add_argument("--no-stall-monitor", action="store_true",
                        help="do not run the machine stall monitor beside the recording (benchmarks/machine_stalls.py: "
                             "one real-time probe process per CPU; it splits each sample's skew into the time the "
                             "machine took a CPU away and what the recorder added)")
    args = parser.parse_args(argv)
    if not (args.duration > 0 and math.isfinite(args.duration)):
        parser.error("--duration must be a positive number of seconds")
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    machine = (f"machine: {os.cpu_count()} cores, {cpu_model()}, no GPU used; python {platform.python_version()}; "
               f"{time.strftime('%Y-%m-%d %H:%M')}; load average {load:.2f} at start")
    print(machine, flush=True)
    print(f"depth encoding: {args.depth_encoding}", flush=True)
    config = ReplayConfig(duration_s=args.duration, width=args.width, height=args.height, ring_frames=args.ring)
    floor_s = min(args.duration, 20.0) if args.floor_seconds is None else args.floor_seconds
    floor = machine_wakeup_floor(floor_s, RecorderConfig().device_realtime_priority) if floor_s > 0 else None
    with tempfile.TemporaryDirectory() as tmp:
        recorder_config = dataclasses.replace(RecorderConfig(), background_niceness=args.background_niceness,
                                              depth_encoding=args.depth_encoding)
        view = None
        if args.live_view:
            from viewer.live import LiveView

            view = LiveView(f"save:{Path(tmp) / 'view'}", announce=lambda _line: None)
        monitor = None if args.no_stall_monitor else machine_stalls.MachineStallMonitor(
            recorder_config.device_realtime_priority)
        results = bench_recorder(config, Path(tmp), recorder_config, taps=[view] if view else None,
                                 stall_monitor=monitor)
        if view is not None:
            view.close()
            view_cores = view.cpu_s / results["wall_s"] if results["wall_s"] > 0 else 0.0
            results["live_view"] = {"shown": view.shown, "dropped": view.dropped, "thinned": view.thinned,
                                    "process_cores": view_cores, "error": repr(view.error) if view.error else ""}
            print(f"live view on: {view.shown} messages shown, {view.dropped} dropped by the view (its own copies), "
                  f"{view.thinned} camera images thinned; the view's own process {view_cores:.3f} cores over the "
                  "recording (Rerun's threads included; not in the recorder process's figure below, which has the "
                  "view's feeder thread)", flush=True)
    results["background_niceness"] = args.background_niceness
    results["depth_encoding"] = args.depth_encoding
    results["machine"] = machine
    print()
    print(format_table(results), flush=True)
    if floor is not None:
        results["wakeup_floor"] = floor
        ratio = results["worst_skew_ms"] / floor["max_ms"] if floor["max_ms"] > 0 else float("nan")
        print(f"\nanchor, this machine's own wake-up lateness ({floor['wakeups']} sleeps of 1 ms in "
              f"{floor['seconds']:g} s, one thread, {'SCHED_FIFO' if floor['realtime'] else 'normal priority'}, "
              f"before the run): worst {floor['max_ms']:.2f} ms, p99 {floor['p99_ms']:.2f} ms, "
              f"{floor['over_goal']} wake-ups later than {GOAL_SKEW_MS:g} ms; recorder's worst skew / machine's "
              f"worst lateness = {ratio:.2f}", flush=True)
    if "machine_stalls" in results:
        m = results["machine_stalls"]
        verdict = "PASS" if m["goal"]["pass"] else "FAIL"
        if not m["goal"]["valid"]:
            verdict += " (not valid: the probes did not get SCHED_FIFO or their CPU)"
        print(f"\nmachine stalls during the recording, {m['description']}")
        print(f"{'worst skew outside machine stalls (ms)':40s} {m['worst_skew_outside_stalls_ms']:8.2f} "
              f"{'<= ' + format(GOAL_SKEW_MS, 'g'):>8s} {verdict}")
        print(f"{'  p99 outside machine stalls (ms)':40s} {m['p99_skew_outside_stalls_ms']:8.2f}")
        print(f"{'samples over the goal: all / outside':40s} {m['samples_over_goal']:8d} / "
              f"{m['samples_over_goal_outside_stalls']}", flush=True)
        for w in m["worst_outside_stalls"]:
            print(f"  over the goal outside stalls: {w['t_s']:8.3f} s into the run, {w['topic']}, skew "
                  f"{w['skew_ms']:.2f} ms, {w['outside_stalls_ms']:.2f} ms of it outside stalls", flush=True)
    if not args.no_sim:
        s = bench_sim(min(args.duration, 10.0))
        results["sim"] = s
        print(f"\nsim rig (physics {s['physics_hz']:.0f} Hz, camera 30 Hz 640x480, sensors 100 Hz)")
        print(f"{'lockstep real-time factor':36s} {s['lockstep_rtf']:12.2f} {'>= 1':>10s}")
        print(f"{'physics-only real-time factor':36s} {s['physics_only_rtf']:12.2f}")
    if args.json is not None:
        args.json.write_text(json.dumps(results, indent=2))
    return results


if __name__ == "__main__":
    main()
