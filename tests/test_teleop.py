"""Teleoperation and offline retargeting wired into recording: the CLI as a user runs it (real subprocesses on the
shared hand video and keypoints, the real MuJoCo rig), the tracked video source, and the controller's safety holds."""

from __future__ import annotations

import collections
import dataclasses
import subprocess
import sys
import re
import time
from pathlib import Path

import numpy as np
import pytest

from adaptac_collect.contract import schema
from adaptac_collect.contract.codec import decode_color
from adaptac_collect.devices.base import (
    DeviceDisconnected,
    DeviceTimeout,
    OperatorHandFrame,
    OperatorHandSource,
)
from adaptac_collect.contract.reader import Episode
from adaptac_collect.session.offline_retarget import retarget_keypoints
from adaptac_collect.session.operator_source import TrackedOperatorSource
from adaptac_collect.session.teleop import TeleopController
from adaptac_collect.session.teleop_config import (
    STATUS_HELD_OUTSIDE_IMAGE,
    STATUS_HELD_WRONG_SIDE,
    OperatorSourceConfig,
    TeleopConfig,
)
from retarget.config import MediaPipeConfig, RetargetConfig, TrackerConfig
from retarget.hand_model import LeapHandModel
from retarget.keypoints_io import load_keypoints
from retarget.optimizers import SeqRetargeter
from retarget.optimizers.online import STATUS_HELD_NAN, STATUS_HELD_UNTRACKED
from retarget.wrist_to_arm import rotation_exp

SHARED = Path(__file__).resolve().parents[1].parent / "shared"
VIDEO = SHARED / "data" / "human_hand" / "human_hand_video.mp4"
KEYPOINTS_PKL = SHARED / "data" / "human_hand" / "human_joint_right.pkl"
MODEL = SHARED / "models" / "hand_landmarker.task"
VIDEO_FRAMES = 60
VIDEO_FPS = 30.0
LIMIT_TOL = 1e-9
TCP_SERVO_TOL_M = 0.01  # measured TCP may trail the commanded one by the sim servo's tracking error
START_TCP = np.array([0.35, 0.0, 0.30, 0.7071067811865476, 0.0, 0.7071067811865476, 0.0])  # sim home, palm down
IMAGE_SIZE = (1280, 720)

HAND = LeapHandModel("right")


def need_shared(*paths: Path) -> None:
    for path in paths:
        if not path.is_file():
            pytest.skip(f"shared file {path} is absent (needs ../shared next to the repository)")


def run_cli(*args, check=True, timeout=180):
    result = subprocess.run([sys.executable, "-m", "adaptac_collect.cli", *map(str, args)], capture_output=True,
                            text=True, timeout=timeout)
    if check and result.returncode != 0:
        raise AssertionError(f"adaptac-collect {' '.join(map(str, args))} failed:\n{result.stdout}\n{result.stderr}")
    return result


def within_limits(q: np.ndarray) -> bool:
    return bool(np.all(np.isfinite(q)) and np.all(q >= HAND.lower - LIMIT_TOL) and np.all(q <= HAND.upper + LIMIT_TOL))


def within_box(points: np.ndarray, lo, hi, tol: float = 1e-9) -> bool:
    return bool(np.all(points >= np.asarray(lo) - tol) and np.all(points <= np.asarray(hi) + tol))


# ---------------------------------------------------------------- retarget-keypoints


def test_retarget_keypoints_cli_batch_and_online(tmp_path):
    need_shared(KEYPOINTS_PKL)
    out_batch, out_online = tmp_path / "q_batch.npy", tmp_path / "q_online.npy"
    stdout = run_cli("retarget-keypoints", KEYPOINTS_PKL, "--hand", "right", "--method", "dexpilot",
                     "--output", out_batch).stdout
    assert "621 frames" in stdout and "(621, 16)" in stdout and "'0', '1'" in stdout
    run_cli("retarget-keypoints", KEYPOINTS_PKL, "--hand", "right", "--method", "dexpilot", "--online",
            "--output", out_online)
    q_batch, q_online = np.load(out_batch), np.load(out_online)
    assert q_batch.shape == q_online.shape == (621, 16)
    assert within_limits(q_batch) and within_limits(q_online)
    assert np.all(q_online.std(axis=0)[[1, 5, 9]] > 0.05)  # the fingers really move over the sequence
    # --online is exactly the teleop path: SeqRetargeter frame by frame with warm start.
    retargeter = SeqRetargeter(RetargetConfig(side="right", mode="dexpilot"), HAND)
    expected = np.stack([retargeter.retarget(k) for k in load_keypoints(KEYPOINTS_PKL)])
    np.testing.assert_allclose(q_online, expected, atol=1e-12)
    # The batch solver minimises the same objective: close to online on nearly every frame.
    frame_diff = np.max(np.abs(q_batch - q_online), axis=1)
    assert np.median(frame_diff) < 0.05


