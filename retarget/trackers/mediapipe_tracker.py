"""MediaPipe Tasks `HandLandmarker` (VIDEO mode) behind the `HandTracker` interface."""

from __future__ import annotations

import abc
import contextlib
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from retarget.camera import CameraIntrinsics
from retarget.config import (
    HAND_LANDMARKER_DEFAULT_PATH,
    HAND_LANDMARKER_ENV_VAR,
    HAND_LANDMARKER_URL,
    TrackerConfig,
)
from retarget.trackers.base import (
    DEFAULT_CLOCK_NS,
    DeferredHandFrame,
    HandTracker,
    check_image,
    nan_frame,
    tracked_frame,
)
from retarget.trackers.types import ClockNs, OperatorHandFrame

_NS_PER_MS = 1_000_000


def resolve_hand_landmarker_model(model_path: str | os.PathLike | None = None) -> Path:
    """The model file: explicit path, else $ADAPTAC_HAND_LANDMARKER, else ~/.cache/adaptac/hand_landmarker.task."""
    if model_path:
        path, source = Path(model_path).expanduser(), "the configured model_path"
    elif os.environ.get(HAND_LANDMARKER_ENV_VAR):
        path, source = Path(os.environ[HAND_LANDMARKER_ENV_VAR]).expanduser(), f"${HAND_LANDMARKER_ENV_VAR}"
    else:
        path, source = HAND_LANDMARKER_DEFAULT_PATH.expanduser(), "the default cache path"
    if not path.is_file():
        raise FileNotFoundError(
            f"MediaPipe hand landmarker model not found at {path} ({source}). Download it from "
            f"{HAND_LANDMARKER_URL} and save it as {HAND_LANDMARKER_DEFAULT_PATH}, or set {HAND_LANDMARKER_ENV_VAR} "
            "(or TrackerConfig.mediapipe.model_path) to the downloaded hand_landmarker.task."
        )
    return path


@dataclass
class HandDetection:
    """One hand as MediaPipe reports it."""

    keypoints_2d: np.ndarray  # (21, 2) pixels
    world_landmarks: np.ndarray  # (21, 3) metres, camera-aligned axes, origin near the hand centre
    handedness: str  # "right" | "left", as seen in a non-mirrored image
    score: float  # handedness confidence


@contextlib.contextmanager
def threads_created_on_cpu(cpu: int | None):
    """Threads started inside (by native code too) run on one CPU: Linux threads inherit the affinity of the thread
    that creates them, so the calling thread takes that CPU for the duration and then gets its own set back.
    `cpu` -1 is the last CPU this process may use; None (or a platform without affinity) changes nothing."""
    if cpu is None or not hasattr(os, "sched_setaffinity"):
        yield
        return
    allowed = os.sched_getaffinity(0)
    chosen = max(allowed) if cpu == -1 else cpu
    if chosen not in allowed:
        raise ValueError(f"mediapipe.graph_cpu={cpu}: CPU {chosen} is not one this process may use "
                         f"({sorted(allowed)}); pick one of those, -1 for the last, or null to leave it to the OS")
    os.sched_setaffinity(0, {chosen})
    try:
        yield
    finally:
        os.sched_setaffinity(0, allowed)


class LandmarkHandTracker(HandTracker):
    """What a tracker does with MediaPipe's detections, wherever MediaPipe runs (this process or its own): picks the
    configured side and builds the hand frame. Subclasses provide `detect`, `config`, `side` and `clock_ns`."""

    config: TrackerConfig

    @abc.abstractmethod
    def detect(self, image_rgb: np.ndarray, timestamp_ns: int) -> list[HandDetection]:
        """The hands MediaPipe finds in the frame."""

    def select(self, detections: list[HandDetection]) -> tuple[HandDetection | None, HandDetection | None]:
        """(best detection of the requested side or None, best detection of the other side or None)."""
        mine = [d for d in detections if d.handedness == self.side]
        other = [d for d in detections if d.handedness != self.side]
        best = max(mine, key=lambda d: d.score) if mine else None
        best_other = max(other, key=lambda d: d.score) if other else None
        return best, best_other

    def track(
        self,
        image_rgb: np.ndarray,
        timestamp_ns: int,
        depth: np.ndarray | None = None,
        intrinsics: CameraIntrinsics | None = None,
    ) -> OperatorHandFrame:
        return self.track_deferred(image_rgb, timestamp_ns, depth, intrinsics).result()

    def track_deferred(
        self,
        image_rgb: np.ndarray,
        timestamp_ns: int,
        depth: np.ndarray | None = None,
        intrinsics: CameraIntrinsics | None = None,
    ) -> DeferredHandFrame:
        """MediaPipe and the handedness choice now; the MANO frame and the wrist pose (PnP, depth) in `result()`."""
        image_rgb = check_image(image_rgb)
        return self.deferred_frame(self.detect(image_rgb, timestamp_ns), image_rgb, timestamp_ns, depth, intrinsics)

    def deferred_frame(
        self,
        detections: list[HandDetection],
        image_rgb: np.ndarray,
        timestamp_ns: int,
        depth: np.ndarray | None = None,
        intrinsics: CameraIntrinsics | None = None,
    ) -> DeferredHandFrame:
        """The handedness choice among the frame's detections now; the MANO frame and the wrist pose in `result()`."""
        best, other = self.select(detections)
        keep = image_rgb if self.config.keep_image else None
        if best is None:
            if other is not None:  # only the wrong hand is visible: untracked, marked with the side seen
                return DeferredHandFrame.done(nan_frame(timestamp_ns, other.handedness, other.score, keep,
                                                        self.clock_ns))
            return DeferredHandFrame.done(nan_frame(timestamp_ns, image=keep, clock_ns=self.clock_ns))
        host_ns = int(self.clock_ns())  # when the detector answered, whichever thread finishes the frame

        def finish() -> OperatorHandFrame:
            return tracked_frame(
                best.world_landmarks, best.keypoints_2d, best.handedness, best.score, timestamp_ns, image_rgb,
                self.config, depth, intrinsics, lambda: host_ns,
            )  # fmt: skip

        return DeferredHandFrame(True, finish)


