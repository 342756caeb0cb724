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

The controller lives here; its configuration in `teleop_config`, the operator source in `operator_source`, the
offline paths in `offline_retarget`."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from adaptac_collect.contract import codec
from adaptac_collect.contract import schema
from adaptac_collect.session.controllers import Command, Controller
from adaptac_collect.session.operator_source import screen_frame
from adaptac_collect.session.teleop_config import (
    COMMAND_SOURCE_TELEOP,
    NS_PER_S,
    OPERATOR_CAMERA_NAME,
    TeleopConfig,
)
from retarget.trackers.base import POSE_DEPTH_MISSING
from adaptac_collect.devices.base import (
    DeviceDisconnected,
    DeviceTimeout,
    OperatorHandFrame,
    OperatorHandSource,
)

# ---- the teleop controller ----------------------------------------------------------------------------------------
@dataclass
class TeleopStats:
    ticks: int = 0
    commands: int = 0  # ticks that sent a command (after engaging)
    frames: int = 0  # operator frames received
    followed_frames: int = 0  # frames the controller followed (tracked, screened ok)
    held_frames: int = 0  # frames marked untracked (no hand, NaN, wrong side, outside the image) or held by the solver
    held_reasons: dict[str, int] = field(default_factory=dict)
    wrist_sources: dict[str, int] = field(default_factory=dict)  # followed frames by wrist source (depth, pnp, ...)
    wrist_outliers: int = 0  # followed frames whose wrist position the filter rejected (the arm held)

    @property
    def depth_fallbacks(self) -> int:
        """Frames with depth but no valid reading at the wrist: their wrist position is the monocular fit."""
        return self.wrist_sources.get(POSE_DEPTH_MISSING, 0)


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
        from retarget.trackers.wrist_filter import WristPoseFilter

        self.config = config or TeleopConfig()
        self.source = source
        self._current_tcp_pose = current_tcp_pose
        self.hand_model = hand_model or LeapHandModel(self.config.side)
        self.retargeter = SeqRetargeter(self.config.retarget, self.hand_model)
        self.wrist_filter = WristPoseFilter(self.config.wrist_filter)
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
        """Episode start: warm start, filter, pinch state and the clutch all start over; frames left waiting from
        the pause before the episode are dropped (the operator has moved since)."""
        drain = getattr(self.source, "drain", None)
        if drain is not None:
            drain()
        self.retargeter.reset()
        self.wrist_filter.reset()
        self.arm = None  # WristToArm, built when the clutch engages
        self._hand_q = self.retargeter.problem.initial_q.copy()  # replaced by the first followed frame
        self._tcp: np.ndarray | None = None
        self._follow_frame: OperatorHandFrame | None = None  # newest followed frame
        self._follow_wrist: np.ndarray | None = None  # its wrist pose, filtered (None: rejected as an outlier)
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
            wrist = self._filter_wrist(screened) if reason is None else None
            newest = (screened, reason, wrist)
        if newest is not None:
            frame, reason, wrist = newest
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
                self._follow_frame, self._follow_ns, self._follow_wrist = frame, now_ns, wrist
                if np.isfinite(q).all():
                    self._hand_q = np.minimum(np.maximum(q, self._lower), self._upper)
            if lost:
                # This newest frame is not followable: stop following the previous one too (hand gone); the wrist
                # filter starts over where the hand comes back (the clutch re-anchors there).
                self._follow_frame = None
                self.wrist_filter.reset()
        fresh = (self._follow_frame is not None and self._follow_ns is not None
                 and (now_ns - self._follow_ns) / NS_PER_S <= cfg.stale_frame_timeout_s)
        if not self.engaged:
            if not fresh or not self._engage():
                return Command(tcp_target=None, hand_q=None, source=COMMAND_SOURCE_TELEOP, extra_messages=messages)
            dt = cfg.wrist_to_arm.control_dt
        else:
            dt = min(max((now_ns - self._last_tick_ns) / NS_PER_S, 1e-4), cfg.max_tick_dt_s)
        self._last_tick_ns = now_ns
        wrist = self._follow_wrist if fresh else None
        tcp = self.arm.update_vector(wrist, tracked=wrist is not None, dt=dt)
        if np.isfinite(tcp).all():
            self._tcp = tcp
        self.stats.commands += 1
        return Command(tcp_target=self._tcp.copy(), hand_q=self._hand_q.copy(), source=COMMAND_SOURCE_TELEOP,
                       extra_messages=messages)

    def _filter_wrist(self, frame: OperatorHandFrame) -> np.ndarray | None:
        """Every followable frame goes through the wrist filter (its time base is the camera's, frame by frame);
        -> the filtered wrist pose, None when it has none or the filter rejected it."""
        source = frame.wrist_source or "unknown"
        self.stats.wrist_sources[source] = self.stats.wrist_sources.get(source, 0) + 1
        if not np.isfinite(frame.wrist_pose_camera).all():
            return None
        wrist = self.wrist_filter(frame.wrist_pose_camera, frame.device_time_ns, frame.wrist_source)
        self.stats.wrist_outliers += wrist is None
        return wrist

    def end_record(self) -> dict[str, str]:
        """Into the episode's end record: where the wrist positions came from, and what the filter rejected."""
        sources = ",".join(f"{k}:{v}" for k, v in sorted(self.stats.wrist_sources.items()))
        return {"teleop_wrist_sources": sources, "teleop_wrist_outliers": str(self.stats.wrist_outliers)}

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
