r"""Teleoperation and offline retargeting: the `retarget` package wired into recording.

    VideoSource (file at its fps | live camera) --> tracker thread --+--> TrackedOperatorSource (bounded, drops counted)
                                                                     |          |
                                                                     |          v
                                                                     |   TeleopController.step() each control tick:
                                                                     |   newest frame -> screen -> SeqRetargeter -> hand
                                                                     |                          \-> WristToArm -> TCP
                                                                     +--> OperatorCamera (bounded) --> recorder camera
                                                                          loop + encoder --> /camera/operator/color

The controller logs every operator frame as `/operator/hand` and each retargeted frame's diagnostics as
`/retarget/diagnostics` through `Command.extra_messages`. Frames it must not follow (no hand, NaN, the other hand,
the hand leaving the image, stale input) are marked untracked and hold the last safe target.

Offline: `retarget_video` writes a video's frames, keypoints, joint targets and diagnostics to an episode;
`retarget_keypoints` turns a (T, 21, 3) keypoint sequence into (T, 16) joint angles, batch or online.
"""

from __future__ import annotations

import dataclasses
import math
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from adaptac_collect import clock
from adaptac_collect.contract import codec
from adaptac_collect.contract import schema
from adaptac_collect.session.controllers import Command, Controller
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
from retarget.config import (
    RetargetConfig,
    TrackerConfig,
    WristPoseConfig,
    WristToArmConfig,
)
from retarget.optimizers.online import STATUS_HELD_NAN, STATUS_HELD_UNTRACKED
from retarget.trackers.base import default_intrinsics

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
        """Images lost: buffer overflow plus video frames skipped because the tracker was late for them."""
        return self._buffer.dropped + self._source.late_frames

    def start(self) -> None:
        self._source.start()

    def read(self, timeout_s: float) -> RGBDFrame:
        return self._buffer.get(timeout_s)

    def close(self) -> None:
        # Only this view: the source keeps feeding the controller until the source itself is closed.
        self._buffer.close(f"operator camera {self.name!r} was closed")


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
        self.video = video
        self.tracker = tracker
        # Given intrinsics go to the tracker (metric wrist pose); without them the tracker assumes its default
        # pinhole, which is then also what the episode's calibration records.
        self._intrinsics = intrinsics
        tracker_config = getattr(tracker, "config", None)
        wrist_cfg = getattr(tracker_config, "wrist_pose", None) or WristPoseConfig()
        self.camera_intrinsics = intrinsics or default_intrinsics(video.width, video.height, wrist_cfg)
        base_from_camera = np.eye(4) if base_from_camera is None else np.asarray(base_from_camera, dtype=np.float64)
        self.camera = OperatorCamera(self, camera_name, self.camera_intrinsics, base_from_camera,
                                     self.config.camera_buffer_frames)
        self._frames = SampleBuffer(self.config.buffer_frames, f"operator source {video.source!r}", "is the operator source started?")
        self._on_end = on_end
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._lock = threading.Lock()
        self._closed = False
        self.ended = threading.Event()  # set when no further frames will come (end of file, close, failure)
        self.end_reason = ""
        self.error: BaseException | None = None
        self.frames_read = 0  # frames tracked
        self.frames_tracked = 0
        self.late_frames = 0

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
        return self._frames.get(timeout_s)

    def _run(self) -> None:
        cfg, video = self.config, self.video
        period_s = 1.0 / video.fps
        is_file = not video.is_camera
        wall0 = clock0 = None
        reason = "closed"
        try:
            while not self._stop.is_set():
                frame = video.read()
                if frame is None:
                    reason = f"video file {video.source} ended after {self.frames_seen} frames"
                    break
                if cfg.max_frames is not None and frame.index >= cfg.max_frames:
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
                        if lag_s < 0 and self._stop.wait(-lag_s):
                            break
                    stamp_ns = clock0 + frame.timestamp_ns
                else:
                    stamp_ns = frame.timestamp_ns  # capture time on the process clock
                received_ns = clock.now_ns()
                hand = self.tracker.track(frame.rgb, stamp_ns, intrinsics=self._intrinsics)
                hand.image = frame.rgb
                self.frames_read += 1
                self.frames_tracked += int(hand.tracked)
                self.camera._buffer.put(RGBDFrame(color=frame.rgb, depth=None, host_time_ns=received_ns,
                                                  device_time_ns=stamp_ns, frame_index=frame.index))
                self._frames.put(hand)
        except Exception as exc:  # noqa: BLE001 - surfaced to readers and to `error`
            self.error = exc
            reason = f"the operator tracker failed on video {video.source}: {exc!r}"
        finally:
            self.end_reason = reason
            self._frames.finish(reason)
            self.camera._buffer.finish(reason)
            self.ended.set()
            if self._on_end is not None:
                self._on_end()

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