def test_retarget_keypoints_holds_nan_frames():
    need_shared(KEYPOINTS_PKL)
    keypoints = load_keypoints(KEYPOINTS_PKL)[:40].copy()
    keypoints[20:25] = np.nan
    tracked = np.isfinite(keypoints).all(axis=(1, 2))
    for online in (False, True):
        result = retarget_keypoints(keypoints, RetargetConfig(), online=online, tracked=tracked)
        assert result.qpos.shape == (40, 16) and within_limits(result.qpos)
        assert list(result.held) == [not t for t in tracked]
        for t in range(20, 25):
            np.testing.assert_array_equal(result.qpos[t], result.qpos[19])


def test_retarget_keypoints_errors_name_the_file(tmp_path):
    missing = tmp_path / "missing.pkl"
    result = run_cli("retarget-keypoints", missing, "--output", tmp_path / "q.npy", check=False)
    assert result.returncode == 1 and str(missing) in result.stderr and "does not exist" in result.stderr
    broken = tmp_path / "broken.pkl"
    broken.write_bytes(b"\x80\x04 this is not a pickle")
    result = run_cli("retarget-keypoints", broken, "--output", tmp_path / "q.npy", check=False)
    assert result.returncode == 1 and str(broken) in result.stderr and "not a readable keypoint pickle" in result.stderr
    good = tmp_path / "good.npy"
    np.save(good, np.zeros((3, 21, 3)))
    result = run_cli("retarget-keypoints", good, "--output", tmp_path / "q.txt", check=False)
    assert result.returncode == 1 and ".npy" in result.stderr


# ---------------------------------------------------------------- retarget VIDEO


def test_retarget_video_cli_writes_an_offline_episode(tmp_path):
    need_shared(VIDEO, MODEL)
    path = tmp_path / "offline.mcap"
    result = run_cli("retarget", VIDEO, "--hand", "right", "--output", path, "--max-frames", VIDEO_FRAMES,
                     "--model", MODEL)
    assert f"retargeted {VIDEO_FRAMES} frames" in result.stdout and "/retarget/diagnostics" in result.stdout
    assert "frame/s" in result.stderr  # the tqdm progress bar
    with Episode(path) as episode:
        topics = episode.topics()
        for topic in ("/camera/operator/color", schema.TOPIC_OPERATOR_HAND, schema.TOPIC_HAND_COMMAND,
                      schema.TOPIC_RETARGET_DIAGNOSTICS):
            assert topics[topic].count == VIDEO_FRAMES, topic
        assert topics["/camera/operator/calibration"].count == 1
        assert episode.info.rig == "offline" and episode.info.hand_side == "right"
        assert episode.hand_model_urdf and "<robot" in episode.hand_model_urdf
        assert "camera/operator" in episode.calibration
        images = list(episode.messages("/camera/operator/color"))
        stamps = np.array([m.log_time_ns for m in images])
        np.testing.assert_allclose(np.diff(stamps), 1e9 / VIDEO_FPS, atol=1)  # the video's own timeline
        assert decode_color(images[0].message).shape == (720, 1280, 3)
        hands = [m.message for m in episode.messages(schema.TOPIC_OPERATOR_HAND)]
        q = np.array([m.message.position for m in episode.messages(schema.TOPIC_HAND_COMMAND)])
        names = [tuple(m.message.names) for m in episode.messages(schema.TOPIC_HAND_COMMAND)]
        diags = [m.message for m in episode.messages(schema.TOPIC_RETARGET_DIAGNOSTICS)]
    assert set(names) == {HAND.joint_names}
    assert within_limits(q) and np.all(q.std(axis=0)[[1, 5]] > 0.01)
    assert sum(h.tracked for h in hands) >= VIDEO_FRAMES - 2
    assert [d.frame_index for d in diags] == list(range(VIDEO_FRAMES))
    for hand, diag in zip(hands, diags, strict=True):
        assert diag.tracking_lost == (not hand.tracked)
        if not diag.tracking_lost:
            assert np.isfinite(diag.cost) and diag.iterations > 0 and diag.status in ("ok", "max_iterations")
    # The recorded keypoints retargeted in-process give the recorded joints (float32 storage: near, not equal).
    keypoints = np.array([np.array(h.keypoints_3d).reshape(21, 3) for h in hands])
    redo = retarget_keypoints(keypoints, RetargetConfig(), tracked=np.array([h.tracked for h in hands])).qpos
    assert np.median(np.max(np.abs(redo - q), axis=1)) < 0.02


