"""Pinhole camera intrinsics: what a tracker needs to place the hand in metres, and what an episode records.

Defined here, in the robot-description layer, so that trackers need nothing from the collection package;
`adaptac_collect.devices.base` re-exports it for the drivers, the recorder and the episode contract.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class CameraIntrinsics:
    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    distortion_model: str = "plumb_bob"
    distortion: tuple[float, ...] = (0.0, 0.0, 0.0, 0.0, 0.0)
    depth_scale_m: float = 0.001  # metres per depth unit (depth images are uint16 millimetres)

    def matrix(self) -> np.ndarray:
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])


__all__ = ["CameraIntrinsics"]
