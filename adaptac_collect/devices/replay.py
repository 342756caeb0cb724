"""Replay: an episode played back through the device interfaces, at recorded timing or as fast as possible.

One dispatcher thread reads the episode in log-time order and hands each sample to its device's queue. At recorded
timing a slow consumer loses samples (counted in `dropped`), as it would with hardware; as fast as possible the
dispatcher waits for the consumers of started devices instead, so nothing they read is lost (samples of devices
nobody started are dropped and counted). When the episode ends, reads raise DeviceDisconnected
once the queue is empty.
"""

from __future__ import annotations

import queue
import threading
import time
from dataclasses import dataclass

import numpy as np

from adaptac_collect import clock
from adaptac_collect.contract import codec
from adaptac_collect.contract import schema
from adaptac_collect.devices.base import (
    Arm,
    ArmState,
    Camera,
    CameraIntrinsics,
    DeviceDisconnected,
    DeviceTimeout,
    Hand,
    HandState,
    OperatorHandFrame,
    OperatorHandSource,
    RGBDFrame,
    TactileFrame,
    TactileSensor,
)
from adaptac_collect.contract.reader import Episode

_END = object()


@dataclass(frozen=True)
class ReplayConfig:
    realtime: bool = True  # False: as fast as the consumers read
    restamp: bool = True  # map the recorded times onto now (True) or keep the original stamps
    queue_capacity: int = 64
    speed: float = 1.0  # playback speed at recorded timing


class _ReplayDevice:
    def __init__(self, name: str, capacity: int):
        self.name = name
        self._queue: queue.Queue = queue.Queue(maxsize=capacity)
        self.dropped = 0
        self._ended = False
        self._start_playback = lambda: None  # set by the ReplayRig
        self.active = False  # someone reads this device: as-fast-as-possible playback waits for it

    def start(self) -> None:
        self.active = True
        self._start_playback()

    def _offer(self, item, block: bool, stop: threading.Event) -> None:
        if not (block and self.active):  # nobody reads a device that was never started: don't wait for it
            try:
                self._queue.put_nowait(item)
            except queue.Full:
                self.dropped += 1
            return
        while not stop.is_set():
            try:
                self._queue.put(item, timeout=0.1)
                return
            except queue.Full:
                continue

    def _end(self) -> None:
        while True:
            try:
                self._queue.put(_END, timeout=0.1)
                return
            except queue.Full:
                try:
                    self._queue.get_nowait()  # the consumer is gone or slow: make room for the end marker
                except queue.Empty:
                    pass

    def _take(self, timeout_s: float):
        self.start()
        if self._ended:
            raise DeviceDisconnected(f"replay {self.name}: the episode has ended")
        try:
            item = self._queue.get(timeout=timeout_s)
        except queue.Empty:
            raise DeviceTimeout(f"replay {self.name}: no sample within {timeout_s} s") from None
        if item is _END:
            self._ended = True
            raise DeviceDisconnected(f"replay {self.name}: the episode has ended")
        return item

    def close(self) -> None:
        self._ended = True


class ReplayCamera(_ReplayDevice, Camera):
    def __init__(self, name: str, intrinsics: CameraIntrinsics, base_from_camera: np.ndarray, capacity: int):
        super().__init__(name, capacity)
        self._intrinsics = intrinsics
        self._base_from_camera = base_from_camera

    @property
    def intrinsics(self) -> CameraIntrinsics:
        return self._intrinsics

    @property
    def extrinsics_base_from_camera(self) -> np.ndarray:
        return self._base_from_camera

    def read(self, timeout_s: float) -> RGBDFrame:
        return self._take(timeout_s)


class ReplayTactile(_ReplayDevice, TactileSensor):
    def read(self, timeout_s: float) -> TactileFrame:
        return self._take(timeout_s)


class ReplayHand(_ReplayDevice, Hand):
    def __init__(self, name: str, joint_names: tuple[str, ...], capacity: int):
        super().__init__(name, capacity)
        self._joint_names = joint_names
        self.last_command: np.ndarray | None = None

    @property
    def joint_names(self) -> tuple[str, ...]:
        return self._joint_names

    def read_state(self, timeout_s: float) -> HandState:
        return self._take(timeout_s)

    def command(self, joint_positions: np.ndarray) -> None:
        self.last_command = np.asarray(joint_positions, float)  # replay cannot act; kept for inspection


class ReplayArm(_ReplayDevice, Arm):
    last_command: np.ndarray | None = None

    def read_state(self, timeout_s: float) -> ArmState:
        return self._take(timeout_s)

    def command_tcp(self, tcp_pose: np.ndarray) -> None:
        self.last_command = np.asarray(tcp_pose, float)


class ReplayOperator(_ReplayDevice, OperatorHandSource):
    def read(self, timeout_s: float) -> OperatorHandFrame:
        return self._take(timeout_s)


