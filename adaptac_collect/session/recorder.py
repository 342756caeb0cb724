"""The recorder: every device on its own loop, encoding and disk off those loops, every drop counted.

    device loop (one thread per device) --> bounded queue --> writer thread (protobuf + MCAP chunk compression)
    camera loop --> bounded frame queue --> encoder thread (JPEG, depth) --> same writer queue
    control loop (scripted operator / teleop / policy) --> commands to devices, and /hand/command, /arm/command, /action

A device loop never blocks on a queue: when one is full the sample is dropped and counted. Timestamps are taken by the
devices on receipt (process clock), so queueing delay never shows up as skew. `/recorder/stats` is written every
`stats_interval_s`. `stop()` drains every queue and closes the file; on a fatal writer error the `.recording` file is
kept for `repair`.
"""

from __future__ import annotations

import gc
import math
import os
import queue
import sys
import threading
import time
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import scipy.spatial.transform  # noqa: F401 - loaded up front, not in a device loop on its first arm sample

from adaptac_collect import clock
from adaptac_collect.contract import codec
from adaptac_collect.contract import schema
from adaptac_collect.session.controllers import Command, Controller
from adaptac_collect.session.malloc_trim import MallocTrimmer
from adaptac_collect.devices.base import Camera, DeviceDisconnected, DeviceTimeout
from adaptac_collect.contract.writer import EpisodeWriter, WriterConfig
from adaptac_collect.devices.rig import RigDevices
from adaptac_collect.errors import AdaptacError

_STOP = object()


class RecordingError(AdaptacError, RuntimeError):
    """The recording had to stop (disk full, no permission); what was recorded is kept for `repair`."""


def _raise_thread_priority(realtime_priority: int) -> bool:
    """Give the calling thread a real-time (SCHED_FIFO) priority, so the OS wakes it on time even when both cores are
    busy encoding. Needs CAP_SYS_NICE (root, or `ulimit -r`); without it the thread keeps its normal priority."""
    if realtime_priority <= 0 or not hasattr(os, "sched_setscheduler"):
        return False
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(realtime_priority))  # 0 = this thread on Linux
        return True
    except (OSError, AttributeError):
        return False


def _drop_realtime_priority() -> None:
    try:
        os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
    except (OSError, AttributeError):
        pass


class _SpinGuard:
    """A real-time thread must sleep most of the time. One that returns more than `max_rate_hz` samples a second
    (a device read that never blocks, a replay played as fast as possible) goes back to normal priority, so it can't
    starve the encoders and the writer."""

    def __init__(self, realtime: bool, max_rate_hz: float):
        self.realtime = realtime
        self._max = max_rate_hz
        self._window_start = time.monotonic()
        self._count = 0

    def tick(self) -> None:
        if not self.realtime:
            return
        self._count += 1
        now = time.monotonic()
        if now - self._window_start >= 1.0:
            if self._count / (now - self._window_start) > self._max:
                _drop_realtime_priority()
                self.realtime = False
            self._window_start, self._count = now, 0


def _lower_thread_priority(niceness: int) -> None:
    """Make the calling thread yield the CPU to the device loops (Linux: per-thread nice); no-op elsewhere."""
    if niceness <= 0 or not hasattr(os, "setpriority"):
        return
    try:
        os.setpriority(os.PRIO_PROCESS, threading.get_native_id(), niceness)
    except OSError:
        pass


