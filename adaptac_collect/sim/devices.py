"""The simulated rig's devices: thin views onto a `SimRig`, implementing the interfaces of `devices.base`."""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from adaptac_collect.devices.base import (
    Arm,
    ArmState,
    Camera,
    CameraIntrinsics,
    DeviceDisconnected,
    Hand,
    HandState,
    RGBDFrame,
    TactileFrame,
    TactileSensor,
)

from adaptac_collect.devices.sample_buffer import SampleBuffer

_TIMEOUT_HINT = "in lockstep mode call rig.advance() first; in threaded mode call rig.start()"
_CLOSED_REASON = "the simulated rig was closed; create a new SimRig"

if TYPE_CHECKING:
    from adaptac_collect.sim.rig import SimRig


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
        self._buffer = SampleBuffer(capacity, f"sim camera {name!r}", _TIMEOUT_HINT, _CLOSED_REASON)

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
        self._buffer = SampleBuffer(capacity, "sim tactile", _TIMEOUT_HINT, _CLOSED_REASON)

    def read(self, timeout_s: float) -> TactileFrame:
        return self._buffer.get(timeout_s)


class SimHand(_SimDevice, Hand):
    name = "hand"

    def __init__(self, rig: "SimRig", joint_names: tuple[str, ...], capacity: int):
        self._rig = rig
        self._joint_names = joint_names
        self._buffer = SampleBuffer(capacity, "sim hand", _TIMEOUT_HINT, _CLOSED_REASON)

    @property
    def joint_names(self) -> tuple[str, ...]:
        return self._joint_names

    def read_state(self, timeout_s: float) -> HandState:
        return self._buffer.get(timeout_s)

    def command(self, joint_positions: np.ndarray) -> np.ndarray:
        if self._buffer.closed:
            raise DeviceDisconnected("sim hand: closed; no further commands")
        return self._rig.set_hand_target(joint_positions)


class SimArm(_SimDevice, Arm):
    name = "arm"

    def __init__(self, rig: "SimRig", capacity: int):
        self._rig = rig
        self._buffer = SampleBuffer(capacity, "sim arm", _TIMEOUT_HINT, _CLOSED_REASON)

    def read_state(self, timeout_s: float) -> ArmState:
        return self._buffer.get(timeout_s)

    def command_tcp(self, tcp_pose: np.ndarray) -> np.ndarray:
        if self._buffer.closed:
            raise DeviceDisconnected("sim arm: closed; no further commands")
        return self._rig.set_tcp_target(tcp_pose)
