"""The operator's hand as a device: a video or camera, tracked in a thread (`TrackedOperatorSource`), and the
images the tracker saw as a recorder camera (`OperatorCamera`); `screen_frame` decides which frames may be followed."""

from __future__ import annotations

import collections
import dataclasses
import threading
import time
from collections.abc import Callable

import numpy as np

from adaptac_collect import clock
from adaptac_collect.devices.base import (
    Camera,
    CameraIntrinsics,
    DeviceDisconnected,
    DeviceTimeout,
    OperatorHandFrame,
    OperatorHandSource,
    RGBDFrame,
)
from adaptac_collect.devices.sample_buffer import SampleBuffer
from adaptac_collect.session.teleop_config import (
    NS_PER_S,
    OPERATOR_CAMERA_NAME,
    STATUS_HELD_OUTSIDE_IMAGE,
    STATUS_HELD_WRONG_SIDE,
    OperatorSourceConfig,
)
from retarget.config import (
    WristPoseConfig,
)
from retarget.optimizers.online import STATUS_HELD_NAN, STATUS_HELD_UNTRACKED
from retarget.trackers.base import default_intrinsics

# ---- screening ----------------------------------------------------------------------------------------------------
def screen_frame(frame: OperatorHandFrame, side: str, image_size: tuple[int, int] | None = None,
                 min_inside_fraction: float = 0.8) -> tuple[OperatorHandFrame, str | None]:
    """(frame, None) when the frame can be followed, else (the frame marked tracked=False, the hold status).

    `image_size` (width, height) of the tracking image; taken from `frame.image` when it is attached.
    """
    if not frame.tracked:
        return frame, STATUS_HELD_UNTRACKED
    if frame.image is not None:
        image_size = (frame.image.shape[1], frame.image.shape[0])
    keypoints_2d = np.asarray(frame.keypoints_2d, dtype=np.float64)
    reason = None
    if not np.isfinite(frame.keypoints_3d).all():
        reason = STATUS_HELD_NAN
    elif frame.handedness and frame.handedness != side:
        reason = STATUS_HELD_WRONG_SIDE
    elif image_size is not None:
        if not np.isfinite(keypoints_2d).all():
            reason = STATUS_HELD_NAN
        else:
            width, height = image_size
            inside = ((keypoints_2d[:, 0] >= 0) & (keypoints_2d[:, 0] < width)
                      & (keypoints_2d[:, 1] >= 0) & (keypoints_2d[:, 1] < height))  # fmt: skip
            if inside.mean() < min_inside_fraction:
                reason = STATUS_HELD_OUTSIDE_IMAGE
    if reason is None:
        return frame, None
    return dataclasses.replace(frame, tracked=False), reason


# ---- the tracked operator source ----------------------------------------------------------------------------------
class OperatorCamera(Camera):
    """The operator's camera as a recorder camera (`/camera/operator/color`): the images the tracker saw."""

    def __init__(self, source: TrackedOperatorSource, name: str, intrinsics: CameraIntrinsics,
                 base_from_camera: np.ndarray, capacity: int):
        self.name = name
        self._source = source
        self._intrinsics = intrinsics
        self._base_from_camera = np.asarray(base_from_camera, dtype=np.float64)
        self._buffer = SampleBuffer(capacity, f"operator camera {name!r}", "is the operator source started?")

    @property
    def intrinsics(self) -> CameraIntrinsics:
        return self._intrinsics

    @property
    def extrinsics_base_from_camera(self) -> np.ndarray:
        """The teleop calibration (`WristToArmConfig.base_from_camera`): where the wrist mapping puts this camera."""
        return self._base_from_camera.copy()

    @property
    def dropped(self) -> int:
        """Images lost: buffer overflow plus video frames skipped because the tracker was late for them (an RGB-D
        camera's own drops included)."""
        return self._buffer.dropped + self._source.late_frames + getattr(self._source.video, "dropped", 0)

    def start(self) -> None:
        self._source.start()

    def read(self, timeout_s: float) -> RGBDFrame:
        return self._buffer.get(timeout_s)

    def close(self) -> None:
        # Only this view (one episode's): the source keeps feeding the controller until the source itself is closed.
        self._buffer.close(f"operator camera {self.name!r} was closed")
        self._source._detach(self)


