"""RealSense driver on recordings made with pyrealsense2's software_device and recorder, played back through
`enable_device_from_file` exactly as a file from a real camera would be."""

from __future__ import annotations

import os

import numpy as np
import pytest

try:
    import pyrealsense2  # noqa: F401
except ImportError as exc:  # pragma: no cover - depends on the machine
    pytest.skip(
        f"pyrealsense2 cannot be imported ({exc}); pip install 'adaptac[realsense]' and apt-get install libusb-1.0-0",
        allow_module_level=True,
    )

from fakes.realsense_recording import (  # noqa: E402
    SyntheticScene,
    frame_number_from_wall_depth,
    record_synthetic_rgbd,
    synthetic_frame,
)

from adaptac_collect.devices.base import DeviceDisconnected, DeviceError, DeviceTimeout  # noqa: E402
from adaptac_collect.devices.real_config import RealSenseConfig  # noqa: E402
from adaptac_collect.devices.realsense import RealSenseCamera, open_realsense_cameras  # noqa: E402

FPS = 30
ALIGN_EDGE_MARGIN_PX = 2  # pixels next to the plate's outline: align's rounding and the plate's depth shadow
SKIPPED = (12, 13)
NUMBERS = [n for n in range(30) if n not in SKIPPED]


@pytest.fixture(scope="module")
def recording(tmp_path_factory):
    path = tmp_path_factory.mktemp("rs") / "synthetic.db3"
    record_synthetic_rgbd(path, NUMBERS, fps=FPS)
    assert path.exists() and path.stat().st_size > 0
    return path


def _config(path, **kw):
    return RealSenseConfig(name="front", width=64, height=48, fps=FPS, playback_file=str(path), **kw)


def _drain(camera):
    frames = []
    with pytest.raises(DeviceDisconnected, match="end of the recording"):
        while True:
            frames.append(camera.read(timeout_s=3.0))
    return frames


def test_playback_frames_intrinsics_and_timestamps(recording):
    camera = RealSenseCamera(_config(recording, frame_timeout_s=0.5))
    with camera:
        intr = camera.intrinsics
        frames = _drain(camera)
        stats = camera.stats()
    assert (intr.width, intr.height, intr.fx, intr.fy, intr.cx, intr.cy) == (64, 48, 50.0, 50.0, 32.0, 24.0)
    assert intr.depth_scale_m == pytest.approx(0.001, rel=1e-4) and intr.distortion_model == "plumb_bob"
    assert len(frames) >= len(NUMBERS) - 3  # playback may lose a frame at start-up, never in the middle
    numbers = [f.frame_index for f in frames]
    assert numbers == sorted(set(numbers)) and numbers[-1] == NUMBERS[-1]
    scene = SyntheticScene()
    reliable = scene.away_from_plate_edges(ALIGN_EDGE_MARGIN_PX)
    for frame in frames:
        spec = synthetic_frame(frame.frame_index, FPS)
        assert frame.color.shape == (48, 64, 3) and frame.color.dtype == np.uint8
        np.testing.assert_array_equal(frame.color, scene.color_image(spec))  # the colour image as the camera saw it
        assert frame.depth.shape == (48, 64) and frame.depth.dtype == np.uint16
        # Depth aligned to colour: at every colour pixel clear of the plate's outline, the depth of what that
        # colour pixel shows (plate or wall). The depth imager's own image differs there (other lens, principal
        # point and position), so this holds only if librealsense's align ran with the recorded calibration.
        # The depth frame is the colour frame's own, or (when librealsense lost that one under load) its neighbour:
        # the driver keeps the pairing closest in time. Its number is in the wall's depth.
        wall = reliable & ~scene.plate_in_color()
        depth_spec = synthetic_frame(frame_number_from_wall_depth(frame.depth[wall][0]), FPS)
        assert abs(depth_spec.number - frame.frame_index) <= 1
        expected = scene.depth_seen_from_color(depth_spec)
        np.testing.assert_array_equal(frame.depth[reliable], expected[reliable])
        unaligned = scene.depth_image(depth_spec)
        assert np.count_nonzero(unaligned[reliable] != expected[reliable]) > 50  # unaligned != aligned
    assert stats["dropped"] == len(SKIPPED)  # the gap in frame numbers
    assert stats["timestamp_domain"] == "hardware_clock"
    device_times = np.array([f.device_time_ns for f in frames], dtype=np.int64)
    host_times = np.array([f.host_time_ns for f in frames], dtype=np.int64)
    assert np.all(np.diff(device_times) > 0)
    assert np.all(device_times <= host_times)  # the mapped device stamp never runs ahead of arrival
    # the camera's own clock, not arrival jitter: the recorded stamps plus an offset that only ever drops (the
    # mapper keeps the least-delayed arrival)
    camera_ns = np.array([round(synthetic_frame(n, FPS).timestamp_ms * 1e6) for n in numbers], dtype=np.int64)
    assert np.all(np.diff(device_times - camera_ns) <= 0)
    assert camera.extrinsics_base_from_camera.shape == (4, 4)


