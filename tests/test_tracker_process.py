"""MediaPipe in its own process (`MediaPipeProcessTracker`): the in-process tracker's frames, its start-up errors,
a dead or hung process as a clear error, a clean end; and the operator source's pipelined hand-over."""

from __future__ import annotations

import dataclasses
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from adaptac_collect.devices.base import DeviceDisconnected, OperatorHandFrame
from adaptac_collect.session.operator_source import TrackedOperatorSource
from adaptac_collect.session.teleop_config import OperatorSourceConfig
from retarget.config import MediaPipeConfig, TrackerConfig, TrackerProcessConfig
from retarget.trackers import (
    HandTracker,
    MediaPipeHandTracker,
    MediaPipeProcessTracker,
    PrefetchedVideo,
    TrackerProcessError,
    VideoFrame,
    VideoSource,
    make_tracker,
)
from retarget.trackers.base import DeferredHandFrame, nan_frame
from retarget.trackers.frame_ring import MEMFD_NAME, memfd_supported

SHARED = Path(__file__).resolve().parents[1].parent / "shared"
MODEL = SHARED / "models" / "hand_landmarker.task"
VIDEO = SHARED / "data" / "human_hand" / "human_hand_video.mp4"
NUM_FRAMES = 24

needs_memfd = pytest.mark.skipif(not memfd_supported(),
                                 reason="the tracker process shares frames through os.memfd_create (Linux only)")


def need_shared(*paths: Path) -> None:
    for path in paths:
        if not path.is_file():
            pytest.skip(f"shared file {path} is absent (needs ../shared next to the repo)")


def config(model=MODEL, **process) -> TrackerConfig:
    return TrackerConfig(mediapipe=MediaPipeConfig(model_path=str(model), process=TrackerProcessConfig(**process)))


@pytest.fixture(scope="module")
def frames() -> list[VideoFrame]:
    """The first frames of the shared 1280x720 video, then a blank frame (no hand) and a half-size frame (the shared
    slots change size with frames still in flight), then more video frames."""
    need_shared(MODEL, VIDEO)
    with VideoSource(VIDEO) as video:
        decoded = [f for _, f in zip(range(NUM_FRAMES), video, strict=False)]
    period = decoded[1].timestamp_ns - decoded[0].timestamp_ns
    blank = VideoFrame(-1, 0, np.zeros_like(decoded[0].rgb))
    small = VideoFrame(-2, 0, np.ascontiguousarray(decoded[12].rgb[::2, ::2]))
    sequence = [*decoded[:12], blank, small, *decoded[12:]]
    return [VideoFrame(f.index, i * period, f.rgb) for i, f in enumerate(sequence)]


def same_frame(a: OperatorHandFrame, b: OperatorHandFrame) -> bool:
    arrays = ("keypoints_3d", "keypoints_2d", "wrist_pose_camera")
    return (all(np.array_equal(getattr(a, n), getattr(b, n), equal_nan=True) for n in arrays)
            and (a.handedness, a.score, a.tracked, a.device_time_ns, a.wrist_source)
            == (b.handedness, b.score, b.tracked, b.device_time_ns, b.wrist_source))


def worker_fds() -> list[str]:
    """This process's descriptors of the shared frame memory."""
    out = []
    for fd in os.listdir("/proc/self/fd"):
        try:
            target = os.readlink(f"/proc/self/fd/{fd}")
        except OSError:
            continue
        if MEMFD_NAME in target:
            out.append(target)
    return out


# ---------------------------------------------------------------- same frames as in this process


