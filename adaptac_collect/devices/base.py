"""One interface per device kind, shared by the real drivers, the simulated rig and replay.

Every read blocks for at most `timeout_s` and raises `DeviceTimeout` when nothing arrived, or `DeviceDisconnected`
when the device went away (unplugged, port closed, simulation stopped, replay finished). Every sample carries two
stamps on the process clock (`adaptac_collect.clock`): `host_time_ns`, when the host received it, and
`device_time_ns`, the device's own stamp mapped onto the process clock (equal to the host stamp where a device has
no clock of its own).
"""

from __future__ import annotations

import abc
import numpy as np

from adaptac_collect.contract.samples import ArmState, HandState, RGBDFrame, TactileFrame  # re-exported
from adaptac_collect.errors import AdaptacError

from retarget.camera import CameraIntrinsics  # re-exported: defined in the robot-description layer
from retarget.trackers.types import OperatorHandFrame  # re-exported: what the trackers produce


class DeviceError(AdaptacError, RuntimeError):
    """A device failed; the message names the device and what to do."""


class DeviceDisconnected(DeviceError):
    """The device is gone (unplugged, closed, end of replay). No further samples will come."""


class DeviceTimeout(DeviceError):
    """No sample arrived within the timeout; the device may still recover."""


class Device(abc.ABC):
    """Lifecycle shared by all devices: `start()`, reads, `close()`; usable as a context manager."""

    name: str = "device"

    def start(self) -> None:  # noqa: B027 - optional hook
        """Open the device. Idempotent."""

    def dropped_samples(self) -> int:
        """Samples lost before a reader got them (skipped by the device, or overflowing the driver's buffer).
        The recorder writes this to /recorder/stats as `device_dropped`. Drivers with several counters override it."""
        return int(getattr(self, "dropped", 0) or 0)

    @abc.abstractmethod
    def close(self) -> None:
        """Release the device. Idempotent; never raises for an already-disconnected device."""

    def __enter__(self):
        self.start()
        return self

    def __exit__(self, *exc):
        self.close()


class Camera(Device):
    @property
    @abc.abstractmethod
    def intrinsics(self) -> CameraIntrinsics: ...

    @property
    def extrinsics_base_from_camera(self) -> np.ndarray:
        """(4, 4) camera pose in the robot base frame (calibration); identity when unknown."""
        return np.eye(4)

    @abc.abstractmethod
    def read(self, timeout_s: float) -> RGBDFrame: ...


class TactileSensor(Device):
    @abc.abstractmethod
    def read(self, timeout_s: float) -> TactileFrame: ...


class Hand(Device):
    @property
    @abc.abstractmethod
    def joint_names(self) -> tuple[str, ...]: ...

    @abc.abstractmethod
    def read_state(self, timeout_s: float) -> HandState: ...

    @abc.abstractmethod
    def command(self, joint_positions: np.ndarray) -> np.ndarray | None:
        """Send a (16,) joint position target (rad); implementations clamp to the joint limits (and may rate-limit).
        Returns the target actually sent (what the recorder logs as the command), or None where it is the input."""


class Arm(Device):
    @abc.abstractmethod
    def read_state(self, timeout_s: float) -> ArmState: ...

    @abc.abstractmethod
    def command_tcp(self, tcp_pose: np.ndarray) -> np.ndarray | None:
        """Send a (7,) TCP target (x, y, z, qw, qx, qy, qz) in the base frame; implementations apply safety limits.
        Returns the target actually sent (what the recorder logs), or None where it is the input."""


class OperatorHandSource(Device):
    @abc.abstractmethod
    def read(self, timeout_s: float) -> OperatorHandFrame: ...
