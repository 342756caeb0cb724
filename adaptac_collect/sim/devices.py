"""The simulated rig's devices: thin views onto a `SimRig`, implementing the interfaces of `devices.base`."""

from __future__ import annotations

import collections
import threading
from typing import TYPE_CHECKING

import numpy as np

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

if TYPE_CHECKING:
    from adaptac_collect.sim.rig import SimRig


class SampleBuffer:
    """Bounded FIFO of pending samples: a full buffer drops its oldest sample and counts it."""

    def __init__(self, capacity: int, device_name: str):
        if capacity < 1:
            raise ValueError(f"{device_name}: buffer capacity must be at least 1, got {capacity}")
        self._items: collections.deque = collections.deque()
        self._capacity = capacity
        self._name = device_name
        self._cond = threading.Condition()
        self._closed = False
        self._close_reason = "the simulated rig was closed; create a new SimRig"
        self.dropped = 0
        self.published = 0

    def put(self, sample) -> None:
        with self._cond:
            if self._closed:
                return
            if len(self._items) >= self._capacity:
                self._items.popleft()
                self.dropped += 1
            self._items.append(sample)
            self.published += 1
            self._cond.notify_all()

    def get(self, timeout_s: float):
        with self._cond:
            if not self._closed and not self._items and timeout_s > 0:
                self._cond.wait_for(lambda: self._items or self._closed, timeout=timeout_s)
            if self._closed:
                raise DeviceDisconnected(f"sim {self._name}: {self._close_reason}")
            if not self._items:
                raise DeviceTimeout(f"sim {self._name}: no sample within {timeout_s:.3f} s (in lockstep mode call "
                                    "rig.advance() first; in threaded mode call rig.start())")
            return self._items.popleft()

    def pending(self) -> int:
        with self._cond:
            return len(self._items)

    def close(self, reason: str | None = None) -> None:
        with self._cond:
            if reason and not self._closed:
                self._close_reason = reason
            self._closed = True
            self._items.clear()
            self._cond.notify_all()

    @property
    def closed(self) -> bool:
        return self._closed


class _SimDevice:
    """Shared lifecycle: start() starts the rig's physics thread unless the rig runs in lockstep; close() closes this
    device (and the rig once all its devices are closed)."""

    _rig: "SimRig"
    _buffer: SampleBuffer

    def start(self) -> None:
        self._rig._device_started()

    def close(self) -> None:
        self._buffer.close()
        self._rig._device_closed()

    @property
    def dropped(self) -> int:
        return self._buffer.dropped

    @property
    def published(self) -> int:
        return self._buffer.published

    def pending(self) -> int:
        return self._buffer.pending()


class SimCamera(_SimDevice, Camera):
    def __init__(self, rig: "SimRig", name: str, intrinsics: CameraIntrinsics, base_from_camera: np.ndarray,
                 capacity: int):
        self._rig = rig
        self.name = name
        self._intrinsics = intrinsics
        self._base_from_camera = base_from_camera
        self._buffer = SampleBuffer(capacity, f"camera {name!r}")

    @property
    def intrinsics(self) -> CameraIntrinsics:
        return self._intrinsics

    @property
    def extrinsics_base_from_camera(self) -> np.ndarray:
        """(4, 4) pose of the optical frame (OpenCV: x right, y down, z forward) in the robot base frame."""
        return self._base_from_camera.copy()

    def read(self, timeout_s: float) -> RGBDFrame:
        return self._buffer.get(timeout_s)


class SimTactile(_SimDevice, TactileSensor):
    name = "tactile"

    def __init__(self, rig: "SimRig", capacity: int):
        self._rig = rig
        self._buffer = SampleBuffer(capacity, "tactile")

    def read(self, timeout_s: float) -> TactileFrame:
        return self._buffer.get(timeout_s)


class SimHand(_SimDevice, Hand):
    name = "hand"

    def __init__(self, rig: "SimRig", joint_names: tuple[str, ...], capacity: int):
        self._rig = rig
        self._joint_names = joint_names
        self._buffer = SampleBuffer(capacity, "hand")

    @property
    def joint_names(self) -> tuple[str, ...]:
        return self._joint_names

    def read_state(self, timeout_s: float) -> HandState:
        return self._buffer.get(timeout_s)

    def command(self, joint_positions: np.ndarray) -> None:
        if self._buffer.closed:
            raise DeviceDisconnected("sim hand: closed; no further commands")
        self._rig.set_hand_target(joint_positions)


class SimArm(_SimDevice, Arm):
    name = "arm"

    def __init__(self, rig: "SimRig", capacity: int):
        self._rig = rig
        self._buffer = SampleBuffer(capacity, "arm")

    def read_state(self, timeout_s: float) -> ArmState:
        return self._buffer.get(timeout_s)

    def command_tcp(self, tcp_pose: np.ndarray) -> None:
        if self._buffer.closed:
            raise DeviceDisconnected("sim arm: closed; no further commands")
        self._rig.set_tcp_target(tcp_pose)