# ---- the teleop controller ----------------------------------------------------------------------------------------
@dataclass
class TeleopStats:
    ticks: int = 0
    commands: int = 0  # ticks that sent a command (after engaging)
    frames: int = 0  # operator frames received
    followed_frames: int = 0  # frames the controller followed (tracked, screened ok)
    held_frames: int = 0  # frames marked untracked (no hand, NaN, wrong side, outside the image) or held by the solver
    held_reasons: dict[str, int] = field(default_factory=dict)


def diagnostics_message(time_ns: int, tracking_lost: bool, cost: float, iterations: int, status: str,
                        frame_index: int):
    message = schema.RetargetDiagnosticsMsg(tracking_lost=bool(tracking_lost), cost=float(cost),
                                            iterations=int(iterations), status=str(status),
                                            frame_index=int(frame_index))
    schema.stamp(message, time_ns)
    return message


class TeleopController(Controller):
    """Each tick: the newest operator frame -> hand joint targets (SeqRetargeter) and a TCP target (WristToArm).

    `current_tcp_pose()` returns the arm's (7,) TCP pose (or None while unknown); it is read when the clutch engages,
    on the first followed frame, so the arm starts from where it is. Before that no command is sent (only the
    operator frames and diagnostics are logged). Frames that cannot be followed hold the last safe targets; every
    command is finite, within the hand's joint limits and inside `wrist_to_arm`'s workspace box.
    """

    def __init__(self, source: OperatorHandSource, current_tcp_pose: Callable[[], np.ndarray | None],
                 config: TeleopConfig | None = None, *, hand_model=None, image_size: tuple[int, int] | None = None,
                 camera_name: str = OPERATOR_CAMERA_NAME):
        from retarget.hand_model import LeapHandModel
        from retarget.optimizers import SeqRetargeter

        self.config = config or TeleopConfig()
        self.source = source
        self._current_tcp_pose = current_tcp_pose
        self.hand_model = hand_model or LeapHandModel(self.config.side)
        self.retargeter = SeqRetargeter(self.config.retarget, self.hand_model)
        self._lower, self._upper = self.retargeter.lower, self.retargeter.upper
        self.image_size = image_size or getattr(source, "image_size", None)
        self.camera_name = camera_name
        self.reset()

    @property
    def joint_names(self) -> tuple[str, ...]:
        return self.retargeter.joint_names

    @property
    def engaged(self) -> bool:
        return self.arm is not None and self.arm.engaged

    def reset(self) -> None:
        """Episode start: warm start, filter, pinch state and the clutch all start over."""
        self.retargeter.reset()
        self.arm = None  # WristToArm, built when the clutch engages
        self._hand_q = self.retargeter.problem.initial_q.copy()  # replaced by the first followed frame
        self._tcp: np.ndarray | None = None
        self._follow_frame: OperatorHandFrame | None = None  # newest followed frame
        self._follow_ns: int | None = None  # tick time it arrived
        self._last_tick_ns: int | None = None
        self.source_ended = False
        self.stats = TeleopStats()

    def _drain(self) -> list[OperatorHandFrame]:
        frames = []
        while True:
            try:
                frames.append(self.source.read(0.0))
            except DeviceTimeout:
                return frames
            except DeviceDisconnected:
                self.source_ended = True
                return frames

    def _count_hold(self, reason: str) -> None:
        self.stats.held_frames += 1
        self.stats.held_reasons[reason] = self.stats.held_reasons.get(reason, 0) + 1

    def step(self, now_ns: int) -> Command:
        cfg = self.config
        self.stats.ticks += 1
        messages = []
        newest = None
        for frame in self._drain():
            screened, reason = screen_frame(frame, cfg.side, self.image_size, cfg.min_keypoints_in_image_fraction)
            # Logged at its capture time (not this tick), so it aligns with the operator camera frame it came from.
            messages.append((schema.TOPIC_OPERATOR_HAND, codec.operator_hand_message(screened, self.camera_name),
                             frame.host_time_ns, frame.device_time_ns))
            self.stats.frames += 1
            newest = (screened, reason)
        if newest is not None:
            frame, reason = newest
            q = self.retargeter.retarget_frame(frame)  # holds its last output on untracked frames
            diag = self.retargeter.diagnostics
            status = reason or diag.status
            lost = reason is not None or diag.held
            messages.append((schema.TOPIC_RETARGET_DIAGNOSTICS,
                             diagnostics_message(frame.host_time_ns, lost, diag.cost, diag.iterations, status,
                                                 self.stats.frames - 1)))
            if lost:
                self._count_hold(status)
            else:
                self.stats.followed_frames += 1
                self._follow_frame, self._follow_ns = frame, now_ns
                if np.isfinite(q).all():
                    self._hand_q = np.minimum(np.maximum(q, self._lower), self._upper)
            if lost:
                # This newest frame is not followable: stop following the previous one too (hand gone).
                self._follow_frame = None
        fresh = (self._follow_frame is not None and self._follow_ns is not None
                 and (now_ns - self._follow_ns) / NS_PER_S <= cfg.stale_frame_timeout_s)
        if not self.engaged:
            if not fresh or not self._engage():
                return Command(tcp_target=None, hand_q=None, source=COMMAND_SOURCE_TELEOP, extra_messages=messages)
            dt = cfg.wrist_to_arm.control_dt
        else:
            dt = min(max((now_ns - self._last_tick_ns) / NS_PER_S, 1e-4), cfg.max_tick_dt_s)
        self._last_tick_ns = now_ns
        wrist = self._follow_frame.wrist_pose_camera if fresh else None
        tcp = self.arm.update_vector(wrist, tracked=fresh, dt=dt)
        if np.isfinite(tcp).all():
            self._tcp = tcp
        self.stats.commands += 1
        return Command(tcp_target=self._tcp.copy(), hand_q=self._hand_q.copy(), source=COMMAND_SOURCE_TELEOP,
                       extra_messages=messages)

    def _engage(self) -> bool:
        from retarget.wrist_to_arm import WristToArm

        pose = self._current_tcp_pose()
        if pose is None:
            return False
        pose = np.asarray(pose, dtype=np.float64)
        if pose.shape != (7,) or not np.isfinite(pose).all():
            return False
        self.arm = WristToArm(pose, self.config.wrist_to_arm)
        self.arm.engage()
        self._tcp = np.concatenate([self.arm.command[:3, 3], pose[3:] / np.linalg.norm(pose[3:])])
        return True


