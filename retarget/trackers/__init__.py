"""Operator hand trackers (MediaPipe default, HaMeR optional) behind one interface, and a video frame source.

The backends (OpenCV, MediaPipe) load on first use of a name from here, so `retarget.trackers.types` (the
`OperatorHandFrame` the devices layer re-exports) can be imported without them.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING

from retarget.trackers.types import ClockNs, OperatorHandFrame

if TYPE_CHECKING:
    from retarget.config import TrackerConfig
    from retarget.trackers.base import HandTracker, default_intrinsics, estimate_wrist_pose
    from retarget.trackers.hamer_tracker import HAMER_INSTALL_HINT, HamerHandTracker
    from retarget.trackers.mediapipe_tracker import HandDetection, MediaPipeHandTracker, resolve_hand_landmarker_model
    from retarget.trackers.process_tracker import MediaPipeProcessTracker, TrackerProcessError
    from retarget.trackers.video import PrefetchedVideo, VideoFrame, VideoSource

_LAZY = {
    "HandTracker": "retarget.trackers.base",
    "DEFAULT_CLOCK_NS": "retarget.trackers.base",
    "default_intrinsics": "retarget.trackers.base",
    "estimate_wrist_pose": "retarget.trackers.base",
    "HAMER_INSTALL_HINT": "retarget.trackers.hamer_tracker",
    "HamerHandTracker": "retarget.trackers.hamer_tracker",
    "HandDetection": "retarget.trackers.mediapipe_tracker",
    "MediaPipeHandTracker": "retarget.trackers.mediapipe_tracker",
    "resolve_hand_landmarker_model": "retarget.trackers.mediapipe_tracker",
    "MediaPipeProcessTracker": "retarget.trackers.process_tracker",
    "TrackerProcessError": "retarget.trackers.process_tracker",
    "PrefetchedVideo": "retarget.trackers.video",
    "VideoFrame": "retarget.trackers.video",
    "VideoSource": "retarget.trackers.video",
}


def __getattr__(name: str):
    module = _LAZY.get(name)
    if module is None:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    value = getattr(importlib.import_module(module), name)
    globals()[name] = value
    return value


def make_tracker(config: TrackerConfig | None = None, clock_ns: ClockNs | None = None) -> HandTracker:
    """The tracker the config names (`backend`: "mediapipe" | "hamer"; MediaPipe in a process of its own unless
    `mediapipe.process.enabled` says otherwise); `clock_ns` stamps `host_time_ns` (default `time.time_ns`; recording
    passes `adaptac_collect.clock.now_ns`)."""
    from retarget.config import TrackerConfig
    from retarget.trackers.hamer_tracker import HamerHandTracker
    from retarget.trackers.mediapipe_tracker import MediaPipeHandTracker
    from retarget.trackers.process_tracker import MediaPipeProcessTracker, tracker_process_enabled

    config = config or TrackerConfig()
    if config.backend == "hamer":
        return HamerHandTracker(config, clock_ns=clock_ns)
    if tracker_process_enabled(config.mediapipe.process):
        return MediaPipeProcessTracker(config, clock_ns=clock_ns)
    return MediaPipeHandTracker(config, clock_ns=clock_ns)


__all__ = [
    "DEFAULT_CLOCK_NS",
    "HAMER_INSTALL_HINT",
    "ClockNs",
    "HamerHandTracker",
    "HandDetection",
    "HandTracker",
    "MediaPipeHandTracker",
    "MediaPipeProcessTracker",
    "OperatorHandFrame",
    "PrefetchedVideo",
    "TrackerProcessError",
    "VideoFrame",
    "VideoSource",
    "default_intrinsics",
    "estimate_wrist_pose",
    "make_tracker",
    "resolve_hand_landmarker_model",
]