@dataclass(frozen=True)
class RecorderConfig:
    writer_queue_capacity: int = 2048  # messages waiting for the writer thread
    frame_queue_capacity: int = 8  # raw camera frames waiting for encoding, per camera
    read_timeout_s: float = 0.5
    stats_interval_s: float = 1.0
    jpeg_quality: int = codec.DEFAULT_JPEG_QUALITY
    # Lossless depth on disk: "raw" (foxglove.RawImage 16UC1) or "png" (16-bit PNG in foxglove.CompressedImage,
    # encoded in the encoder threads); the default is chosen by measurement (BENCHMARKS.md, "Depth encoding").
    depth_encoding: str = codec.DEFAULT_DEPTH_ENCODING
    control_rate_hz: float = 30.0
    # Encoders and the writer run at this niceness so that on a busy 2-core machine the OS wakes the device loops
    # first: they stamp samples on receipt, so their wake-up latency is the recorded skew.
    background_niceness: int = 10
    # Device loops ask for this SCHED_FIFO priority (1-99; 0 = off). They sleep almost all the time, so this costs the
    # machine nothing, and a woken loop no longer waits for a core behind the encoders. Ignored without permission.
    device_realtime_priority: int = 10
    realtime_max_rate_hz: float = 2000.0  # a device loop reading faster than this drops back to normal priority
    # A device loop woken by its sample still needs the GIL; Python hands it over only every switch interval (5 ms by
    # default) while the writer runs Python code. A shorter interval bounds that wait, i.e. the stamp skew.
    gil_switch_interval_s: float = 0.0005
    # A full garbage collection walks every tracked object with the GIL held: with a live view (Rerun, pyarrow) in
    # the process, ~120k objects, 37-80 ms measured, a stall of every device loop. The objects that exist when the
    # recording starts are collected once and then frozen out of the collector's reach (gc.freeze) until it stops;
    # collections during the recording walk only what the recording itself allocates.
    freeze_gc_while_recording: bool = True
    # protobuf (upb) calls malloc_trim(0) with the GIL held after every 10,000 freed arena blocks (~every 10 s here):
    # 7-8 ms of every device loop waiting. Trimming this often from a thread of our own, with the GIL released, leaves
    # it nothing to do (session/malloc_trim.py). 0 = off.
    malloc_trim_interval_s: float = 0.25
    writer: WriterConfig = field(default_factory=WriterConfig)

    def __post_init__(self):
        codec.check_depth_encoding(self.depth_encoding)


@dataclass
class StreamCounters:
    topic: str
    received: int = 0
    written: int = 0
    dropped: int = 0
    timeouts: int = 0
    nan_samples: int = 0
    errors: int = 0
    last_error: str = ""
    disconnected: bool = False
    max_queue_depth: int = 0
    device: object = None
    window_start_ns: int = 0
    window_count: int = 0
    rate_hz: float = 0.0

    dropped_before_start: int = 0  # the device's count when this recording started (it may have run before)

    def device_total_dropped(self) -> int:
        if self.device is None:
            return 0
        counter = getattr(self.device, "dropped_samples", None)
        return int(counter() if callable(counter) else getattr(self.device, "dropped", 0) or 0)

    def device_dropped(self) -> int:
        """Samples the device lost during this recording."""
        return max(0, self.device_total_dropped() - self.dropped_before_start)


