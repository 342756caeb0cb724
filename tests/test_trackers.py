"""Hand trackers (MediaPipe on the shared video, HaMeR's install error), MANO frame, video source."""

from __future__ import annotations

import importlib.util
import os
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from adaptac_collect.devices.base import CameraIntrinsics
from retarget.config import (
    HAND_LANDMARKER_ENV_VAR,
    HAND_LANDMARKER_URL,
    MediaPipeConfig,
    TrackerConfig,
)
from retarget.keypoints_io import load_keypoints
from retarget.mano_frame import OPERATOR2MANO, mano_rotation, to_mano_frame
from retarget.trackers import (
    HamerHandTracker,
    MediaPipeHandTracker,
    MediaPipeProcessTracker,
    VideoSource,
    make_tracker,
    resolve_hand_landmarker_model,
)
from retarget.trackers.frame_ring import memfd_supported

SHARED = Path(__file__).resolve().parents[1].parent / "shared"
MODEL = SHARED / "models" / "hand_landmarker.task"
VIDEO = SHARED / "data" / "human_hand" / "human_hand_video.mp4"
KEYPOINTS_PKL = SHARED / "data" / "human_hand" / "human_joint_right.pkl"
FRAME_STEP = 4
NUM_DECODED = 120


def need_shared(*paths: Path) -> None:
    for path in paths:
        if not path.is_file():
            pytest.skip(f"shared file {path} is absent (needs ../shared next to the repo)")


def tracker_config(side: str = "right", **kwargs) -> TrackerConfig:
    return TrackerConfig(side=side, mediapipe=MediaPipeConfig(model_path=str(MODEL)), **kwargs)


@pytest.fixture(scope="module")
def frames():
    """Every 4th of the first 120 frames of the shared 1280x720 video: (index, timestamp_ns, rgb)."""
    need_shared(MODEL, VIDEO)
    out = []
    with VideoSource(VIDEO) as video:
        for frame in video:
            if frame.index >= NUM_DECODED:
                break
            if frame.index % FRAME_STEP == 0:
                out.append(frame)
    return out


@pytest.fixture(scope="module")
def tracked(frames):
    with MediaPipeHandTracker(tracker_config()) as tracker:
        return [tracker.track(f.rgb, f.timestamp_ns) for f in frames]


# ---------------------------------------------------------------- MediaPipe on real video


def test_mediapipe_tracks_the_hand_on_nearly_every_frame(frames, tracked):
    assert len(tracked) == NUM_DECODED // FRAME_STEP
    assert sum(f.tracked for f in tracked) >= len(tracked) - 1
    for frame, out in zip(frames, tracked, strict=True):
        if not out.tracked:
            continue
        assert out.handedness == "right" and 0.5 < out.score <= 1.0
        assert out.device_time_ns == frame.timestamp_ns and out.host_time_ns > 0
        assert out.keypoints_3d.shape == (21, 3) and out.keypoints_2d.shape == (21, 2)
        np.testing.assert_allclose(out.keypoints_3d[0], 0.0, atol=1e-12)
        assert out.keypoints_3d[9, 2] > 0.05  # middle MCP ahead of the wrist along MANO z
        h, w = frame.rgb.shape[:2]
        assert np.all((out.keypoints_2d >= 0) & (out.keypoints_2d <= [w, h]))
        pose = out.wrist_pose_camera
        np.testing.assert_allclose(pose[:3, :3] @ pose[:3, :3].T, np.eye(3), atol=1e-9)
        assert np.linalg.det(pose[:3, :3]) == pytest.approx(1.0)
        assert 0.2 < pose[2, 3] < 1.5  # an arm's length from a webcam
        # the pose reprojects the wrist onto its pixel (default pinhole)
        fx = 0.5 * w / np.tan(np.radians(tracker_config().wrist_pose.default_horizontal_fov_deg) / 2)
        u = fx * pose[0, 3] / pose[2, 3] + w / 2
        v = fx * pose[1, 3] / pose[2, 3] + h / 2
        assert np.hypot(u - out.keypoints_2d[0, 0], v - out.keypoints_2d[0, 1]) < 15.0


def test_mano_keypoints_match_the_reference_sequence(frames, tracked):
    """The shared keypoint sequence was made from this video: our tracker + MANO frame reproduce it."""
    need_shared(KEYPOINTS_PKL)
    reference = load_keypoints(KEYPOINTS_PKL)
    errors = [
        np.abs(out.keypoints_3d - reference[frame.index]).max()
        for frame, out in zip(frames, tracked, strict=True)
        if out.tracked
    ]
    # Measured 0.7 mm median tracking every frame, 3 mm on every 4th frame (MediaPipe's tracking state differs);
    # a wrong axis convention would be off by centimetres.
    assert np.median(errors) < 0.006
    assert np.percentile(errors, 90) < 0.015