class ReplayRig:
    """Devices fed from one episode. `start()` begins playback (idempotent); devices start it on first use too."""

    def __init__(self, episode_path, config: ReplayConfig = ReplayConfig()):
        self.config = config
        self.episode = Episode(episode_path)
        topics = self.episode.topics()
        capacity = config.queue_capacity
        self.cameras: dict[str, ReplayCamera] = {}
        calibration = self.episode.calibration
        for topic in topics:
            if topic.startswith("/camera/") and topic.endswith("/color"):
                name = topic.split("/")[2]
                self.cameras[name] = ReplayCamera(name, *self._camera_calibration(name, calibration), capacity)
        self.tactile = ReplayTactile("tactile", capacity) if schema.TOPIC_TACTILE in topics else None
        self.hand = None
        if schema.TOPIC_HAND_STATE in topics:
            first = next(self.episode.messages(schema.TOPIC_HAND_STATE)).message
            self.hand = ReplayHand("hand", tuple(first.names), capacity)
        self.arm = ReplayArm("arm", capacity) if schema.TOPIC_ARM_STATE in topics else None
        self.operator = ReplayOperator("operator", capacity) if schema.TOPIC_OPERATOR_HAND in topics else None
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._lock = threading.Lock()
        for device in self.devices():
            device._start_playback = self.start

    def _camera_calibration(self, name: str, calibration: dict) -> tuple[CameraIntrinsics, np.ndarray]:
        entry = calibration.get(f"camera/{name}")
        if entry is not None:
            intrinsics = CameraIntrinsics(entry["width"], entry["height"], entry["fx"], entry["fy"], entry["cx"],
                                          entry["cy"], entry["distortion_model"], tuple(entry["distortion"]),
                                          entry["depth_scale_m"])
            return intrinsics, np.asarray(entry["base_from_camera"])
        message = next(self.episode.messages(schema.camera_calibration_topic(name)), None)
        if message is None:
            raise ValueError(f"{self.episode.path}: camera {name} has no calibration; cannot replay it")
        return codec.intrinsics_from_calibration(message.message, 0.001), np.eye(4)

    def devices(self) -> list:
        return [*self.cameras.values(), *(d for d in (self.tactile, self.hand, self.arm, self.operator) if d)]

    def start(self) -> None:
        with self._lock:
            if self._thread is None:
                self._thread = threading.Thread(target=self._dispatch, name="replay", daemon=True)
                self._thread.start()

    def _dispatch(self) -> None:
        block = not self.config.realtime
        first_log = self.episode.window_ns[0]
        wall_start = time.monotonic()
        now_start = clock.now_ns()
        pending_color: dict[str, tuple] = {}
        index = dict.fromkeys(self.cameras, 0)

        def stamps(log_ns: int, publish_ns: int) -> tuple[int, int]:
            if not self.config.restamp:
                return log_ns, publish_ns
            host = now_start + int((log_ns - first_log) / self.config.speed)
            return host, host + (publish_ns - log_ns)

        try:
            for sample in self.episode.messages():
                if self._stop.is_set():
                    break
                if self.config.realtime:
                    due = wall_start + (sample.log_time_ns - first_log) / 1e9 / self.config.speed
                    delay = due - time.monotonic()
                    if delay > 0 and self._stop.wait(delay):
                        break
                host, device = stamps(sample.log_time_ns, sample.publish_time_ns)
                topic, message = sample.topic, sample.message
                if topic.startswith("/camera/"):
                    name, kind = topic.split("/")[2], topic.split("/")[3]
                    camera = self.cameras.get(name)
                    if camera is None:
                        continue
                    if kind == "color":
                        if name in pending_color:  # colour-only camera: the previous frame has no depth
                            color, h, d = pending_color.pop(name)
                            camera._offer(RGBDFrame(color, None, h, d, index[name]), block, self._stop)
                            index[name] += 1
                        pending_color[name] = (codec.decode_color(message), host, device)
                    elif kind == "depth" and name in pending_color:
                        color, h, d = pending_color.pop(name)
                        camera._offer(RGBDFrame(color, codec.decode_depth(message).copy(), h, d, index[name]), block,
                                      self._stop)
                        index[name] += 1
                elif topic == schema.TOPIC_TACTILE and self.tactile is not None:
                    forces, valid = codec.tactile_from_message(message)
                    self.tactile._offer(TactileFrame(forces, valid, host, device), block, self._stop)
                elif topic == schema.TOPIC_HAND_STATE and self.hand is not None:
                    names = self.hand.joint_names
                    index_of = {n: i for i, n in enumerate(message.names)}
                    order = [index_of[n] for n in names]
                    state = HandState(np.asarray(message.position)[order],
                                      np.asarray(message.velocity)[order] if message.velocity else np.zeros(len(names)),
                                      np.asarray(message.effort)[order] if message.effort else np.zeros(len(names)),
                                      host, device)
                    self.hand._offer(state, block, self._stop)
                elif topic == schema.TOPIC_ARM_STATE and self.arm is not None:
                    state = ArmState(np.asarray(message.tcp_pose), np.asarray(message.joint_positions),
                                     np.asarray(message.external_wrench), host, device)
                    self.arm._offer(state, block, self._stop)
                elif topic == schema.TOPIC_OPERATOR_HAND and self.operator is not None:
                    frame = OperatorHandFrame(
                        np.asarray(message.keypoints_3d, np.float32).reshape(21, 3),
                        np.asarray(message.keypoints_2d, np.float32).reshape(21, 2),
                        message.handedness, message.score, np.asarray(message.wrist_pose_camera).reshape(4, 4),
                        message.tracked, host, device,
                    )
                    self.operator._offer(frame, block, self._stop)
            for name, (color, h, d) in pending_color.items():
                self.cameras[name]._offer(RGBDFrame(color, None, h, d, index[name]), block, self._stop)
        finally:
            for device in self.devices():
                device._end()

    def close(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join()
        for device in self.devices():
            device.close()
        self.episode.close()
