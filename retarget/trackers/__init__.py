"""Operator hand trackers (MediaPipe default, HaMeR optional) behind one interface, and a video frame source."""

from __future__ import annotations

from retarget.config import TrackerConfig
from retarget.trackers.base import HandTracker, default_intrinsics, estimate_wrist_pose
from retarget.trackers.hamer_tracker import HAMER_INSTALL_HINT, HamerHandTracker
from retarget.trackers.mediapipe_tracker import HandDetection, MediaPipeHandTracker, resolve_hand_landmarker_model
from retarget.trackers.video import VideoFrame, VideoSource


def make_tracker(config: TrackerConfig | None = None) -> HandTracker:
    """The tracker the config names (`backend`: "mediapipe" | "hamer")."""
    config = config or TrackerConfig()
    if config.backend == "hamer":
        return HamerHandTracker(config)
    return MediaPipeHandTracker(config)


__all__ = [
    "HAMER_INSTALL_HINT",
    "HamerHandTracker",
    "HandDetection",
    "HandTracker",
    "MediaPipeHandTracker",
    "VideoFrame",
    "VideoSource",
    "default_intrinsics",
    "estimate_wrist_pose",
    "make_tracker",
    "resolve_hand_landmarker_model",
]