def test_depth_gives_the_wrist_position(frames):
    frame = frames[0]
    h, w = frame.rgb.shape[:2]
    intrinsics = CameraIntrinsics(w, h, 900.0, 900.0, w / 2, h / 2)
    depth = np.full((h, w), 600, dtype=np.uint16)  # 0.6 m everywhere
    with MediaPipeHandTracker(tracker_config()) as tracker:
        out = tracker.track(frame.rgb, frame.timestamp_ns, depth=depth, intrinsics=intrinsics)
        holes = np.zeros_like(depth)
        no_depth = tracker.track(frame.rgb, frame.timestamp_ns + 33_000_000, depth=holes, intrinsics=intrinsics)
    assert out.tracked
    u, v = out.keypoints_2d[0]
    np.testing.assert_allclose(out.wrist_pose_camera[:3, 3], [(u - w / 2) / 900 * 0.6, (v - h / 2) / 900 * 0.6, 0.6])
    assert no_depth.tracked and no_depth.wrist_pose_camera[2, 3] != pytest.approx(0.6)  # fell back to PnP


def test_deferred_tracking_leaves_only_the_geometry_for_later_and_gives_the_same_frames(frames, tracked):
    """A pipelined source runs the detector on its thread and the hand frame's geometry on the reader's: the frames
    are the ones `track` gives, the detector ran before `result()` (its host stamp is taken then), and the geometry
    runs once, in `result()`."""
    from retarget.trackers import base

    calls = []
    real = base.tracked_frame

    def counting(*args, **kwargs):
        calls.append(1)
        return real(*args, **kwargs)

    with MediaPipeHandTracker(tracker_config()) as tracker:
        import retarget.trackers.mediapipe_tracker as mt

        mt.tracked_frame, saved = counting, mt.tracked_frame
        try:
            deferred = [tracker.track_deferred(f.rgb, f.timestamp_ns) for f in frames]
            assert calls == []  # nothing of the geometry ran on the "tracking thread"
            out = [d.result() for d in deferred]
            out_again = [d.result() for d in deferred]
        finally:
            mt.tracked_frame = saved
    assert len(calls) == sum(d.tracked for d in deferred)  # once per tracked frame, never again
    assert all(a is b for a, b in zip(out, out_again))
    for mine, reference in zip(out, tracked, strict=True):
        assert mine.tracked == reference.tracked
        if mine.tracked:
            np.testing.assert_allclose(mine.keypoints_3d, reference.keypoints_3d, atol=1e-6)
            np.testing.assert_allclose(mine.wrist_pose_camera, reference.wrist_pose_camera, atol=1e-6)


@pytest.mark.skipif(not hasattr(os, "sched_setaffinity") or len(os.sched_getaffinity(0)) < 2,
                    reason="needs Linux thread affinity and at least 2 CPUs")
def test_mediapipe_threads_run_on_the_configured_cpu_and_the_caller_keeps_its_own():
    need_shared(MODEL)
    allowed = os.sched_getaffinity(0)
    tasks = lambda: set(os.listdir("/proc/self/task"))  # noqa: E731 - every thread of this process, native included
    before = tasks()
    with MediaPipeHandTracker(tracker_config()) as tracker:  # graph_cpu=-1: the last allowed CPU
        new = tasks() - before
        assert new, "MediaPipe started no thread of its own"
        assert {frozenset(os.sched_getaffinity(int(tid))) for tid in new} == {frozenset({max(allowed)})}
        assert os.sched_getaffinity(0) == allowed
    before = tasks()
    with MediaPipeHandTracker(TrackerConfig(mediapipe=MediaPipeConfig(model_path=str(MODEL), graph_cpu=None))):
        assert all(os.sched_getaffinity(int(tid)) == allowed for tid in tasks() - before)
    with pytest.raises(ValueError, match="graph_cpu=4096"):
        MediaPipeHandTracker(TrackerConfig(mediapipe=MediaPipeConfig(model_path=str(MODEL), graph_cpu=4096)))



def test_no_hand_is_untracked(frames):
    with MediaPipeHandTracker(tracker_config()) as tracker:
        out = tracker.track(np.zeros_like(frames[0].rgb), 0)
    assert not out.tracked and out.handedness == "" and out.score == 0.0
    assert np.isnan(out.keypoints_3d).all() and np.isnan(out.wrist_pose_camera).all()


def test_wrong_side_is_untracked_and_marked(frames):
    with MediaPipeHandTracker(tracker_config(side="left")) as tracker:
        out = tracker.track(frames[0].rgb, frames[0].timestamp_ns)
    assert not out.tracked
    assert out.handedness == "right" and out.score > 0.5  # what was seen is kept for the log
    assert np.isnan(out.keypoints_3d).all()


