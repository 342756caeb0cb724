"""The hand-tracker interface and what all backends share: wrist pose estimation and frame construction."""

from __future__ import annotations

import abc
import collections
import math
import time
from collections.abc import Callable

import cv2
import numpy as np

from retarget.camera import CameraIntrinsics
from retarget.trackers.types import ClockNs, OperatorHandFrame
from retarget.config import NUM_KEYPOINTS, WRIST, TrackerConfig, WristPoseConfig
from retarget.mano_frame import to_mano_frame

# wrist-pose estimation methods (reported by `estimate_wrist_pose`)
POSE_FROM_DEPTH = "depth"
POSE_FROM_PNP = "pnp"  # no depth given: the monocular fit
POSE_DEPTH_MISSING = "pnp_depth_missing"  # depth given, but no valid reading at the wrist: fell back to the fit

# The clock a tracker stamps `host_time_ns` with unless it is given one. Recording passes the process clock
# (`adaptac_collect.clock.now_ns`) so that operator frames share the time base of every other device.
DEFAULT_CLOCK_NS: ClockNs = time.time_ns


def check_image(image_rgb) -> np.ndarray:
    if not isinstance(image_rgb, np.ndarray) or image_rgb.ndim != 3 or image_rgb.shape[2] != 3:
        shape = getattr(image_rgb, "shape", None)
        raise ValueError(f"expected an RGB image of shape (H, W, 3), got {type(image_rgb).__name__} of shape {shape}")
    if image_rgb.dtype != np.uint8:
        raise ValueError(f"expected a uint8 RGB image, got dtype {image_rgb.dtype}; convert with .astype(np.uint8)")
    return np.ascontiguousarray(image_rgb)


def default_intrinsics(width: int, height: int, cfg: WristPoseConfig) -> CameraIntrinsics:
    """Pinhole with the configured horizontal field of view, centred principal point, no distortion."""
    focal = 0.5 * width / math.tan(math.radians(cfg.default_horizontal_fov_deg) / 2.0)
    return CameraIntrinsics(width, height, focal, focal, width / 2.0, height / 2.0)


def _depth_at(depth: np.ndarray, pixel: np.ndarray, intrinsics: CameraIntrinsics, cfg: WristPoseConfig) -> float | None:
    """Median valid depth (m) in a small window around `pixel`, None when there is none."""
    h, w = depth.shape[:2]
    u, v = int(round(pixel[0])), int(round(pixel[1]))
    r = cfg.depth_window_px // 2
    if not (0 <= u < w and 0 <= v < h):
        return None
    window = depth[max(0, v - r) : v + r + 1, max(0, u - r) : u + r + 1].astype(np.float64) * intrinsics.depth_scale_m
    valid = window[(window >= cfg.min_valid_depth_m) & (window <= cfg.max_valid_depth_m)]
    return float(np.median(valid)) if valid.size else None


def estimate_wrist_pose(
    landmarks_3d: np.ndarray,
    keypoints_2d: np.ndarray,
    mano_rotation: np.ndarray,
    image_size: tuple[int, int],
    cfg: WristPoseConfig,
    intrinsics: CameraIntrinsics | None = None,
    depth: np.ndarray | None = None,
) -> tuple[np.ndarray, str]:
    """Pose (4x4) of the MANO wrist frame in the camera frame, and the method used.

    Orientation and a first position come from PnP between the tracker's metric 3D landmarks (scaled by the hand-size
    prior) and the 2D keypoints; with depth + intrinsics the wrist position is replaced by the deprojected depth at
    the wrist pixel when that pixel has a valid reading.
    `mano_rotation` is the MANO frame's rotation in the landmarks' frame (from `to_mano_frame`).
    """
    width, height = image_size
    k = intrinsics if intrinsics is not None else default_intrinsics(width, height, cfg)
    camera_matrix = k.matrix()
    dist = np.asarray(k.distortion, dtype=np.float64)
    object_points = (landmarks_3d - landmarks_3d[WRIST]) * cfg.hand_size_scale
    image_points = np.ascontiguousarray(keypoints_2d, dtype=np.float64)
    ok, rvec, tvec = cv2.solvePnP(object_points, image_points, camera_matrix, dist, flags=cv2.SOLVEPNP_SQPNP)
    if not ok:
        raise RuntimeError("solvePnP failed on the hand keypoints")
    rotation_pnp, _ = cv2.Rodrigues(rvec)
    pose = np.eye(4)
    pose[:3, :3] = rotation_pnp @ mano_rotation
    pose[:3, 3] = tvec[:, 0]
    method = POSE_FROM_PNP
    if depth is not None and intrinsics is not None:
        z = _depth_at(depth, keypoints_2d[WRIST], intrinsics, cfg)
        if z is not None:
            undistorted = cv2.undistortPoints(image_points[WRIST].reshape(1, 1, 2), camera_matrix, dist)[0, 0]
            pose[:3, 3] = np.array([undistorted[0] * z, undistorted[1] * z, z])
            method = POSE_FROM_DEPTH
        else:
            method = POSE_DEPTH_MISSING
    return pose, method


def nan_frame(
    timestamp_ns: int,
    handedness: str = "",
    score: float = 0.0,
    image: np.ndarray | None = None,
    clock_ns: ClockNs = DEFAULT_CLOCK_NS,
) -> OperatorHandFrame:
    """An untracked frame: NaN keypoints and pose, so nothing downstream can use them by accident."""
    return OperatorHandFrame(
        keypoints_3d=np.full((NUM_KEYPOINTS, 3), np.nan),
        keypoints_2d=np.full((NUM_KEYPOINTS, 2), np.nan),
        handedness=handedness,
        score=float(score),
        wrist_pose_camera=np.full((4, 4), np.nan),
        tracked=False,
        host_time_ns=int(clock_ns()),
        device_time_ns=int(timestamp_ns),
        image=image,
    )


