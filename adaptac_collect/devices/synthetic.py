"""Synthetic devices: test-pattern sources at exact rates, for the recorder benchmark, tests and machine checks.

Each `read` blocks until the device's next tick, like a driver waiting on hardware, and stamps the sample with the
tick time as the device stamp and the receive time as the host stamp.
"""

from __future__ import annotations

import threading
from dataclasses import dataclass

import numpy as np

from adaptac_collect import clock
from adaptac_collect.devices.base import (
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
from retarget.tactile_layout import FORCE_AXES, NUM_PADS, TAXELS_PER_PAD

HAND_JOINTS = tuple(str(i) for i in range(16))


@dataclass(frozen=True)
class SyntheticRigConfig:
    width: int = 1280
    height: int = 720
    camera_hz: float = 30.0
    tactile_hz: float = 100.0
    hand_hz: float = 100.0
    arm_hz: float = 100.0
    pattern_frames: int = 16  # distinct images cycled through, so the encoder sees changing content
    seed: int = 0


class _Ticker:
    """Blocks until the next tick of a fixed-rate schedule on the process clock."""

    def __init__(self, rate_hz: float, closed: threading.Event):
        self.period_ns = int(1e9 / rate_hz)
        self.next_ns = clock.now_ns() + self.period_ns
        self.index = 0
        self._closed = closed

    def wait(self, timeout_s: float, name: str) -> tuple[int, int]:
        if self._closed.is_set():
            raise DeviceDisconnected(f"{name} is closed")
        delay = (self.next_ns - clock.now_ns()) / 1e9
        if delay > timeout_s:
            self._closed.wait(timeout_s)
            raise DeviceTimeout(f"{name}: no sample within {timeout_s} s")
        if delay > 0 and self._closed.wait(delay):
            raise DeviceDisconnected(f"{name} is closed")
        tick = self.next_ns
        self.next_ns += self.period_ns
        self.index += 1
        return tick, clock.now_ns()


class _SyntheticDevice:
    def __init__(self, name: str):
        self.name = name
        self._closed = threading.Event()
        self.dropped = 0

    def close(self) -> None:
        self._closed.set()


def _pattern_images(config: SyntheticRigConfig) -> tuple[list[np.ndarray], list[np.ndarray]]:
    rng = np.random.default_rng(config.seed)
    y, x = np.mgrid[0 : config.height, 0 : config.width].astype(np.float32)
    colors, depths = [], []
    for k in range(config.pattern_frames):
        phase = 2 * np.pi * k / config.pattern_frames
        base = 127 + 60 * np.sin(x / 37.0 + phase) * np.cos(y / 23.0 - phase)
        noise = rng.normal(0, 6, (config.height, config.width, 3))
        image = np.clip(base[..., None] + noise + np.array([0, 20, -20]), 0, 255).astype(np.uint8)
        colors.append(image)
        depth = 600 + 200 * np.sin(x / 90.0 + phase) + 50 * np.cos(y / 70.0) + rng.normal(0, 2, x.shape)
        depths.append(depth.astype(np.uint16))
    return colors, depths


class SyntheticCamera(_SyntheticDevice, Camera):
    def __init__(self, config: SyntheticRigConfig = SyntheticRigConfig(), name: str = "main"):
        super().__init__(name)
        self._config = config
        self._colors, self._depths = _pattern_images(config)
        self._ticker: _Ticker | None = None
        f = 0.9 * config.width
        self._intrinsics = CameraIntrinsics(config.width, config.height, f, f, config.width / 2, config.height / 2)

    @property
    def intrinsics(self) -> CameraIntrinsics:
        return self._intrinsics

    def start(self) -> None:
        if self._ticker is None:
            self._ticker = _Ticker(self._config.camera_hz, self._closed)

    def read(self, timeout_s: float) -> RGBDFrame:
        self.start()
        tick, host = self._ticker.wait(timeout_s, f"synthetic camera {self.name}")
        k = self._ticker.index % len(self._colors)
        return RGBDFrame(self._colors[k], self._depths[k], host, tick, self._ticker.index)


class SyntheticTactile(_SyntheticDevice, TactileSensor):
    def __init__(self, config: SyntheticRigConfig = SyntheticRigConfig()):
        super().__init__("synthetic tactile")
        self._config = config
        self._ticker: _Ticker | None = None
        self._rng = np.random.default_rng(config.seed)

    def start(self) -> None:
        if self._ticker is None:
            self._ticker = _Ticker(self._config.tactile_hz, self._closed)

    def read(self, timeout_s: float) -> TactileFrame:
        self.start()
        tick, host = self._ticker.wait(timeout_s, self.name)
        forces = self._rng.normal(0, 0.2, (NUM_PADS, TAXELS_PER_PAD, FORCE_AXES)).astype(np.float32)
        forces[..., 2] = np.abs(forces[..., 2]) * 5
        return TactileFrame(forces, np.ones(NUM_PADS, bool), host, tick)


class SyntheticHand(_SyntheticDevice, Hand):
    def __init__(self, config: SyntheticRigConfig = SyntheticRigConfig()):
        super().__init__("synthetic hand")
        self._config = config
        self._ticker: _Ticker | None = None
        self._target = np.zeros(16)

    @property
    def joint_names(self) -> tuple[str, ...]:
        return HAND_JOINTS

    def start(self) -> None:
        if self._ticker is None:
            self._ticker = _Ticker(self._config.hand_hz, self._closed)

    def read_state(self, timeout_s: float) -> HandState:
        self.start()
        tick, host = self._ticker.wait(timeout_s, self.name)
        q = self._target + 0.3 * np.sin(tick / 1e9 + np.arange(16))
        return HandState(q, np.zeros(16), np.zeros(16), host, tick)

    def command(self, joint_positions: np.ndarray) -> None:
        self._target = np.asarray(joint_positions, float).copy()


class SyntheticArm(_SyntheticDevice, Arm):
    def __init__(self, config: SyntheticRigConfig = SyntheticRigConfig()):
        super().__init__("synthetic arm")
        self._config = config
        self._ticker: _Ticker | None = None
        self._target = np.array([0.5, 0.0, 0.3, 1.0, 0.0, 0.0, 0.0])

    def start(self) -> None:
        if self._ticker is None:
            self._ticker = _Ticker(self._config.arm_hz, self._closed)

    def read_state(self, timeout_s: float) -> ArmState:
        self.start()
        tick, host = self._ticker.wait(timeout_s, self.name)
        pose = self._target.copy()
        pose[0] += 0.05 * np.sin(tick / 1e9)
        return ArmState(pose, np.zeros(7), np.zeros(6), host, tick)

    def command_tcp(self, tcp_pose: np.ndarray) -> None:
        self._target = np.asarray(tcp_pose, float).copy()