# ---- offline ------------------------------------------------------------------------------------------------------
@dataclass
class KeypointRetargetResult:
    qpos: np.ndarray  # (T, 16) joint-name order
    status: np.ndarray  # (T,) str
    cost: np.ndarray  # (T,) NaN on held frames
    iterations: np.ndarray  # (T,)
    joint_names: tuple[str, ...]
    seconds: float

    @property
    def held(self) -> np.ndarray:
        from retarget.optimizers import HELD_STATUSES

        return np.isin(self.status, HELD_STATUSES + (STATUS_HELD_WRONG_SIDE, STATUS_HELD_OUTSIDE_IMAGE))


def retarget_keypoints(keypoints, config: RetargetConfig | None = None, *, online: bool = False,
                       tracked=None, hand_model=None) -> KeypointRetargetResult:
    """(T, 21, 3) MANO-frame keypoints -> (T, 16) joint angles. `online`: frame by frame with warm start, exactly as
    teleoperation runs it; else the batched solver. Untracked / NaN / implausible frames hold the last solution."""
    from retarget.hand_model import LeapHandModel
    from retarget.optimizers import SeqRetargeter, retarget_batch
    from retarget.optimizers.online import validate_keypoints_shape

    config = config or RetargetConfig()
    hand_model = hand_model or LeapHandModel(config.side)
    keypoints = validate_keypoints_shape(keypoints, leading=(-1,))
    tracked = np.ones(len(keypoints), dtype=bool) if tracked is None else np.asarray(tracked, dtype=bool)
    t0 = time.perf_counter()
    if online:
        retargeter = SeqRetargeter(config, hand_model)
        qpos = np.empty((len(keypoints), len(hand_model.joint_names)))
        status = np.empty(len(keypoints), dtype=object)
        cost = np.empty(len(keypoints))
        iterations = np.zeros(len(keypoints), dtype=np.int64)
        for t, (frame, is_tracked) in enumerate(zip(keypoints, tracked, strict=True)):
            qpos[t] = retargeter.retarget(frame, tracked=bool(is_tracked))
            diag = retargeter.diagnostics
            status[t], cost[t], iterations[t] = diag.status, diag.cost, diag.iterations
        status = status.astype(str)
    else:
        qpos, diag = retarget_batch(keypoints, config, tracked=tracked, hand_model=hand_model,
                                    return_diagnostics=True)
        status, cost, iterations = diag.status, diag.cost, diag.iterations
    return KeypointRetargetResult(qpos, status, cost, iterations, tuple(hand_model.joint_names),
                                  time.perf_counter() - t0)