@needs_memfd
def test_the_tracker_process_gives_the_in_process_frames(frames):
    with MediaPipeHandTracker(config()) as local:
        expected = [local.track(f.rgb, f.timestamp_ns) for f in frames]
    assert sum(h.tracked for h in expected) >= len(frames) - 2 and not expected[12].tracked  # the blank frame
    with MediaPipeProcessTracker(config(frames_in_flight=3)) as remote:
        one_by_one = [remote.track(f.rgb, f.timestamp_ns) for f in frames]
    assert all(same_frame(a, b) for a, b in zip(expected, one_by_one, strict=True))
    with MediaPipeProcessTracker(config(frames_in_flight=3)) as remote:
        pipelined = []
        for i, f in enumerate(frames):
            remote.submit(f.rgb, f.timestamp_ns)
            if i >= remote.frames_in_flight - 1:
                pipelined.append(remote.collect().result())
        with pytest.raises(RuntimeError, match="collect one first"):
            for f in frames[:remote.frames_in_flight]:
                remote.submit(f.rgb, f.timestamp_ns)
        with pytest.raises(RuntimeError, match="collect them first"):
            remote.detect(frames[0].rgb, frames[-1].timestamp_ns)
    assert len(pipelined) == len(frames) - remote.frames_in_flight + 1
    assert all(same_frame(a, b) for a, b in zip(expected, pipelined, strict=False))


@needs_memfd
def test_make_tracker_runs_mediapipe_in_its_own_process_unless_told_not_to():
    need_shared(MODEL)
    with make_tracker(config()) as tracker:
        assert isinstance(tracker, MediaPipeProcessTracker) and tracker.process.poll() is None
    with make_tracker(config(enabled=False)) as tracker:
        assert isinstance(tracker, MediaPipeHandTracker)
    with pytest.raises(ValueError, match="frames_in_flight must be at least 1"):
        TrackerProcessConfig(frames_in_flight=0)
    with pytest.raises(ValueError, match="frame_timeout_s must be > 0"):
        TrackerProcessConfig(frame_timeout_s=0)


# ---------------------------------------------------------------- start-up errors as in this process


@needs_memfd
def test_start_up_errors_are_the_in_process_errors(tmp_path):
    def error(cls, cfg):
        with pytest.raises(Exception) as info:
            cls(cfg)
        return type(info.value), str(info.value)

    missing = config(tmp_path / "missing.task")
    assert error(MediaPipeProcessTracker, missing) == error(MediaPipeHandTracker, missing)
    assert error(MediaPipeProcessTracker, missing)[0] is FileNotFoundError
    bad = tmp_path / "hand_landmarker.task"
    bad.write_bytes(b"not a model")
    kind, message = error(MediaPipeProcessTracker, config(bad))
    assert (kind, message) == error(MediaPipeHandTracker, config(bad))
    assert kind is RuntimeError and "could not load the hand landmarker model" in message
    need_shared(MODEL)
    no_such_cpu = dataclasses.replace(config(), mediapipe=dataclasses.replace(config().mediapipe, graph_cpu=4096))
    kind, message = error(MediaPipeProcessTracker, no_such_cpu)
    assert (kind, message) == error(MediaPipeHandTracker, no_such_cpu) and kind is ValueError
    assert worker_fds() == []  # the failed starts left no shared memory behind


# ---------------------------------------------------------------- a dead or hung process, a clean end


@needs_memfd
def test_a_killed_tracker_process_is_a_clear_error_not_a_hang(frames):
    tracker = MediaPipeProcessTracker(config(frame_timeout_s=30.0))
    try:
        assert tracker.track(frames[0].rgb, frames[0].timestamp_ns).tracked
        tracker.submit(frames[1].rgb, frames[1].timestamp_ns)
        os.kill(tracker.pid, signal.SIGKILL)
        start = time.monotonic()
        with pytest.raises(TrackerProcessError, match=rf"pid {tracker.pid}\) was killed by SIGKILL") as info:
            tracker.collect()
        assert time.monotonic() - start < 10.0  # noticed at once: its end of the connection closed, no timeout
        with pytest.raises(TrackerProcessError) as again:  # every later call: the same error
            tracker.track(frames[2].rgb, frames[2].timestamp_ns)
        assert str(again.value) == str(info.value) and "enabled: false" in str(info.value)
    finally:
        tracker.close()
    assert worker_fds() == []


@needs_memfd
def test_a_hung_tracker_process_times_out_and_is_stopped(frames):
    tracker = MediaPipeProcessTracker(config(frame_timeout_s=0.5))
    try:
        tracker.track(frames[0].rgb, frames[0].timestamp_ns)
        os.kill(tracker.pid, signal.SIGSTOP)
        with pytest.raises(TrackerProcessError, match=r"gave no answer within 0.5 s \(mediapipe.process."
                                                      r"frame_timeout_s\) and was stopped"):
            tracker.track(frames[1].rgb, frames[1].timestamp_ns)
        assert tracker.process.poll() is not None  # not left stopped behind us
    finally:
        tracker.close()