def test_retarget_video_online_matches_the_teleop_retargeter(tmp_path):
    need_shared(VIDEO, MODEL)
    path = tmp_path / "online.mcap"
    frames = 20
    run_cli("retarget", VIDEO, "--output", path, "--max-frames", frames, "--online", "--method", "vector",
            "--model", MODEL, "--quiet")
    with Episode(path) as episode:
        hands = [m.message for m in episode.messages(schema.TOPIC_OPERATOR_HAND)]
        q = np.array([m.message.position for m in episode.messages(schema.TOPIC_HAND_COMMAND)])
        robot = episode.metadata[schema.METADATA_ROBOT]
    assert robot["retarget_method"] == "vector" and robot["retarget_solver"] == "online"
    retargeter = SeqRetargeter(RetargetConfig(mode="vector"), HAND)
    redo = np.stack([retargeter.retarget(np.array(h.keypoints_3d).reshape(21, 3), h.tracked) for h in hands])
    assert q.shape == (frames, 16) and within_limits(q)
    assert np.max(np.abs(redo - q)) < 0.02


def test_undecodable_or_missing_video_gives_a_clear_error(tmp_path):
    broken = tmp_path / "broken.mp4"
    broken.write_bytes(b"definitely not an mp4 file" * 10)
    for args in (("retarget", broken, "--output", tmp_path / "x.mcap"),
                 ("teleop", "--rig", "sim", "--source", broken, "--out", tmp_path)):
        result = run_cli(*args, check=False)
        assert result.returncode == 1, result.stdout
        assert str(broken) in result.stderr and "cannot open video file" in result.stderr
    missing = tmp_path / "missing.mp4"
    result = run_cli("retarget", missing, "--output", tmp_path / "x.mcap", check=False)
    assert result.returncode == 1 and str(missing) in result.stderr and "does not exist" in result.stderr
    assert not list(tmp_path.glob("*.mcap*"))  # nothing half-written


# ---------------------------------------------------------------- teleop on the sim rig


@pytest.fixture(scope="module")
def teleop_episode(tmp_path_factory):
    need_shared(VIDEO, MODEL)
    out = tmp_path_factory.mktemp("teleop")
    result = run_cli("teleop", "--rig", "sim", "--source", VIDEO, "--duration", "4", "--task", "wave",
                     "--out", out, "--model", MODEL)
    episodes = sorted((out / "wave").glob("*.mcap"))
    assert len(episodes) == 1, result.stdout
    return episodes[0], result.stdout