def tracked_frame(
    landmarks_3d: np.ndarray,
    keypoints_2d: np.ndarray,
    handedness: str,
    score: float,
    timestamp_ns: int,
    image_rgb: np.ndarray,
    config: TrackerConfig,
    depth: np.ndarray | None,
    intrinsics: CameraIntrinsics | None,
    clock_ns: ClockNs = DEFAULT_CLOCK_NS,
) -> OperatorHandFrame:
    """Build a tracked frame from metric 3D landmarks (camera-aligned) and pixel keypoints; NaN -> untracked."""
    image = image_rgb if config.keep_image else None
    if not (np.all(np.isfinite(landmarks_3d)) and np.all(np.isfinite(keypoints_2d))):
        return nan_frame(timestamp_ns, handedness, score, image, clock_ns)
    try:
        keypoints_mano, rotation = to_mano_frame(landmarks_3d, config.side)
    except ValueError:  # degenerate palm
        return nan_frame(timestamp_ns, handedness, score, image, clock_ns)
    h, w = image_rgb.shape[:2]
    try:
        pose, method = estimate_wrist_pose(
            landmarks_3d, keypoints_2d, rotation, (w, h), config.wrist_pose, intrinsics, depth
        )
    except (RuntimeError, cv2.error):
        # The hand shape is still good for the fingers; a NaN pose makes the arm mapping hold its target.
        pose, method = np.full((4, 4), np.nan), ""
    return OperatorHandFrame(
        keypoints_3d=keypoints_mano,
        keypoints_2d=np.asarray(keypoints_2d, dtype=np.float64),
        handedness=handedness,
        score=float(score),
        wrist_pose_camera=pose,
        tracked=True,
        host_time_ns=int(clock_ns()),
        device_time_ns=int(timestamp_ns),
        image=image,
        wrist_source=method,
    )


class DeferredHandFrame:
    """A frame tracked in two parts: the detector's part already run (on the tracking thread, in frame order, since
    the detector's state follows the video), the hand frame's geometry (MANO frame, wrist pose) run by `result()`,
    once, on whichever thread takes the frame. `tracked` is known before: the detector decided it."""

    __slots__ = ("tracked", "_finish", "_frame")

    def __init__(self, tracked: bool, finish: Callable[[], OperatorHandFrame]):
        self.tracked, self._finish, self._frame = tracked, finish, None

    @classmethod
    def done(cls, frame: OperatorHandFrame) -> DeferredHandFrame:
        deferred = cls(frame.tracked, lambda: frame)
        deferred._frame = frame
        return deferred

    def result(self) -> OperatorHandFrame:
        if self._frame is None:
            self._frame = self._finish()
            self.tracked = self._frame.tracked  # a degenerate palm found by the geometry: untracked after all
        return self._frame


class HandTracker(abc.ABC):
    """Image (+ optional depth) -> `OperatorHandFrame` for the configured hand side."""

    side: str
    clock_ns: ClockNs  # stamps `host_time_ns`; backends take it as a constructor argument (`DEFAULT_CLOCK_NS`)

    @abc.abstractmethod
    def track(
        self,
        image_rgb: np.ndarray,
        timestamp_ns: int,
        depth: np.ndarray | None = None,
        intrinsics: CameraIntrinsics | None = None,
    ) -> OperatorHandFrame:
        """Track the hand in one frame; never raises for "no hand" (returns tracked=False)."""

    def track_deferred(
        self,
        image_rgb: np.ndarray,
        timestamp_ns: int,
        depth: np.ndarray | None = None,
        intrinsics: CameraIntrinsics | None = None,
    ) -> DeferredHandFrame:
        """`track`, with what need not run on the tracking thread left to `result()` (a pipelined source runs the
        detector back to back and leaves the rest to its consumer). Backends without such a split track it all now."""
        return DeferredHandFrame.done(self.track(image_rgb, timestamp_ns, depth, intrinsics))

    # How many frames `submit` takes before `collect` must be called: a tracker that runs elsewhere (another
    # process) tracks one frame while the next waits, so its consumer never leaves it idle between frames.
    frames_in_flight: int = 1

    def submit(
        self,
        image_rgb: np.ndarray,
        timestamp_ns: int,
        depth: np.ndarray | None = None,
        intrinsics: CameraIntrinsics | None = None,
    ) -> None:
        """Hand a frame over for tracking; `collect` returns the frames' results in the order they were submitted.
        At most `frames_in_flight` frames may wait uncollected. Here the frame is tracked at `collect`."""
        pending = self.__dict__.setdefault("_submitted", collections.deque())
        if len(pending) >= self.frames_in_flight:
            raise RuntimeError(f"{type(self).__name__}.submit: {len(pending)} frames already wait (frames_in_flight="
                               f"{self.frames_in_flight}); collect one first")
        pending.append((image_rgb, timestamp_ns, depth, intrinsics))

    def collect(self) -> DeferredHandFrame:
        """The oldest submitted frame's `track_deferred` result."""
        pending = self.__dict__.get("_submitted")
        if not pending:
            raise RuntimeError(f"{type(self).__name__}.collect: no frame was submitted")
        return self.track_deferred(*pending.popleft())

    def close(self) -> None:  # noqa: B027 - optional hook
        """Release the model."""

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
