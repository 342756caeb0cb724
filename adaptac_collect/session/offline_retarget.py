"""Offline retargeting into episodes: `retarget_video` writes a video's frames, keypoints, joint targets and
diagnostics to an episode; `retarget_keypoints` turns (T, 21, 3) keypoints into (T, 16) joint angles."""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from adaptac_collect import clock
from adaptac_collect.session.operator_source import screen_frame
from adaptac_collect.session.teleop import diagnostics_message
from adaptac_collect.session.teleop_config import (
    OFFLINE_RIG_NAME,
    OPERATOR_CAMERA_NAME,
    STATUS_HELD_OUTSIDE_IMAGE,
    STATUS_HELD_WRONG_SIDE,
    TeleopConfig,
)
from adaptac_collect.contract import codec
from adaptac_collect.contract import schema
from adaptac_collect.devices.base import (
    CameraIntrinsics,
)
from retarget.config import (
    RetargetConfig,
)
from retarget.trackers.base import default_intrinsics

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
