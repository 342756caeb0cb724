"""Teleoperation's configuration: the operator source, tracker, retargeter and wrist-to-arm mapping, with the
constants they share (camera name, hold reasons, the operator-facing camera pose)."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field


from adaptac_collect.contract import codec
from retarget.config import (
    RetargetConfig,
    TrackerConfig,
    WristFilterConfig,
    WristToArmConfig,
)

OPERATOR_CAMERA_NAME = "operator"
COMMAND_SOURCE_TELEOP = "teleop"  # Command.source -> /action
OFFLINE_RIG_NAME = "offline"
NS_PER_S = 1_000_000_000

# Hold reasons found by screening (the optimizer's own held statuses are reused for untracked / NaN frames).
STATUS_HELD_WRONG_SIDE = "held_wrong_side"
STATUS_HELD_OUTSIDE_IMAGE = "held_outside_image"

# Operator facing the camera (a webcam in front of the operator, image not mirrored): the operator's forward (towards
# the camera, camera -z) is the robot's +x, up (camera -y) is +z, the operator's right (camera -x) the robot's right
# (-y). Columns are the camera axes in the robot base frame.
OPERATOR_FACING_BASE_FROM_CAMERA = (
    (0.0, 0.0, -1.0, 0.0),
    (1.0, 0.0, 0.0, 0.0),
    (0.0, -1.0, 0.0, 0.0),
    (0.0, 0.0, 0.0, 1.0),
)


def operator_facing_wrist_to_arm() -> WristToArmConfig:
    return WristToArmConfig(base_from_camera=OPERATOR_FACING_BASE_FROM_CAMERA)


@dataclass
class OperatorSourceConfig:
    buffer_frames: int = 4  # tracked frames waiting for the controller; when full the oldest is dropped and counted
    camera_buffer_frames: int = 8  # operator images waiting for the recorder's camera loop
    # Video files are played at their own fps on the wall clock, like a live camera: a frame the tracker is more
    # than one frame period late for is skipped (counted as late) instead of slowing the video down.
    pace_files: bool = True
    max_frames: int | None = None  # stop after this many video frames (None: the whole file)
    # Frames decoded ahead on their own thread, so decoding a 720p frame (~2 ms of CPU for the shared H.264 video)
    # overlaps tracking (0: decode in the tracker's thread).
    prefetch_frames: int = 2
    thread_join_timeout_s: float = 5.0

    def __post_init__(self):
        if self.buffer_frames < 1 or self.camera_buffer_frames < 1:
            raise ValueError("OperatorSourceConfig buffers need a capacity of at least 1 frame")
        if self.max_frames is not None and self.max_frames < 1:
            raise ValueError(f"max_frames must be at least 1 (or None for the whole video), got {self.max_frames}")


@dataclass
class TeleopConfig:
    """Everything teleoperation and offline retargeting need; `with_side` sets the hand side everywhere."""

    tracker: TrackerConfig = field(default_factory=TrackerConfig)
    retarget: RetargetConfig = field(default_factory=RetargetConfig)
    wrist_to_arm: WristToArmConfig = field(default_factory=operator_facing_wrist_to_arm)
    wrist_filter: WristFilterConfig = field(default_factory=WristFilterConfig)
    source: OperatorSourceConfig = field(default_factory=OperatorSourceConfig)
    # A hand with fewer of its 21 keypoints inside the image than this is leaving the frame: MediaPipe extrapolates
    # the missing landmarks, so its pose there is a guess.
    min_keypoints_in_image_fraction: float = 0.8
    # Without a new operator frame for this long (tracker stalled, camera gone) the targets hold.
    stale_frame_timeout_s: float = 0.5
    max_tick_dt_s: float = 0.1  # a late control tick counts as at most this long for the arm's rate limits
    jpeg_quality: int = codec.DEFAULT_JPEG_QUALITY  # offline episodes (teleop uses the recorder's setting)

    def __post_init__(self):
        if self.tracker.side != self.retarget.side:
            raise ValueError(f"tracker.side ({self.tracker.side!r}) and retarget.side ({self.retarget.side!r}) "
                             "differ; set both to the same side (TeleopConfig.with_side; on the command line --hand)")
        if not 0.0 <= self.min_keypoints_in_image_fraction <= 1.0:
            raise ValueError(f"min_keypoints_in_image_fraction must be in [0, 1], got "
                             f"{self.min_keypoints_in_image_fraction}")
        for name in ("stale_frame_timeout_s", "max_tick_dt_s"):
            if getattr(self, name) <= 0:
                raise ValueError(f"TeleopConfig.{name} must be > 0, got {getattr(self, name)}")

    @property
    def side(self) -> str:
        return self.retarget.side

    def with_side(self, side: str) -> TeleopConfig:
        return dataclasses.replace(self, tracker=dataclasses.replace(self.tracker, side=side),
                                   retarget=dataclasses.replace(self.retarget, side=side))

    def with_method(self, method: str) -> TeleopConfig:
        return dataclasses.replace(self, retarget=dataclasses.replace(self.retarget, mode=method))