@dataclass
class OfflineEpisodeResult:
    path: Path
    frames: int
    tracked_frames: int  # followed: tracked and screened ok
    held_frames: int
    mean_cost: float  # over solved frames
    track_seconds: float
    retarget_seconds: float
    online: bool


class _CameraModel:
    """What `rigs.camera_calibration` reads from a camera, for a camera that exists only as a video file."""

    def __init__(self, intrinsics: CameraIntrinsics, base_from_camera: np.ndarray):
        self.intrinsics = intrinsics
        self.extrinsics_base_from_camera = base_from_camera


def retarget_video(video, episode_path, config: TeleopConfig | None = None, *, tracker=None, online: bool = False,
                   max_frames: int | None = None, task: str = "retarget", operator: str = "unknown",
                   intrinsics: CameraIntrinsics | None = None,
                   progress: Callable[[int], None] | None = None) -> OfflineEpisodeResult:
    """Track and retarget a video (a `VideoSource`) into an episode at `episode_path` (rig "offline").

    Topics: `/camera/operator/color` (JPEG) and `/camera/operator/calibration`, `/operator/hand`, `/hand/command`,
    `/retarget/diagnostics`, all stamped on the video timeline (episode start + frame time). The hand model URDF is
    attached. `online`: frame-by-frame as in teleoperation; else the batched solver over the whole sequence.
    `progress(n)` is called with the number of frames just processed. A failed run leaves no file behind.
    """
    from adaptac_collect.contract.writer import EpisodeWriter
    from adaptac_collect.session.recorder import RigDevices
    from adaptac_collect.session.rigs import Rig, camera_calibration, new_episode_info
    from retarget.hand_model import LeapHandModel
    from retarget.optimizers import SeqRetargeter, retarget_batch
    from retarget.trackers import make_tracker

    config = config or TeleopConfig()
    side = config.side
    model = LeapHandModel(side)
    names = tuple(model.joint_names)
    owns_tracker = tracker is None
    tracker = tracker or make_tracker(config.tracker, clock_ns=clock.now_ns)
    camera_intrinsics = intrinsics or default_intrinsics(video.width, video.height, config.tracker.wrist_pose)
    base_from_camera = np.asarray(config.wrist_to_arm.base_from_camera, dtype=np.float64)
    info = new_episode_info(task, operator, Rig(OFFLINE_RIG_NAME, RigDevices(), hand_side=side))
    calibration = {f"camera/{OPERATOR_CAMERA_NAME}": camera_calibration(
        OPERATOR_CAMERA_NAME, _CameraModel(camera_intrinsics, base_from_camera))}
    robot = {"hand": f"leap_hand_{side}", "hand_model_sha256": model.model_hash(),
             "retarget_method": config.retarget.mode, "retarget_solver": "online" if online else "batch",
             "source_video": str(video.source)}
    writer = EpisodeWriter(episode_path, info, calibration, robot, model.urdf_xml())
    frame_id = schema.camera_frame(OPERATOR_CAMERA_NAME)
    t0_ns = info.start_time_ns
    retargeter = SeqRetargeter(config.retarget, model) if online else None
    stamps, keypoints, tracked, reasons = [], [], [], []
    track_s = retarget_s = 0.0
    costs: list[float] = []
    try:
        writer.write(schema.camera_calibration_topic(OPERATOR_CAMERA_NAME),
                     codec.calibration_message(camera_intrinsics, t0_ns, frame_id), t0_ns, t0_ns)
        for frame in video:
            if max_frames is not None and frame.index >= max_frames:
                break
            stamp = t0_ns + frame.timestamp_ns
            start = time.perf_counter()
            hand = tracker.track(frame.rgb, stamp, intrinsics=intrinsics)
            track_s += time.perf_counter() - start
            hand.host_time_ns = hand.device_time_ns = stamp  # the video timeline, not the processing time
            hand, reason = screen_frame(hand, side, (video.width, video.height),
                                        config.min_keypoints_in_image_fraction)
            writer.write(schema.camera_color_topic(OPERATOR_CAMERA_NAME),
                         codec.encode_color(frame.rgb, stamp, frame_id, config.jpeg_quality), stamp, stamp)
            writer.write(schema.TOPIC_OPERATOR_HAND, codec.operator_hand_message(hand, OPERATOR_CAMERA_NAME),
                         stamp, stamp)
            if online:
                start = time.perf_counter()
                q = retargeter.retarget_frame(hand)
                retarget_s += time.perf_counter() - start
                diag = retargeter.diagnostics
                _write_joint_frame(writer, names, stamp, q, reason, diag.status, diag.held, diag.cost,
                                   diag.iterations, len(stamps), costs)
            else:
                keypoints.append(hand.keypoints_3d)
                tracked.append(hand.tracked)
                reasons.append(reason)
            stamps.append(stamp)
            if progress is not None:
                progress(1)
        if not stamps:
            raise ValueError(f"video {video.source} gave no frames to retarget")
        if not online:
            start = time.perf_counter()
            qpos, diag = retarget_batch(np.stack(keypoints), config.retarget, tracked=np.array(tracked),
                                        hand_model=model, return_diagnostics=True)
            retarget_s = time.perf_counter() - start
            for t, stamp in enumerate(stamps):
                _write_joint_frame(writer, names, stamp, qpos[t], reasons[t], str(diag.status[t]),
                                   bool(diag.held[t]), float(diag.cost[t]), int(diag.iterations[t]), t, costs)
        held = len(stamps) - len(costs)
        end_ns = stamps[-1]
        path = writer.close(end_record={
            "end_time_ns": str(end_ns), "duration_s": f"{(end_ns - t0_ns) / 1e9:.3f}", "total_dropped": "0",
            "disconnected": "", "frames": str(len(stamps)), "held_frames": str(held),
        })
    except BaseException:
        writer.abort()
        writer.recording_path.unlink(missing_ok=True)  # offline output is reproducible: leave nothing half-written
        raise
    finally:
        if owns_tracker:
            tracker.close()
    return OfflineEpisodeResult(path, len(stamps), len(costs), held, float(np.mean(costs)) if costs else math.nan,
                                track_s, retarget_s, online)


def _write_joint_frame(writer, names, stamp, q, reason, status, held, cost, iterations, index, costs) -> None:
    lost = reason is not None or held
    writer.write(schema.TOPIC_HAND_COMMAND, codec.joint_message(names, stamp, q), stamp, stamp)
    writer.write(schema.TOPIC_RETARGET_DIAGNOSTICS,
                 diagnostics_message(stamp, lost, cost, iterations, reason or status, index), stamp, stamp)
    if not lost:
        costs.append(cost)