def test_teleop_cli_records_every_promised_topic(teleop_episode):
    path, stdout = teleop_episode
    assert "teleoperating the sim rig" in stdout and "[" in stdout and "drops total" in stdout
    with Episode(path) as episode:
        topics = episode.topics()
        for topic in (schema.TOPIC_OPERATOR_HAND, schema.TOPIC_HAND_COMMAND, schema.TOPIC_ARM_COMMAND,
                      schema.TOPIC_ACTION, schema.TOPIC_RETARGET_DIAGNOSTICS, "/camera/operator/color",
                      "/camera/operator/calibration", "/camera/main/color", "/camera/main/depth", schema.TOPIC_TACTILE,
                      schema.TOPIC_HAND_STATE, schema.TOPIC_ARM_STATE, schema.TOPIC_TF, schema.TOPIC_RECORDER_STATS):
            assert topics[topic].count > 0, topic
        # a person in the loop: real time, stopped by --duration 4 (the video lasts 20.7 s); start-up under load adds
        assert 0 < episode.duration_s < 10
        assert episode.end_record["pacing"] == "realtime"
        # The operator video plays at its own 30 fps; late frames are skipped and counted, not slowed down (how
        # many a machine skips depends on its speed: benchmarks/retarget.py measures it).
        frames, _late = map(int, re.search(r"operator: (\d+) frames from .*?, (\d+) skipped late", stdout).groups())
        assert topics["/camera/operator/color"].count > 0 and frames > 0
        assert episode.info.rig == "sim" and episode.info.task == "wave"
        assert "camera/operator" in episode.calibration and "camera/main" in episode.calibration
        assert episode.metadata[schema.METADATA_ROBOT]["teleop_source"] == str(VIDEO)
        hands = [m.message for m in episode.messages(schema.TOPIC_OPERATOR_HAND)]
        hand_q = np.array([m.message.position for m in episode.messages(schema.TOPIC_HAND_COMMAND)])
        tcp_cmd = np.array([m.message.tcp_target for m in episode.messages(schema.TOPIC_ARM_COMMAND)])
        tcp_state = np.array([m.message.tcp_pose for m in episode.messages(schema.TOPIC_ARM_STATE)])
        actions = [m.message for m in episode.messages(schema.TOPIC_ACTION)]
        image = decode_color(next(episode.messages("/camera/operator/color")).message)
    assert sum(h.tracked for h in hands) >= 0.9 * len(hands)
    assert {a.source for a in actions} == {"teleop"} and len(actions[0].values) == schema.ACTION_DIM
    assert within_limits(hand_q) and np.ptp(hand_q, axis=0).max() > 0.05  # the hand follows the operator
    workspace = TeleopConfig().wrist_to_arm
    assert within_box(tcp_cmd[:, :3], workspace.workspace_min, workspace.workspace_max)
    assert within_box(tcp_state[:, :3], workspace.workspace_min, workspace.workspace_max, TCP_SERVO_TOL_M)
    np.testing.assert_allclose(np.linalg.norm(tcp_cmd[:, 3:], axis=1), 1.0, atol=1e-9)
    assert image.shape == (720, 1280, 3)


def test_teleop_stops_at_the_end_of_the_video(tmp_path):
    need_shared(VIDEO, MODEL)
    path = tmp_path / "short.mcap"
    frames = 30
    result = run_cli("teleop", "--source", VIDEO, "--duration", "30", "--max-frames", frames, "--output", path,
                     "--model", MODEL, "--quiet")
    assert f"reached max_frames={frames}" in result.stdout  # the end of the video stopped it, not --duration
    with Episode(path) as episode:
        assert episode.duration_s < 30
        assert 0 < episode.topics()["/camera/operator/color"].count <= frames


# ---------------------------------------------------------------- the tracked operator source


def tracker_config() -> TrackerConfig:
    return TrackerConfig(side="right", mediapipe=MediaPipeConfig(model_path=str(MODEL)))


def make_source(frames: int, pace: bool, buffer_frames: int = 64):
    from adaptac_collect import clock
    from retarget.trackers import MediaPipeHandTracker, VideoSource

    config = OperatorSourceConfig(buffer_frames=buffer_frames, camera_buffer_frames=buffer_frames, pace_files=pace,
                                  max_frames=frames)
    # stamps on the process clock, as the CLI builds them
    return TrackedOperatorSource(VideoSource(VIDEO, clock_ns=clock.now_ns),
                                 MediaPipeHandTracker(tracker_config(), clock_ns=clock.now_ns), config)


def read_all(source, timeout_s: float = 2.0) -> list:
    out = []
    while True:
        try:
            out.append(source.read(timeout_s))
        except DeviceDisconnected as exc:
            return out, str(exc)


def test_tracked_source_delivers_frames_at_the_video_fps_then_disconnects():
    need_shared(VIDEO, MODEL)
    frames = 24
    source = make_source(frames, pace=True)
    with pytest.raises(DeviceTimeout):
        source.read(0.0)  # not started: nothing yet
    try:
        start = time.monotonic()
        source.start()
        hands, reason = read_all(source)
        elapsed = time.monotonic() - start
        images = []
        while True:
            try:
                images.append(source.camera.read(0.0))
            except DeviceDisconnected:
                break
    finally:
        source.close()
    assert f"max_frames={frames}" in reason
    assert len(hands) + source.late_frames == frames and source.dropped == source.late_frames
    assert elapsed >= (frames - 1) / VIDEO_FPS - 0.05  # paced: a file plays no faster than its fps
    assert sum(h.tracked for h in hands) >= len(hands) - 1
    assert all(h.image is not None and h.image.shape == (720, 1280, 3) for h in hands)
    stamps = np.array([h.device_time_ns for h in hands])
    assert np.all(np.diff(stamps) > 0)
    periods = np.diff(stamps) / (1e9 / VIDEO_FPS)
    np.testing.assert_allclose(periods, np.round(periods), atol=1e-6)  # whole video frames apart (late ones skipped)
    assert [i.frame_index for i in images] == sorted(i.frame_index for i in images) and len(images) == len(hands)
    assert source.camera.intrinsics.width == 1280 and source.camera.intrinsics.height == 720