class Recorder:
    def __init__(
        self,
        episode_path: str | Path,
        info: schema.EpisodeInfo,
        devices: RigDevices,
        controller: Controller | None = None,
        config: RecorderConfig = RecorderConfig(),
        calibration: dict | None = None,
        robot: dict[str, str] | None = None,
        hand_model_urdf: str | None = None,
        static_transforms: list[tuple[str, str, np.ndarray]] | None = None,
        clock_ns: Callable[[], int] = clock.now_ns,
        taps: list | None = None,
    ):
        # The recording's clock: the process clock, or a lockstep rig's sim clock (then stats, the repeated /tf and
        # the end record are stamped on the episode's own timeline, whatever the wall clock does).
        self._now = clock_ns
        self.config = config
        self.devices = devices
        self.controller = controller
        self._writer = EpisodeWriter(episode_path, info, calibration, robot, hand_model_urdf, config.writer)
        # Taps (the live view) see each message after it is written, on the writer thread; `offer` never blocks.
        self._taps = list(taps or [])
        self._tap_episode = (Path(episode_path), info, calibration or {}, hand_model_urdf)
        self._writer_queue: queue.Queue = queue.Queue(maxsize=config.writer_queue_capacity)
        self._frame_queues = {name: queue.Queue(maxsize=config.frame_queue_capacity) for name in devices.cameras}
        self._stop = threading.Event()
        self._producers: list[threading.Thread] = []
        self._encoders: list[threading.Thread] = []
        self._writer_thread: threading.Thread | None = None
        self._streams: dict[str, StreamCounters] = {}
        self._lock = threading.Lock()
        self._static_transforms = static_transforms or []
        self._started_ns = 0
        self._cpu_start = 0.0
        self.error: BaseException | None = None
        self.episode_path: Path | None = None
        self._last_stats_message = None
        self._apply_counters: dict | None = None
        self.end_record_extra: dict[str, str] = {}  # added to the end record (the session's pacing, the policy's plans)
        self.realtime_loops = {"granted": 0, "denied": 0}  # device loops that got / didn't get SCHED_FIFO
        self._froze_gc = False  # this recording froze the collector's view of the objects at start
        self._trimmer = MallocTrimmer(self.config.malloc_trim_interval_s, self.config.background_niceness)

    # ---- bookkeeping -------------------------------------------------------------------------------------------
    def _note_priority(self, granted: bool) -> None:
        with self._lock:
            self.realtime_loops["granted" if granted else "denied"] += 1

    def _counters(self, topic: str, device=None) -> StreamCounters:
        with self._lock:
            counters = self._streams.get(topic)
            if counters is None:
                counters = self._streams[topic] = StreamCounters(topic, device=device)
            return counters

    def _enqueue(self, topic: str, message, log_ns: int, publish_ns: int, counters: StreamCounters) -> None:
        try:
            self._writer_queue.put_nowait((topic, message, log_ns, publish_ns, counters))
        except queue.Full:
            counters.dropped += 1

    # ---- device loops ------------------------------------------------------------------------------------------
    def _device_loop(self, device, read: Callable, topic: str, to_messages: Callable) -> None:
        realtime = _raise_thread_priority(self.config.device_realtime_priority)
        self._note_priority(realtime)
        guard = _SpinGuard(realtime, self.config.realtime_max_rate_hz)
        counters = self._counters(topic, device)
        stream_counters = {topic: counters}  # derived topics' counters, looked up once (not under the lock per sample)
        while not self._stop.is_set():
            guard.tick()
            try:
                sample = read(self.config.read_timeout_s)
            except DeviceTimeout:
                counters.timeouts += 1
                continue
            except DeviceDisconnected:
                counters.disconnected = True
                return
            counters.received += 1
            for out_topic, message in to_messages(sample, counters):
                # A derived message (/tf from an arm state) is counted, and dropped, on its own stream.
                out_counters = stream_counters.get(out_topic)
                if out_counters is None:
                    out_counters = stream_counters[out_topic] = self._counters(out_topic)
                if out_counters is not counters:
                    out_counters.received += 1
                self._enqueue(out_topic, message, sample.host_time_ns, sample.device_time_ns, out_counters)

    def _camera_loop(self, name: str, camera: Camera) -> None:
        realtime = _raise_thread_priority(self.config.device_realtime_priority)
        self._note_priority(realtime)
        guard = _SpinGuard(realtime, self.config.realtime_max_rate_hz)
        counters = self._counters(schema.camera_color_topic(name), camera)
        frames = self._frame_queues[name]
        while not self._stop.is_set():
            guard.tick()
            try:
                frame = camera.read(self.config.read_timeout_s)
            except DeviceTimeout:
                counters.timeouts += 1
                continue
            except DeviceDisconnected:
                counters.disconnected = True
                self._counters(schema.camera_depth_topic(name)).disconnected = True
                break
            counters.received += 1
            try:
                frames.put_nowait(frame)
            except queue.Full:
                counters.dropped += 1
            counters.max_queue_depth = max(counters.max_queue_depth, frames.qsize())
        frames.put(_STOP)

    def _encoder_loop(self, name: str) -> None:
        frames = self._frame_queues[name]
        color_topic, depth_topic = schema.camera_color_topic(name), schema.camera_depth_topic(name)
        color_counters = self._counters(color_topic)
        depth_counters = self._counters(depth_topic, self.devices.cameras[name])
        frame_id = schema.camera_frame(name)
        niceness = self.config.background_niceness
        _lower_thread_priority(niceness)
        # Depth is encoded on a second thread beside the colour JPEG (OpenCV releases the GIL): a 720p PNG costs about
        # twice the JPEG, so one thread doing both in turn falls behind 30 Hz on a busy 2-core machine.
        with ThreadPoolExecutor(1, thread_name_prefix=f"depth-encoder-{name}", initializer=_lower_thread_priority,
                                initargs=(niceness,)) as depth_encoder:
            while True:
                frame = frames.get()
                if frame is _STOP:
                    return
                depth_job = None if frame.depth is None else depth_encoder.submit(
                    codec.encode_depth_for_writing, frame.depth, frame.host_time_ns, frame_id, self.config.depth_encoding)
                color = codec.encode_color(frame.color, frame.host_time_ns, frame_id, self.config.jpeg_quality)
                self._enqueue(color_topic, color, frame.host_time_ns, frame.device_time_ns, color_counters)
                if depth_job is not None:
                    depth_counters.received += 1
                    self._enqueue(depth_topic, depth_job.result(), frame.host_time_ns, frame.device_time_ns,
                                  depth_counters)

    def _control_loop(self) -> None:
        # The tick sleeps most of the time (a policy plans on its own thread): like the device loops, it asks for
        # real-time priority, so its period holds while encoders and a planner keep both cores busy.
        self._note_priority(_raise_thread_priority(self.config.device_realtime_priority))
        period = 1.0 / self.control_rate_hz(self.controller)
        hand_names = self.devices.hand.joint_names if self.devices.hand is not None else ()
        counters = {t: self._counters(t) for t in (schema.TOPIC_HAND_COMMAND, schema.TOPIC_ARM_COMMAND,
                                                   schema.TOPIC_ACTION)}
        next_tick = time.monotonic()
        while not self._stop.is_set():
            now = self._now()
            try:
                command: Command | None = self.controller.step(now)
            except Exception as exc:  # noqa: BLE001 - a failing controller must not end the recording silently
                self._note_error(counters[schema.TOPIC_ACTION], f"controller failed: {exc!r}")
                command = None
            if command is not None:
                self._send(command, now, hand_names, counters)
            next_tick += period
            delay = next_tick - time.monotonic()
            if delay > 0:
                self._stop.wait(delay)
            else:
                next_tick = time.monotonic()  # fell behind: don't try to catch up with a burst

    def control_rate_hz(self, controller: Controller | None) -> float:
        """A controller with its own rate (the policy: 5 Hz) is ticked at it; the others at the recorder's."""
        rate = getattr(controller, "rate_hz", None)
        return float(rate) if rate else self.config.control_rate_hz

    def apply(self, command: Command | None, now_ns: int) -> None:
        """Send one command to the hand and arm and log it, as the control loop does: the lockstep session runner's
        way of driving the rig from its own thread (then the recorder has no controller of its own)."""
        if command is None:
            return
        hand_names = self.devices.hand.joint_names if self.devices.hand is not None else ()
        if self._apply_counters is None:
            self._apply_counters = {t: self._counters(t) for t in (schema.TOPIC_HAND_COMMAND,
                                                                    schema.TOPIC_ARM_COMMAND, schema.TOPIC_ACTION)}
        self._send(command, now_ns, hand_names, self._apply_counters)

    def received(self, topics: list[str]) -> int:
        """Samples the device loops have taken from the devices, over the given streams."""
        with self._lock:
            return sum(self._streams[t].received for t in topics if t in self._streams)

    def backlog(self) -> tuple[int, int]:
        """(most raw frames waiting for an encoder on any camera, messages waiting for the writer)."""
        frames = max((q.qsize() for q in self._frame_queues.values()), default=0)
        return frames, self._writer_queue.qsize()

    @property
    def frame_queue_capacity(self) -> int:
        return self.config.frame_queue_capacity

    @property
    def writer_queue_capacity(self) -> int:
        return self.config.writer_queue_capacity

    @staticmethod
    def _note_error(counters: StreamCounters, message: str) -> None:
        counters.errors += 1
        counters.last_error = message[:500]

    def _command(self, send, target: np.ndarray, counters: StreamCounters) -> np.ndarray | None:
        """Send one command; returns what the device actually applied (after its clamps), None if it failed."""
        if counters.disconnected:
            return None
        try:
            applied = send(target)
        except DeviceDisconnected as exc:
            counters.disconnected = True
            self._note_error(counters, str(exc))
            return None
        except Exception as exc:  # noqa: BLE001 - a fault (e-stop, bad target) is recorded; the loop goes on
            self._note_error(counters, str(exc))
            return None
        counters.received += 1
        return np.asarray(target if applied is None else applied, dtype=float)

    def _send(self, command: Command, now: int, hand_names, counters) -> None:
        hand_q = tcp = None
        if command.hand_q is not None and self.devices.hand is not None:
            hand_counters = counters[schema.TOPIC_HAND_COMMAND]
            hand_q = self._command(self.devices.hand.command, command.hand_q, hand_counters)
            if hand_q is not None:
                self._enqueue(schema.TOPIC_HAND_COMMAND, codec.joint_message(hand_names, now, hand_q), now, now,
                              hand_counters)
        if command.tcp_target is not None and self.devices.arm is not None:
            arm_counters = counters[schema.TOPIC_ARM_COMMAND]
            tcp = self._command(self.devices.arm.command_tcp, command.tcp_target, arm_counters)
            if tcp is not None:
                self._enqueue(schema.TOPIC_ARM_COMMAND, codec.arm_command_message(tcp, now), now, now, arm_counters)
        if tcp is not None and hand_q is not None:
            # The action actually commanded: after the devices' clamps and rate limits.
            counters[schema.TOPIC_ACTION].received += 1
            action = codec.action_message(codec.action_vector(tcp, hand_q), now, command.source)
            self._enqueue(schema.TOPIC_ACTION, action, now, now, counters[schema.TOPIC_ACTION])
        for extra in command.extra_messages:
            # (topic, message) is logged at this tick; (topic, message, log_ns, publish_ns) keeps its own stamps,
            # e.g. an operator frame logged at its capture time.
            topic, message = extra[0], extra[1]
            log_ns, publish_ns = (extra[2], extra[3]) if len(extra) == 4 else (now, now)
            extra_counters = self._counters(topic)
            extra_counters.received += 1
            self._enqueue(topic, message, log_ns, publish_ns, extra_counters)

    # ---- message builders for device samples -------------------------------------------------------------------
    @staticmethod
    def _tactile_messages(sample, counters):
        if not np.isfinite(sample.forces).all():
            counters.nan_samples += 1
            # Keep the values as recorded; the pads with NaN are marked invalid for every consumer.
            sample.valid = sample.valid & np.isfinite(sample.forces).all(axis=(1, 2))
        return [(schema.TOPIC_TACTILE, codec.tactile_message(sample))]

    def _hand_messages(self, sample, counters):
        if not np.isfinite(sample.position).all():
            counters.nan_samples += 1
        return [(schema.TOPIC_HAND_STATE, codec.hand_state_message(sample, self.devices.hand.joint_names))]

    @staticmethod
    def _arm_messages(sample, counters):
        if not np.isfinite(sample.tcp_pose).all():
            counters.nan_samples += 1
            return [(schema.TOPIC_ARM_STATE, codec.arm_state_message(sample))]
        tcp = codec.transforms_message(
            [(schema.FRAME_BASE, schema.FRAME_TCP, codec.pose7_to_matrix(sample.tcp_pose))], sample.host_time_ns
        )
        return [(schema.TOPIC_ARM_STATE, codec.arm_state_message(sample)), (schema.TOPIC_TF, tcp)]

    def _operator_messages(self, sample, counters):
        return [(schema.TOPIC_OPERATOR_HAND, codec.operator_hand_message(sample, self.devices.operator_camera))]

    # ---- writer ------------------------------------------------------------------------------------------------
    def _write_static(self, now: int) -> None:
        for name, camera in self.devices.cameras.items():
            self._writer.write(schema.camera_calibration_topic(name),
                               codec.calibration_message(camera.intrinsics, now, schema.camera_frame(name)), now, now)
        if self._static_transforms:
            self._writer.write(schema.TOPIC_TF, codec.transforms_message(self._static_transforms, now), now, now)

    def _stats_message(self, now: int):
        message = schema.RecorderStatsMsg(
            elapsed_s=(now - self._started_ns) / 1e9,
            bytes_written=self._writer.bytes_written,
            process_cpu_s=time.process_time() - self._cpu_start,
        )
        schema.stamp(message, now)
        depth = self._writer_queue.qsize()
        with self._lock:
            streams = list(self._streams.values())
        for c in streams:
            span = (now - c.window_start_ns) / 1e9 if c.window_start_ns else 0
            if span > 0:
                c.rate_hz = c.window_count / span
            c.window_start_ns, c.window_count = now, 0
            message.streams.add(
                topic=c.topic, received=c.received, written=c.written, dropped=c.dropped,
                device_dropped=c.device_dropped(), rate_hz=c.rate_hz, queue_depth=depth,
                max_queue_depth=c.max_queue_depth, timeouts=c.timeouts, nan_samples=c.nan_samples,
                disconnected=c.disconnected, errors=c.errors, last_error=c.last_error,
            )
        return message

    def _writer_loop(self) -> None:
        _lower_thread_priority(self.config.background_niceness)
        try:
            now = self._now()
            self._write_static(now)
            next_stats = now + int(self.config.stats_interval_s * 1e9)
            while True:
                try:
                    item = self._writer_queue.get(timeout=0.1)
                except queue.Empty:
                    item = None
                now = self._now()
                if now >= next_stats:
                    self._write_stats(now)
                    if self._static_transforms:
                        self._writer.write(schema.TOPIC_TF, codec.transforms_message(self._static_transforms, now),
                                           now, now)
                    next_stats = now + int(self.config.stats_interval_s * 1e9)
                if item is None:
                    continue
                if item is _STOP:
                    break
                topic, message, log_ns, publish_ns, counters = item
                data = message.SerializeToString()  # once: for the episode and for the taps
                self._writer.write_serialized(topic, message, data, log_ns, publish_ns)
                for tap in self._taps:
                    tap.offer(topic, message, data, log_ns)
                counters.written += 1
                counters.window_count += 1
                counters.max_queue_depth = max(counters.max_queue_depth, self._writer_queue.qsize())
            self._write_stats(self._now())
        except BaseException as exc:  # disk full, permission, ...: keep what is on disk, stop everything
            self.error = exc
            self._stop.set()
            self._writer.abort()

    def _write_stats(self, now: int) -> None:
        message = self._stats_message(now)
        self._last_stats_message = message
        data = message.SerializeToString()
        self._writer.write_serialized(schema.TOPIC_RECORDER_STATS, message, data, now, now)
        for tap in self._taps:
            tap.offer(schema.TOPIC_RECORDER_STATS, message, data, now)

    # ---- lifecycle ---------------------------------------------------------------------------------------------
    def start(self) -> None:
        if self.config.freeze_gc_while_recording:
            gc.collect()
            gc.freeze()
            self._froze_gc = True
        if self.config.gil_switch_interval_s > 0:
            sys.setswitchinterval(self.config.gil_switch_interval_s)  # process-wide; see RecorderConfig
        self._trimmer.start()
        self._started_ns = self._now()
        self._cpu_start = time.process_time()
        d = self.devices
        try:
            for device in d.all():
                device.start()
        except BaseException:
            # Nothing was recorded yet: leave no empty episode behind, and release what did start.
            if self._froze_gc:
                gc.unfreeze()
                self._froze_gc = False
            self._trimmer.stop()
            for device in d.all():
                try:
                    device.close()
                except Exception:  # noqa: BLE001
                    pass
            self._writer.discard_if_empty()
            raise
        joint_names = tuple(d.hand.joint_names) if d.hand is not None else ()
        for tap in self._taps:
            tap.begin_episode(*self._tap_episode, joint_names)
        for name, camera in d.cameras.items():
            self._counters(schema.camera_color_topic(name), camera)
        for device, topic in ((d.tactile, schema.TOPIC_TACTILE), (d.hand, schema.TOPIC_HAND_STATE),
                              (d.arm, schema.TOPIC_ARM_STATE), (d.operator, schema.TOPIC_OPERATOR_HAND)):
            if device is not None:
                self._counters(topic, device)
        with self._lock:
            for counters in self._streams.values():
                counters.dropped_before_start = counters.device_total_dropped()
        self._writer_thread = threading.Thread(target=self._writer_loop, name="recorder-writer", daemon=True)
        self._writer_thread.start()
        for name, camera in d.cameras.items():
            self._counters(schema.camera_depth_topic(name))  # the camera's own drops are counted on the colour stream
            self._spawn(self._producers, f"camera-{name}", self._camera_loop, name, camera)
            self._spawn(self._encoders, f"encoder-{name}", self._encoder_loop, name)
        if d.tactile is not None:
            self._spawn(self._producers, "tactile", self._device_loop, d.tactile, d.tactile.read,
                        schema.TOPIC_TACTILE, self._tactile_messages)
        if d.hand is not None:
            self._spawn(self._producers, "hand", self._device_loop, d.hand, d.hand.read_state,
                        schema.TOPIC_HAND_STATE, self._hand_messages)
        if d.arm is not None:
            self._spawn(self._producers, "arm", self._device_loop, d.arm, d.arm.read_state,
                        schema.TOPIC_ARM_STATE, self._arm_messages)
        if d.operator is not None:
            self._spawn(self._producers, "operator", self._device_loop, d.operator, d.operator.read,
                        schema.TOPIC_OPERATOR_HAND, self._operator_messages)
        if self.controller is not None:
            self.controller.reset()
            self._spawn(self._producers, "control", self._control_loop)

    @staticmethod
    def _spawn(group: list, name: str, target, *args) -> None:
        thread = threading.Thread(target=target, args=args, name=name, daemon=True)
        thread.start()
        group.append(thread)

    def run(self, duration_s: float, progress: Callable[[Recorder], None] | None = None,
            stop_event: threading.Event | tuple[threading.Event, ...] | None = None,
            progress_interval_s: float = 1.0, poll_s: float = 0.1) -> Path:
        """Record for `duration_s` (inf: until a stop event is set), calling `progress` about every second."""
        events = () if stop_event is None else stop_event if isinstance(stop_event, tuple) else (stop_event,)
        self.start()
        deadline = time.monotonic() + duration_s if math.isfinite(duration_s) else math.inf
        next_progress = time.monotonic() + progress_interval_s
        try:
            while time.monotonic() < deadline and not self._stop.is_set():
                if any(event.is_set() for event in events):
                    break
                if self._all_disconnected():
                    break
                time.sleep(min(poll_s, max(0.0, deadline - time.monotonic())))  # a stop key acts within poll_s
                if progress is not None and time.monotonic() >= next_progress:
                    progress(self)
                    next_progress = time.monotonic() + progress_interval_s
        finally:
            path = self.stop()
        return path

    def _all_disconnected(self) -> bool:
        """Every device loop has ended (each one ends only on DeviceDisconnected or stop)."""
        device_loops = [t for t in self._producers if t.name != "control"]
        return bool(device_loops) and not any(t.is_alive() for t in device_loops)

    def stop(self) -> Path:
        """Stop the loops, drain the queues, close the episode. Raises the writer's error, if it had one."""
        self._stop.set()
        for thread in self._producers:
            thread.join()
        for thread in self._encoders:
            thread.join()
        for device in self.devices.all():
            try:
                device.close()
            except Exception:  # noqa: BLE001 - closing must never lose the recording
                pass
        if self._writer_thread is not None:
            self._writer_queue.put(_STOP)
            self._writer_thread.join()
        for tap in self._taps:
            tap.end_episode()
        if self._froze_gc:
            gc.unfreeze()  # what the session set up may be collected again
            self._froze_gc = False
        self._trimmer.stop()
        if self.error is not None:
            raise RecordingError(
                f"recording stopped: {self.error}; what was recorded is kept in {self._writer.recording_path} "
                f"(run `adaptac-collect repair {self._writer.recording_path}`)"
            ) from self.error
        self.episode_path = self._writer.close(end_record=self._end_record())
        return self.episode_path

    def _end_record(self) -> dict[str, str]:
        with self._lock:
            streams = list(self._streams.values())
        end_ns = self._now()
        return {
            "end_time_ns": str(end_ns),
            "duration_s": f"{(end_ns - self._started_ns) / 1e9:.3f}",
            "total_dropped": str(sum(c.dropped + c.device_dropped() for c in streams)),
            "disconnected": ",".join(c.topic for c in streams if c.disconnected),
            "errors": "; ".join(f"{c.topic}: {c.errors} ({c.last_error})" for c in streams if c.errors),
            "realtime_device_loops": f"{self.realtime_loops['granted']} granted, {self.realtime_loops['denied']} denied",
            **self.end_record_extra,
            **(self.controller.end_record() if hasattr(self.controller, "end_record") else {}),
        }

    # ---- live view for progress --------------------------------------------------------------------------------
    def snapshot(self) -> dict[str, StreamCounters]:
        with self._lock:
            return dict(self._streams)

    @property
    def elapsed_s(self) -> float:
        return (self._now() - self._started_ns) / 1e9 if self._started_ns else 0.0