class TrackedOperatorSource(OperatorHandSource):
    """A thread reads a `VideoSource`, tracks each frame and delivers `OperatorHandFrame`s (image attached).

    `read(timeout_s)` returns frames in order; `DeviceTimeout` when none arrived, `DeviceDisconnected` once the video
    file ended (after the pending frames), the source was closed, or the tracker failed (the reason is in the message
    and in `error`). `dropped` counts frames lost to a full buffer and frames skipped because tracking was late.
    The source owns the video and the tracker and closes both.
    """

    name = "operator"

    def __init__(self, video, tracker, config: OperatorSourceConfig | None = None, *,
                 intrinsics: CameraIntrinsics | None = None, base_from_camera=None,
                 camera_name: str = OPERATOR_CAMERA_NAME, on_end: Callable[[], None] | None = None):
        self.config = config or OperatorSourceConfig()
        intrinsics = intrinsics or getattr(video, "intrinsics", None)  # an RGB-D camera's own
        self.video = video
        self.tracker = tracker
        self._prefetch = self.config.prefetch_frames > 0 and not getattr(video, "provides_depth", False)
        # Given intrinsics go to the tracker (metric wrist pose); without them the tracker assumes its default
        # pinhole, which is then also what the episode's calibration records.
        self._intrinsics = intrinsics
        tracker_config = getattr(tracker, "config", None)
        wrist_cfg = getattr(tracker_config, "wrist_pose", None) or WristPoseConfig()
        self.camera_intrinsics = intrinsics or default_intrinsics(video.width, video.height, wrist_cfg)
        self._base_from_camera = (np.eye(4) if base_from_camera is None
                                  else np.asarray(base_from_camera, dtype=np.float64))
        self._camera_name = camera_name
        self._feed: OperatorCamera | None = None
        self.camera = self.open_camera()
        self._frames = SampleBuffer(self.config.buffer_frames, f"operator source {video.source!r}", "is the operator source started?")
        self._on_end = on_end
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._lock = threading.Lock()
        self._closed = False
        self.ended = threading.Event()  # set when no further frames will come (end of file, close, failure)
        self.end_reason = ""
        self.error: BaseException | None = None
        self.frames_read = 0  # frames handed to the tracker
        self.frames_tracked = 0
        self.late_frames = 0

    def open_camera(self) -> OperatorCamera:
        """A fresh recorder camera for the next episode (a session records many episodes from one source); images
        tracked while no camera is open (the reset pause between episodes) go to no recording."""
        camera = OperatorCamera(self, self._camera_name, self.camera_intrinsics, self._base_from_camera,
                                self.config.camera_buffer_frames)
        self.camera = camera  # the newest episode's (stays readable after it closed)
        self._feed = camera  # the one the tracker thread fills; None while no episode records
        return camera

    def _detach(self, camera: OperatorCamera) -> None:
        with self._lock:
            if self._feed is camera:
                self._feed = None

    def drain(self) -> int:
        """Forget the tracked frames waiting (left from the pause before an episode); -> how many."""
        count = 0
        while self._frames.pending():
            try:
                self._frames.get(0.0)
            except (DeviceTimeout, DeviceDisconnected):
                break
            count += 1
        return count

    @property
    def image_size(self) -> tuple[int, int]:
        return self.video.width, self.video.height

    @property
    def dropped(self) -> int:
        return self._frames.dropped + self.late_frames

    @property
    def frames_seen(self) -> int:
        """Video frames gone through: tracked or skipped as late."""
        return self.frames_read + self.late_frames

    def start(self) -> None:
        with self._lock:
            if self._closed:
                raise DeviceDisconnected(f"operator source {self.video.source!r} is closed; create a new one")
            if self._thread is not None:
                return
            self._thread = threading.Thread(target=self._run, name="operator-tracker", daemon=True)
            self._thread.start()

    def read(self, timeout_s: float) -> OperatorHandFrame:
        """The next tracked frame; its geometry (MANO frame, wrist pose) is finished here, on the reader's thread,
        so the tracker thread runs MediaPipe back to back (the tracking rate is MediaPipe's, BENCHMARKS.md)."""
        deferred, image = self._frames.get(timeout_s)
        hand = deferred.result()
        hand.image = image
        return hand

    def _run(self) -> None:
        cfg, video = self.config, self.video
        period_s = 1.0 / video.fps
        is_file = not video.is_camera
        wall0 = clock0 = None
        reason = "closed"
        # Frames handed to the tracker and not yet collected, delivered in order. A tracker in its own process takes
        # the next frame while it tracks one (HandTracker.frames_in_flight), but only a frame that is already there
        # is handed over ahead: before this thread waits (for a frame, or for a file frame's time) it delivers what
        # is pending, so a frame's result never waits for the next frame to come.
        frames_in_flight = max(1, int(getattr(self.tracker, "frames_in_flight", 1)))
        in_flight: collections.deque = collections.deque()

        def deliver_pending() -> None:
            while in_flight:
                self._deliver(*in_flight.popleft())

        try:
            if self._prefetch:  # inside: a failure here must end the source too, not leave its readers waiting
                from retarget.trackers.video import PrefetchedVideo

                video = self.video = PrefetchedVideo(video, self.config.prefetch_frames)
            while not self._stop.is_set():
                if in_flight and not getattr(video, "frame_waiting", lambda: False)():
                    deliver_pending()
                frame = video.read()
                if frame is None:
                    ended = getattr(video, "end_reason", "")
                    reason = (f"video file {video.source} ended after {self.frames_seen} frames" if is_file else
                              f"camera {video.source} ended after {self.frames_seen} frames"
                              + (f" ({ended})" if ended else ""))
                    break
                if cfg.max_frames is not None and self.frames_seen >= cfg.max_frames:
                    reason = f"reached max_frames={cfg.max_frames} of video {video.source}"
                    break
                if is_file:
                    if wall0 is None:  # the video timeline starts now, on the wall clock and the process clock
                        wall0 = time.monotonic() - frame.timestamp_ns / NS_PER_S
                        clock0 = clock.now_ns() - frame.timestamp_ns
                    if cfg.pace_files:
                        lag_s = time.monotonic() - (wall0 + frame.timestamp_ns / NS_PER_S)
                        if lag_s > period_s:
                            self.late_frames += 1
                            continue
                        if lag_s < 0:
                            deliver_pending()
                            if self._stop.wait(max(0.0, wall0 + frame.timestamp_ns / NS_PER_S - time.monotonic())):
                                break
                    stamp_ns = clock0 + frame.timestamp_ns
                else:
                    stamp_ns = frame.timestamp_ns  # capture time on the process clock
                received_ns = getattr(frame, "host_time_ns", None) or clock.now_ns()
                depth = getattr(frame, "depth", None)
                self.tracker.submit(frame.rgb, stamp_ns, depth=depth, intrinsics=self._intrinsics)
                self.frames_read += 1
                in_flight.append((frame, depth, received_ns, stamp_ns))
                if len(in_flight) >= frames_in_flight:
                    self._deliver(*in_flight.popleft())
            if not self._stop.is_set():  # the video ended: the frames still with the tracker are tracked too
                deliver_pending()
        except Exception as exc:  # noqa: BLE001 - surfaced to readers and to `error`
            self.error = exc
            reason = f"the operator tracker failed on video {video.source}: {exc!r}"
        finally:
            self.end_reason = reason
            self._frames.finish(reason)
            camera = self._feed
            if camera is not None:
                camera._buffer.finish(reason)
            self.ended.set()
            if self._on_end is not None:
                self._on_end()

    def _deliver(self, frame, depth, received_ns: int, stamp_ns: int) -> None:
        """The tracker's next result (it is `frame`'s: results come in submission order) to the readers, and the
        image to the open episode's camera."""
        hand = self.tracker.collect()
        self.frames_tracked += int(hand.tracked)
        camera = self._feed
        if camera is not None:
            camera._buffer.put(RGBDFrame(color=frame.rgb, depth=depth, host_time_ns=received_ns,
                                         device_time_ns=stamp_ns, frame_index=frame.index))
        self._frames.put((hand, frame.rgb))

    def close(self) -> None:
        with self._lock:
            if self._closed:
                return
            self._closed = True
            thread = self._thread
        self._stop.set()
        if thread is not None:
            thread.join(timeout=self.config.thread_join_timeout_s)
        self._frames.close(f"operator source {self.video.source!r} was closed")
        self.camera.close()
        if thread is None or not thread.is_alive():  # never release what the thread may still be using
            self.video.close()
            self.tracker.close()
        self.ended.set()