@pytest.mark.parametrize("side", ["right", "left"])
def test_two_hands_pick_the_requested_side(frames, side):
    """The frame next to its mirror image shows a right hand (left half) and a left hand (right half)."""
    rgb = frames[0].rgb
    both = np.ascontiguousarray(np.hstack([rgb, rgb[:, ::-1]]))
    with MediaPipeHandTracker(tracker_config(side=side)) as tracker:
        assert tracker.config.mediapipe.num_hands == 1  # one hand: palm detection only when tracking is lost
        detections = tracker.detect(both, 0)
        # It locked on one hand; if that was the other side, the two-hand fallback found both.
        assert side in [d.handedness for d in detections]
        assert (sorted(d.handedness for d in detections) == ["left", "right"]) == tracker.fallback_active
        out = tracker.track(both, 33_000_000)
        # The requested hand alone again: the fallback hands back to the one-hand landmarker, which tracks it.
        alone = np.ascontiguousarray(np.hstack([rgb, np.zeros_like(rgb)]) if side == "right"
                                     else np.hstack([np.zeros_like(rgb), rgb[:, ::-1]]))
        again = [tracker.track(alone, (2 + k) * 33_000_000) for k in range(3)]
        assert not tracker.fallback_active
    assert all(a.tracked and a.handedness == side for a in again)
    assert out.tracked and out.handedness == side
    wrist_u = out.keypoints_2d[0, 0]
    assert (wrist_u < rgb.shape[1]) if side == "right" else (wrist_u > rgb.shape[1])
    # the left hand in MANO's left convention mirrors the right hand's keypoints (y flipped)
    assert out.keypoints_3d[5, 1] > 0 if side == "right" else out.keypoints_3d[5, 1] < 0


def test_repeated_or_backwards_timestamps_are_accepted(frames):
    with MediaPipeHandTracker(tracker_config()) as tracker:
        a = tracker.track(frames[0].rgb, 5_000_000)
        b = tracker.track(frames[1].rgb, 5_000_000)
        c = tracker.track(frames[2].rgb, 1_000_000)
    assert a.tracked and b.tracked and c.tracked


def test_bad_image_is_a_clear_error(frames):
    with MediaPipeHandTracker(tracker_config()) as tracker:
        with pytest.raises(ValueError, match="uint8"):
            tracker.track(frames[0].rgb.astype(np.float32), 0)
        with pytest.raises(ValueError, match=r"\(H, W, 3\)"):
            tracker.track(frames[0].rgb[..., 0], 0)


def test_make_tracker_defaults_to_mediapipe():
    need_shared(MODEL)
    with make_tracker(tracker_config()) as tracker:  # in a process of its own wherever frames can be shared
        assert isinstance(tracker, MediaPipeProcessTracker if memfd_supported() else MediaPipeHandTracker)


# ---------------------------------------------------------------- model path, HaMeR, video source


def test_model_path_resolution(tmp_path, monkeypatch):
    monkeypatch.delenv(HAND_LANDMARKER_ENV_VAR, raising=False)
    monkeypatch.setenv("HOME", str(tmp_path))
    with pytest.raises(FileNotFoundError) as info:
        resolve_hand_landmarker_model()
    message = str(info.value)
    assert HAND_LANDMARKER_URL in message and HAND_LANDMARKER_ENV_VAR in message
    assert str(tmp_path / ".cache" / "adaptac" / "hand_landmarker.task") in message
    cached = tmp_path / ".cache" / "adaptac" / "hand_landmarker.task"
    cached.parent.mkdir(parents=True)
    cached.write_bytes(b"x")
    assert resolve_hand_landmarker_model() == cached
    other = tmp_path / "model.task"
    other.write_bytes(b"x")
    monkeypatch.setenv(HAND_LANDMARKER_ENV_VAR, str(other))
    assert resolve_hand_landmarker_model() == other
    with pytest.raises(FileNotFoundError, match="configured model_path"):
        resolve_hand_landmarker_model(tmp_path / "missing.task")


def test_corrupt_model_is_a_clear_error(tmp_path):
    bad = tmp_path / "hand_landmarker.task"
    bad.write_bytes(b"not a model")
    with pytest.raises(RuntimeError, match="could not load"):
        MediaPipeHandTracker(TrackerConfig(mediapipe=MediaPipeConfig(model_path=str(bad))))


HAMER_ABSENT = ("HaMeR (optional tracker backend) is not installed: pip install 'adaptac[hamer]' plus "
                "github.com/geopavlakos/hamer with its checkpoints (README, Teleoperation: HaMeR)")