@needs_memfd
def test_close_ends_the_process_and_frees_the_shared_memory(frames):
    assert worker_fds() == []
    tracker = MediaPipeProcessTracker(config())
    process = tracker.process
    assert len(worker_fds()) == 1
    os.kill(tracker.pid, signal.SIGINT)  # Ctrl-C reaches the process group: the parent decides when it ends
    assert tracker.track(frames[0].rgb, frames[0].timestamp_ns).tracked
    tracker.close()
    assert process.returncode == 0 and tracker.process is None
    assert worker_fds() == []
    tracker.close()  # twice is fine
    with pytest.raises(RuntimeError, match="closed"):
        tracker.track(frames[0].rgb, frames[0].timestamp_ns)


def exited(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return True
    return state in ("Z", "X")  # a zombie has exited (its new parent reaps it)


@needs_memfd
def test_the_tracker_process_ends_when_its_parent_is_killed():
    need_shared(MODEL)
    program = (f"import sys, time; sys.path.insert(0, {str(Path(__file__).resolve().parents[1])!r})\n"
               "from retarget.trackers import MediaPipeProcessTracker\n"
               "from retarget.config import MediaPipeConfig, TrackerConfig\n"
               f"config = TrackerConfig(mediapipe=MediaPipeConfig(model_path={str(MODEL)!r}))\n"
               "tracker = MediaPipeProcessTracker(config)\n"
               "print(tracker.pid, flush=True)\n"
               "time.sleep(120)\n")
    parent = subprocess.Popen([sys.executable, "-c", program], stdout=subprocess.PIPE, text=True)
    try:
        pid = int(parent.stdout.readline())
        assert not exited(pid)
    finally:
        parent.kill()
        parent.wait()
    deadline = time.monotonic() + 10.0
    while not exited(pid) and time.monotonic() < deadline:
        time.sleep(0.05)
    assert exited(pid), f"the tracker process {pid} outlived its killed parent"


# ---------------------------------------------------------------- the operator source


class ListVideo:
    """Frames from a list, as a `VideoSource` gives them; `log` records each read."""

    is_camera, provides_depth, fps, source, frame_count = False, False, 30.0, "list", None

    def __init__(self, frames, log=None):
        self._frames, self._log = list(frames), log if log is not None else []
        self.height, self.width = self._frames[0].rgb.shape[:2]

    def read(self):
        self._log.append("read")
        return self._frames.pop(0) if self._frames else None

    def close(self):
        self._frames = []


class WaitingListVideo(ListVideo):
    """A video whose next frame is always already decoded (`PrefetchedVideo.frame_waiting`)."""

    def frame_waiting(self):
        return True


class RecordingTracker(HandTracker):
    """Tracks nothing; each frame's result names it (its stamp), and the calls are logged."""

    side = "right"
    clock_ns = staticmethod(time.time_ns)

    def __init__(self, frames_in_flight, calls):
        self.frames_in_flight, self.calls, self._waiting = frames_in_flight, calls, []

    def submit(self, image_rgb, timestamp_ns, depth=None, intrinsics=None):
        assert len(self._waiting) < self.frames_in_flight
        self.calls.append("submit")
        self._waiting.append(timestamp_ns)

    def collect(self):
        self.calls.append("collect")
        return DeferredHandFrame.done(nan_frame(self._waiting.pop(0)))

    def track(self, image_rgb, timestamp_ns, depth=None, intrinsics=None):
        raise AssertionError("the source hands frames over with submit / collect")


def list_frames(count):
    rgb = np.zeros((8, 8, 3), np.uint8)
    return [VideoFrame(i, i * 1_000_000, rgb) for i in range(count)]


def drain(source):
    out = []
    while True:
        try:
            out.append(source.read(2.0))
        except DeviceDisconnected as exc:
            return out, str(exc)


@pytest.mark.parametrize("in_flight", [1, 3])
def test_the_source_hands_waiting_frames_over_ahead_and_delivers_all_in_order(in_flight):
    count, calls = 7, []
    tracker = RecordingTracker(in_flight, calls)
    source = TrackedOperatorSource(WaitingListVideo(list_frames(count), calls), tracker,
                                   OperatorSourceConfig(pace_files=False, buffer_frames=64, prefetch_frames=0))
    source.start()
    hands, reason = drain(source)
    source.close()
    assert "ended after 7 frames" in reason
    stamps = [h.device_time_ns for h in hands]
    assert len(stamps) == count and stamps == sorted(stamps)  # the last in-flight frames too, in order
    # with the next frame always there, the tracker is kept `in_flight` frames ahead, never more
    ahead = np.cumsum([{"submit": 1, "collect": -1}.get(c, 0) for c in calls])
    assert ahead.max() == in_flight and ahead[-1] == 0
    assert source.frames_read == count


def test_a_result_never_waits_for_the_next_frame_to_come():
    count, calls = 5, []
    source = TrackedOperatorSource(ListVideo(list_frames(count), calls), RecordingTracker(3, calls),
                                   OperatorSourceConfig(pace_files=False, buffer_frames=64, prefetch_frames=0))
    source.start()
    hands, _ = drain(source)
    source.close()
    assert len(hands) == count
    # no frame is known to be waiting: each frame's result is delivered before the next read may block
    assert calls == ["read", "submit", "collect"] * count + ["read"]


def test_a_paced_file_delivers_each_result_before_waiting_for_the_next_frames_time():
    count, calls = 5, []
    rgb = np.zeros((8, 8, 3), np.uint8)
    frames = [VideoFrame(i, round(i * 1e9 / ListVideo.fps), rgb) for i in range(count)]  # at the video's fps
    source = TrackedOperatorSource(WaitingListVideo(frames, calls), RecordingTracker(3, calls),
                                   OperatorSourceConfig(pace_files=True, buffer_frames=64, prefetch_frames=0))
    source.start()
    hands, _ = drain(source)
    source.close()
    assert len(hands) + source.late_frames == count
    ahead = np.cumsum([{"submit": 1, "collect": -1}.get(c, 0) for c in calls])
    assert ahead.max() == 1  # the next frame was there, but its time had not come: nothing was kept waiting


def test_prefetched_video_says_when_a_frame_is_waiting():
    need_shared(VIDEO)
    with PrefetchedVideo(VideoSource(VIDEO), frames=2) as video:
        deadline = time.monotonic() + 10.0
        while not video.frame_waiting() and time.monotonic() < deadline:
            time.sleep(0.01)
        assert video.frame_waiting() and video.read().index == 0


def test_the_default_hand_over_tracks_at_collect():
    class Counting(HandTracker):
        side, clock_ns, tracked = "right", staticmethod(time.time_ns), 0

        def track(self, image_rgb, timestamp_ns, depth=None, intrinsics=None):
            self.tracked += 1
            return nan_frame(timestamp_ns)

    tracker = Counting()
    tracker.submit(np.zeros((4, 4, 3), np.uint8), 5)
    assert tracker.tracked == 0
    with pytest.raises(RuntimeError, match="collect one first"):
        tracker.submit(np.zeros((4, 4, 3), np.uint8), 6)
    assert tracker.collect().result().device_time_ns == 5 and tracker.tracked == 1
    with pytest.raises(RuntimeError, match="no frame was submitted"):
        tracker.collect()


@needs_memfd
def test_the_source_disconnects_naming_the_process_when_it_dies(frames):
    tracker = MediaPipeProcessTracker(config())
    video = ListVideo(frames * 40)  # long enough to be still running when the process is killed
    source = TrackedOperatorSource(video, tracker, OperatorSourceConfig(pace_files=False, buffer_frames=4096))
    source.start()
    try:
        first = source.read(30.0)
        assert first.tracked
        os.kill(tracker.pid, signal.SIGKILL)
        _, reason = drain(source)
    finally:
        source.close()
    assert "the operator tracker failed" in reason and "killed by SIGKILL" in reason
    assert isinstance(source.error, TrackerProcessError)
    assert worker_fds() == []