def test_tracked_source_counts_what_a_full_buffer_drops():
    need_shared(VIDEO, MODEL)
    frames, capacity = 12, 2
    source = make_source(frames, pace=False, buffer_frames=capacity)
    try:
        source.start()
        assert source.ended.wait(30)
        hands, _ = read_all(source)
    finally:
        source.close()
    assert len(hands) == capacity and source.dropped == frames - capacity and source.camera.dropped == frames - capacity
    assert source.frames_read == frames


# ---------------------------------------------------------------- the controller's holds


class QueueOperatorSource(OperatorHandSource):
    """Frames pushed by the test, read through the device interface (as the recorder's controller reads them)."""

    def __init__(self, image_size=IMAGE_SIZE):
        self.frames = collections.deque()
        self.image_size = image_size
        self.finished = False

    def push(self, frame: OperatorHandFrame) -> None:
        self.frames.append(frame)

    def read(self, timeout_s: float) -> OperatorHandFrame:
        if self.frames:
            return self.frames.popleft()
        if self.finished:
            raise DeviceDisconnected("test source finished")
        raise DeviceTimeout("no frame")

    def close(self) -> None:
        self.finished = True


def wrist_pose(position, rotvec=(0.0, 0.0, 0.0)) -> np.ndarray:
    pose = np.eye(4)
    pose[:3, :3] = rotation_exp(np.asarray(rotvec, dtype=float))
    pose[:3, 3] = position
    return pose


def operator_frame(keypoints, wrist, t_ns: int, tracked: bool = True, handedness: str = "right",
                   keypoints_2d=None) -> OperatorHandFrame:
    if keypoints_2d is None:  # a hand in the middle of the image
        keypoints_2d = np.array(IMAGE_SIZE) / 2 + 100 * np.asarray(keypoints)[:, :2] / 0.1
    return OperatorHandFrame(keypoints_3d=np.asarray(keypoints, dtype=float), keypoints_2d=keypoints_2d,
                             handedness=handedness, score=0.95, wrist_pose_camera=wrist, tracked=tracked,
                             host_time_ns=t_ns, device_time_ns=t_ns)


TICK_NS = int(1e9 / 30)


@pytest.fixture
def human_keypoints():
    need_shared(KEYPOINTS_PKL)
    return load_keypoints(KEYPOINTS_PKL)


def test_controller_waits_for_a_tracked_frame_then_engages_from_the_arm_pose(human_keypoints):
    source = QueueOperatorSource()
    controller = TeleopController(source, lambda: START_TCP, TeleopConfig())
    untracked = dataclasses.replace(operator_frame(np.full((21, 3), np.nan), np.full((4, 4), np.nan), 0),
                                    tracked=False, handedness="")
    source.push(untracked)
    command = controller.step(TICK_NS)
    assert command.tcp_target is None and command.hand_q is None and not controller.engaged
    topics = [extra[0] for extra in command.extra_messages]
    assert topics == [schema.TOPIC_OPERATOR_HAND, schema.TOPIC_RETARGET_DIAGNOSTICS]
    diag = command.extra_messages[1][1]
    assert diag.tracking_lost and diag.status == STATUS_HELD_UNTRACKED
    source.push(operator_frame(human_keypoints[0], wrist_pose([0.1, 0.0, 0.6]), 2 * TICK_NS))
    command = controller.step(2 * TICK_NS)
    assert controller.engaged and command.source == "teleop"
    np.testing.assert_allclose(command.tcp_target, START_TCP, atol=1e-12)  # engaging never moves the arm
    assert within_limits(command.hand_q)
    assert not command.extra_messages[1][1].tracking_lost
    controller.reset()  # a new episode: clutch out, retargeter state cleared
    assert not controller.engaged and controller.retargeter.diagnostics is None
    assert controller.step(3 * TICK_NS).tcp_target is None


