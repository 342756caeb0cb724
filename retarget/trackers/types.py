"""What a hand tracker produces. Importing this module loads neither OpenCV nor MediaPipe.

`adaptac_collect.devices.base` re-exports `OperatorHandFrame` as the operator-hand device sample.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

ClockNs = Callable[[], int]  # a clock: nanoseconds, e.g. `time.time_ns` or `adaptac_collect.clock.now_ns`


@dataclass
class OperatorHandFrame:
    """One tracker output: the operator's hand in the MANO wrist frame plus its pose in the camera frame."""

    keypoints_3d: np.ndarray  # (21, 3) metres, MANO wrist frame (MediaPipe landmark order)
    keypoints_2d: np.ndarray  # (21, 2) pixels in the tracking image
    handedness: str  # "right" | "left" | "" when not tracked
    score: float
    wrist_pose_camera: np.ndarray  # (4, 4) wrist frame in the camera frame
    tracked: bool
    host_time_ns: int  # the tracker's clock (`clock_ns`) when the frame was tracked
    device_time_ns: int  # the stamp the frame was given to `track` with
    image: np.ndarray | None = field(default=None, repr=False)  # the frame it was tracked on, if kept
    # How the wrist position was found: "depth" (the RGB-D reading at the wrist), "pnp" (monocular fit, no depth),
    # "pnp_depth_missing" (depth given but no valid reading at the wrist: fell back to the fit); "" untracked.
    wrist_source: str = ""


__all__ = ["ClockNs", "OperatorHandFrame"]