def test_stall_reconnects_then_gives_up_after_the_budget(recording, tmp_path):
    copy = tmp_path / "copy.db3"
    copy.write_bytes(recording.read_bytes())
    camera = RealSenseCamera(_config(copy, frame_timeout_s=0.3, reconnect_attempts=2, reconnect_interval_s=0.05))
    with camera:
        # Far enough into the file that the reopened stream (which restarts near frame 0, maybe losing a frame or
        # two at start-up) is recognisable by its frame numbers going back.
        first = [camera.read(timeout_s=3.0) for _ in range(10)]
        camera.playback.pause()  # the stream stalls like an unplugged camera
        resumed, previous = None, first[-1].frame_index
        for _ in range(200):
            frame = camera.read(timeout_s=3.0)
            if frame.frame_index < previous:
                resumed = frame  # the reopened stream starts again
                break
            previous = frame.frame_index
        assert resumed is not None and camera.stats()["reconnects"] == 1
        camera.playback.pause()
        os.remove(copy)  # now reopening fails every time
        with pytest.raises(DeviceDisconnected, match="2 reconnect attempts failed"):
            for _ in range(200):
                camera.read(timeout_s=3.0)
    assert camera.stats()["reconnects"] == 1


def _drain_queue(camera, limit):
    """Read what is already queued; returns how many frames came before a read timed out."""
    for count in range(limit + 1):
        try:
            camera.read(timeout_s=0.05)
        except DeviceTimeout:
            return count
    pytest.fail(f"more than {limit} frames arrived from a paused stream")


def test_reads_during_a_reconnect_wait_and_end_only_when_the_budget_is_spent(recording, monkeypatch):
    """The reconnect is held open at the gate while reads land, so the interleaving is the same on any machine."""
    from fakes.realsense_gate import GatedRealSense

    from adaptac_collect.devices import realsense

    gate = GatedRealSense(realsense.import_pyrealsense2())
    monkeypatch.setattr(realsense, "import_pyrealsense2", lambda: gate)
    queue_size = 4
    camera = RealSenseCamera(
        _config(recording, frame_timeout_s=0.5, reconnect_attempts=2, reconnect_interval_s=0.01, queue_size=queue_size)
    )
    with camera:
        camera.read(timeout_s=3.0)
        camera.playback.pause()  # stall -> the capture thread reconnects; attempt 1 stops at the gate
        assert gate.wait_until_held(1)
        assert camera.state == realsense.RECONNECTING
        _drain_queue(camera, queue_size)  # frames from before the stall are still delivered
        with pytest.raises(DeviceTimeout, match="reconnecting: attempt 1 of 2"):
            camera.read(timeout_s=0.05)  # waits and times out: neither "read before start" nor disconnected
        assert camera.stats()["reconnects"] == 0
        gate.release(succeed=True)  # the camera is back
        frame = camera.read(timeout_s=5.0)
        assert frame.color.shape == (48, 64, 3) and camera.stats()["reconnects"] == 1
        assert camera.state == realsense.STREAMING

        camera.playback.pause()  # a second stall; this time the camera never comes back
        assert gate.wait_until_held(2)
        _drain_queue(camera, queue_size)
        with pytest.raises(DeviceTimeout, match="reconnecting: attempt 1 of 2"):
            camera.read(timeout_s=0.05)
        gate.release(succeed=False)
        assert gate.wait_until_held(3)  # the second and last attempt of the budget
        with pytest.raises(DeviceTimeout, match="reconnecting: attempt 2 of 2"):
            camera.read(timeout_s=0.05)  # one attempt is left: still only a timeout
        gate.release(succeed=False)
        with pytest.raises(DeviceDisconnected, match="2 reconnect attempts failed"):
            camera.read(timeout_s=5.0)
        assert camera.state == realsense.ENDED
        with pytest.raises(DeviceDisconnected):
            camera.read(timeout_s=0.01)  # the end is final
    assert gate.held == 3 and camera.stats()["reconnects"] == 1


def test_missing_serial_and_file_give_clear_errors(tmp_path):
    with pytest.raises(DeviceError, match="serial 0000000000.*connected RealSense serials"):
        RealSenseCamera(RealSenseConfig(serial="0000000000")).start()
    with pytest.raises(DeviceError, match="does not exist"):
        RealSenseCamera(_config(tmp_path / "nope.db3")).start()
    with pytest.raises(DeviceError, match="before start"):
        RealSenseCamera(_config(tmp_path / "nope.db3")).read(0.01)


def test_open_several_cameras(recording):
    configs = [
        RealSenseConfig(name=name, width=64, height=48, fps=FPS, serial=serial, playback_file=str(recording))
        for name, serial in (("left", "a"), ("right", "b"))
    ]
    cameras = open_realsense_cameras(configs)
    try:
        for camera in cameras:
            frame = camera.read(timeout_s=3.0)
            assert frame.color.shape == (48, 64, 3)
    finally:
        for camera in cameras:
            camera.close()
    with pytest.raises(DeviceError, match="needs its `serial`"):
        open_realsense_cameras([RealSenseConfig(name="a"), RealSenseConfig(name="b")])


def test_read_times_out_while_paused(recording):
    camera = RealSenseCamera(_config(recording, frame_timeout_s=5.0))
    with camera:
        camera.read(timeout_s=3.0)
        camera.playback.pause()
        for _ in range(40):  # drain what was already queued
            try:
                camera.read(timeout_s=0.2)
            except DeviceTimeout:
                break
        else:
            pytest.fail("frames kept coming while paused")
