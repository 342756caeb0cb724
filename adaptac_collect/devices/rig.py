"""A rig: the devices one recording uses, with their calibration, hand model and robot description."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from adaptac_collect.contract import schema
from adaptac_collect.devices.base import Arm, Camera, Hand, OperatorHandSource, TactileSensor


@dataclass
class RigDevices:
    """The devices one recording uses; any may be absent."""

    cameras: dict[str, Camera] = field(default_factory=dict)
    tactile: TactileSensor | None = None
    hand: Hand | None = None
    arm: Arm | None = None
    operator: OperatorHandSource | None = None
    operator_camera: str = ""

    def all(self) -> list:
        return [*self.cameras.values(), *(d for d in (self.tactile, self.hand, self.arm, self.operator) if d)]


@dataclass
class Rig:
    name: str
    devices: RigDevices
    hand_side: str = "right"
    hand_model_urdf: str | None = None
    robot: dict[str, str] = field(default_factory=dict)
    calibration: dict = field(default_factory=dict)
    static_transforms: list[tuple[str, str, np.ndarray]] = field(default_factory=list)
    handle: object = None  # the object owning the devices (SimRig, ReplayRig, ...)

    def close(self) -> None:
        for device in self.devices.all():
            try:
                device.close()
            except Exception:  # noqa: BLE001
                pass
        close = getattr(self.handle, "close", None)
        if close is not None:
            close()


def camera_calibration(name: str, camera) -> dict:
    k = camera.intrinsics
    return {
        "camera": name,
        "width": k.width, "height": k.height, "fx": k.fx, "fy": k.fy, "cx": k.cx, "cy": k.cy,
        "distortion_model": k.distortion_model, "distortion": list(k.distortion), "depth_scale_m": k.depth_scale_m,
        "base_from_camera": np.asarray(camera.extrinsics_base_from_camera).tolist(),
    }


def finish_rig(rig: Rig) -> Rig:
    for name, camera in rig.devices.cameras.items():
        rig.calibration[f"camera/{name}"] = camera_calibration(name, camera)
        rig.static_transforms.append(
            (schema.FRAME_BASE, schema.camera_frame(name), np.asarray(camera.extrinsics_base_from_camera))
        )
    return rig


