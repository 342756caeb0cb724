"""Device interfaces (one per device kind) and their implementations: sim, replay, real (optional extras)."""

from adaptac_collect.devices.base import (  # noqa: F401
    Arm,
    ArmState,
    Camera,
    CameraIntrinsics,
    DeviceDisconnected,
    DeviceError,
    DeviceTimeout,
    Hand,
    HandState,
    OperatorHandFrame,
    OperatorHandSource,
    RGBDFrame,
    TactileFrame,
    TactileSensor,
)