class MediaPipeHandTracker(LandmarkHandTracker):
    """`clock_ns` stamps each frame's `host_time_ns` (recording passes the process clock)."""

    def __init__(self, config: TrackerConfig | None = None, clock_ns: ClockNs | None = None):
        self.config = config or TrackerConfig()
        self.side = self.config.side
        self.clock_ns = clock_ns or DEFAULT_CLOCK_NS
        mp_cfg = self.config.mediapipe
        self.model_path = resolve_hand_landmarker_model(mp_cfg.model_path)
        import mediapipe as mp
        from mediapipe.tasks.python import vision
        from mediapipe.tasks.python.core.base_options import BaseOptions

        self._mp = mp
        self._vision, self._base_options = vision, BaseOptions
        self._landmarker = self._create(mp_cfg.num_hands)
        # The two-hand landmarker that takes over while the one-hand one tracks the other side (None when unused).
        self._fallback = None
        self.fallback_frames = 0  # frames tracked by the two-hand fallback
        self._last_ms: int | None = None

    def _create(self, num_hands: int):
        mp_cfg = self.config.mediapipe
        options = self._vision.HandLandmarkerOptions(
            base_options=self._base_options(model_asset_path=str(self.model_path)),
            running_mode=self._vision.RunningMode.VIDEO,
            num_hands=num_hands,
            min_hand_detection_confidence=mp_cfg.min_hand_detection_confidence,
            min_hand_presence_confidence=mp_cfg.min_hand_presence_confidence,
            min_tracking_confidence=mp_cfg.min_tracking_confidence,
        )
        with threads_created_on_cpu(mp_cfg.graph_cpu):  # MediaPipe starts its graph's threads here
            try:
                return self._vision.HandLandmarker.create_from_options(options)
            except (RuntimeError, ValueError) as exc:
                raise RuntimeError(
                    f"MediaPipe could not load the hand landmarker model {self.model_path}: {exc}. Re-download it from "
                    f"{HAND_LANDMARKER_URL}."
                ) from exc

    @property
    def fallback_active(self) -> bool:
        """The two-hand landmarker is tracking (the one-hand one had locked on the other side)."""
        return self._fallback is not None

    def _video_timestamp_ms(self, timestamp_ns: int) -> int:
        """VIDEO mode needs strictly increasing milliseconds: equal or earlier stamps are nudged forward."""
        ms = int(timestamp_ns) // _NS_PER_MS
        if self._last_ms is not None and ms <= self._last_ms:
            ms = self._last_ms + 1
        self._last_ms = ms
        return ms

    def detect(self, image_rgb: np.ndarray, timestamp_ns: int) -> list[HandDetection]:
        """The hands MediaPipe finds in the frame (any side; at most `num_hands`, or two while the fallback runs)."""
        if self._landmarker is None:
            raise RuntimeError("MediaPipeHandTracker is closed")
        image_rgb = check_image(image_rgb)
        image = self._mp.Image(image_format=self._mp.ImageFormat.SRGB, data=image_rgb)
        stamp_ms = self._video_timestamp_ms(timestamp_ns)
        if self._fallback is not None:
            detections = self._detections(self._fallback.detect_for_video(image, stamp_ms), image_rgb)
            self.fallback_frames += 1
            if len(detections) == 1 and detections[0].handedness == self.side:
                # The other hand has left. The one-hand landmarker sees this frame too, so it loses the hand it was
                # locked on here and detects the requested one on the next frame (not one frame later).
                self._fallback.close()
                self._fallback = None
                self._landmarker.detect_for_video(image, stamp_ms)
            return detections
        detections = self._detections(self._landmarker.detect_for_video(image, stamp_ms), image_rgb)
        mp_cfg = self.config.mediapipe
        if (mp_cfg.two_hand_fallback and mp_cfg.num_hands == 1 and detections
                and all(d.handedness != self.side for d in detections)):
            # Locked on the other hand: look for both until the requested one is alone again.
            self._fallback = self._create(2)
            detections = self._detections(self._fallback.detect_for_video(image, stamp_ms), image_rgb)
            self.fallback_frames += 1
        return detections

    def _detections(self, result, image_rgb: np.ndarray) -> list[HandDetection]:
        h, w = image_rgb.shape[:2]
        detections = []
        for landmarks, world, handedness in zip(
            result.hand_landmarks, result.hand_world_landmarks, result.handedness, strict=True
        ):
            px = np.array([[p.x * w, p.y * h] for p in landmarks], dtype=np.float64)
            xyz = np.array([[p.x, p.y, p.z] for p in world], dtype=np.float64)
            label = handedness[0].category_name.lower()
            if self.config.mediapipe.input_is_mirrored:
                label = "left" if label == "right" else "right"
            detections.append(HandDetection(px, xyz, label, float(handedness[0].score)))
        return detections

    def close(self) -> None:
        for name in ("_landmarker", "_fallback"):
            landmarker = getattr(self, name, None)
            if landmarker is not None:
                landmarker.close()
                setattr(self, name, None)

    def __del__(self):
        # At interpreter shutdown MediaPipe's C API may already be gone.
        with contextlib.suppress(Exception):
            self.close()