@pytest.mark.skipif(importlib.util.find_spec("hamer") is None, reason=HAMER_ABSENT)
def test_hamer_backend_tracks_the_shared_video(frames):
    with make_tracker(tracker_config(backend="hamer")) as tracker:
        assert isinstance(tracker, HamerHandTracker)
        out = tracker.track(frames[0].rgb, 0)
    assert out.tracked and out.handedness == "right"
    assert out.keypoints_3d.shape == (21, 3) and np.isfinite(out.wrist_pose_camera).all()


@pytest.mark.skipif(importlib.util.find_spec("hamer") is not None, reason="HaMeR is installed here")
def test_hamer_backend_names_its_extra_when_missing():
    with pytest.raises(ImportError, match=r"`hamer` extra"):
        HamerHandTracker(TrackerConfig(backend="hamer"))
    with pytest.raises(ImportError, match="geopavlakos/hamer"):
        make_tracker(TrackerConfig(backend="hamer"))


def test_video_source_reads_the_shared_video():
    need_shared(VIDEO)
    with VideoSource(VIDEO) as video:
        assert (video.width, video.height) == (1280, 720)
        assert video.fps == pytest.approx(30.0) and video.frame_count == 621
        first, second = video.read(), video.read()
    assert first.rgb.shape == (720, 1280, 3) and first.rgb.dtype == np.uint8
    assert (first.index, second.index) == (0, 1)
    assert second.timestamp_ns - first.timestamp_ns == pytest.approx(1e9 / 30, abs=1)


def test_video_source_errors_name_the_file(tmp_path):
    with pytest.raises(FileNotFoundError, match="nope.mp4"):
        VideoSource(tmp_path / "nope.mp4")
    garbage = tmp_path / "garbage.mp4"
    garbage.write_bytes(b"\x00" * 1000)
    with pytest.raises(ValueError, match="garbage.mp4"):
        VideoSource(garbage)


# ---------------------------------------------------------------- MANO frame


def _random_rotation(rng: np.random.Generator) -> np.ndarray:
    q, r = np.linalg.qr(rng.normal(size=(3, 3)))
    q = q * np.sign(np.diag(r))
    return q if np.linalg.det(q) > 0 else -q


def _palm_like(rng: np.random.Generator) -> np.ndarray:
    kp = rng.normal(scale=0.02, size=(21, 3))
    kp[0] = [0.0, 0.0, 0.0]
    kp[5] = [0.03, -0.09, 0.01]  # index MCP
    kp[9] = [0.0, -0.095, 0.0]  # middle MCP
    return kp


@settings(max_examples=50, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), side=st.sampled_from(["right", "left"]))
def test_mano_frame_is_invariant_to_rigid_motion(seed, side):
    rng = np.random.default_rng(seed)
    kp = _palm_like(rng)
    rotation, shift = _random_rotation(rng), rng.normal(size=3)
    mano_a, rot_a = to_mano_frame(kp, side)
    mano_b, rot_b = to_mano_frame(kp @ rotation.T + shift, side)
    np.testing.assert_allclose(mano_a, mano_b, atol=1e-9)
    np.testing.assert_allclose(rot_b, rotation @ rot_a, atol=1e-9)
    np.testing.assert_allclose(rot_a.T @ rot_a, np.eye(3), atol=1e-12)
    assert np.linalg.det(rot_a) == pytest.approx(1.0)
    np.testing.assert_allclose(mano_a[0], 0.0, atol=1e-12)
    assert mano_a[9, 2] > 0 and abs(mano_a[9, 0]) < 1e-9 and abs(mano_a[9, 1]) < 1e-9  # middle MCP on +z
    assert mano_a[5, 1] > 0 if side == "right" else mano_a[5, 1] < 0  # index side
    np.testing.assert_allclose(mano_rotation(kp, side), rot_a, atol=1e-12)


def test_mano_left_mirrors_right():
    kp = _palm_like(np.random.default_rng(0))
    right, _ = to_mano_frame(kp, "right")
    left, _ = to_mano_frame(kp * [-1.0, 1.0, 1.0], "left")  # a mirrored hand is a left hand
    np.testing.assert_allclose(left, right * [1.0, -1.0, 1.0], atol=1e-9)
    assert set(OPERATOR2MANO) == {"right", "left"}


def test_mano_frame_rejects_bad_input():
    with pytest.raises(ValueError, match="NaN"):
        to_mano_frame(np.full((21, 3), np.nan), "right")
    with pytest.raises(ValueError, match=r"\(21, 3\)"):
        to_mano_frame(np.zeros((20, 3)), "right")
    with pytest.raises(ValueError, match="side"):
        to_mano_frame(np.zeros((21, 3)), "middle")