def test_controller_holds_its_last_command_on_bad_frames(human_keypoints):
    source = QueueOperatorSource()
    controller = TeleopController(source, lambda: START_TCP, TeleopConfig())
    still = wrist_pose([0.1, 0.0, 0.6])
    t = 0
    for k in range(10):  # a steady wrist: the arm stays where it is, the fingers follow the keypoints
        t += TICK_NS
        source.push(operator_frame(human_keypoints[k], still, t))
        good = controller.step(t)
    np.testing.assert_allclose(good.tcp_target, START_TCP, atol=1e-9)
    far = wrist_pose([1.5, -1.0, 3.0], (0.0, 2.0, 0.0))  # what a glitching tracker might report
    other_hand = human_keypoints[300]
    nan_keypoints = np.array(other_hand)
    nan_keypoints[4] = np.nan
    outside = np.full((21, 2), -500.0)
    bad_frames = {
        STATUS_HELD_UNTRACKED: operator_frame(other_hand, far, 0, tracked=False),
        STATUS_HELD_NAN: operator_frame(nan_keypoints, far, 0),
        STATUS_HELD_WRONG_SIDE: operator_frame(other_hand, far, 0, handedness="left"),
        STATUS_HELD_OUTSIDE_IMAGE: operator_frame(other_hand, far, 0, keypoints_2d=outside),
    }
    for status, frame in bad_frames.items():
        for _ in range(3):
            t += TICK_NS
            source.push(dataclasses.replace(frame, host_time_ns=t, device_time_ns=t))
            command = controller.step(t)
            np.testing.assert_array_equal(command.hand_q, good.hand_q, err_msg=status)
            np.testing.assert_allclose(command.tcp_target, good.tcp_target, atol=1e-9, err_msg=status)
            hand_message, diag = (extra[1] for extra in command.extra_messages)
            assert not hand_message.tracked and diag.tracking_lost and diag.status == status
    # No frames at all for longer than the stale timeout (tracker stalled): still holding.
    for _ in range(30):
        t += TICK_NS
        command = controller.step(t)
        assert command.extra_messages == []
        np.testing.assert_array_equal(command.hand_q, good.hand_q)
        np.testing.assert_allclose(command.tcp_target, good.tcp_target, atol=1e-9)
    assert controller.stats.held_frames == 12 and controller.stats.followed_frames == 10
    # The hand comes back, moved: the arm follows from where it held (re-anchored: no jump), the fingers follow too.
    for k in range(20):
        t += TICK_NS
        source.push(operator_frame(human_keypoints[300 + k], wrist_pose([0.1, -0.1, 0.5]), t))
        command = controller.step(t)
    assert np.max(np.abs(command.hand_q - good.hand_q)) > 0.05
    np.testing.assert_allclose(command.tcp_target, START_TCP, atol=1e-9)  # first frame back re-anchored here
    for k in range(20):
        t += TICK_NS
        source.push(operator_frame(human_keypoints[320 + k], wrist_pose([0.1, -0.1 - 0.005 * k, 0.5]), t))
        command = controller.step(t)
    # camera -y (operator's hand up) is the robot's +z with the operator-facing calibration
    assert command.tcp_target[2] > START_TCP[2] + 0.05


def test_controller_never_commands_outside_the_limits(human_keypoints):
    rng = np.random.default_rng(7)
    source = QueueOperatorSource()
    config = TeleopConfig()
    controller = TeleopController(source, lambda: START_TCP, config)
    lo, hi = config.wrist_to_arm.workspace_min, config.wrist_to_arm.workspace_max
    t = 0
    for k in range(400):
        t += TICK_NS
        if rng.random() < 0.8:  # wild wrist motion (metres, radians) and every kind of frame
            wrist = wrist_pose(rng.uniform(-3, 3, 3), rng.uniform(-3, 3, 3))
            keypoints = human_keypoints[rng.integers(len(human_keypoints))] * rng.uniform(0.5, 1.5)
            frame = operator_frame(keypoints, wrist, t, tracked=bool(rng.random() < 0.9),
                                   handedness=str(rng.choice(["right", "right", "left"])))
            source.push(frame)
        command = controller.step(t)
        if command.tcp_target is None:
            continue
        assert within_limits(command.hand_q)
        assert within_box(command.tcp_target[:3], lo, hi) and np.all(np.isfinite(command.tcp_target))
    assert controller.stats.commands > 300
