"""Teleoperation from an RGB-D operator camera: a RealSense recording written by pyrealsense2's own software_device
(the shared hand video's colour frames with a synthesised depth image: the hand on a plane at a known depth that
changes every frame, and holes at the wrist on some frames) played through `adaptac-collect teleop --source FILE`
on the sim rig."""

from __future__ import annotations

import re

import cv2
import numpy as np
import pytest

try:
    import pyrealsense2  # noqa: F401
except ImportError as exc:  # pragma: no cover - depends on the machine
    pytest.skip(f"pyrealsense2 cannot be imported ({exc}); pip install 'adaptac[realsense]' and apt-get install "
                "libusb-1.0-0", allow_module_level=True)

from fakes.realsense_recording import record_rgbd_frames  # noqa: E402
from test_teleop import MODEL, VIDEO, need_shared, run_cli  # noqa: E402

from adaptac_collect.contract import schema  # noqa: E402
from adaptac_collect.contract.codec import decode_depth  # noqa: E402
from adaptac_collect.contract.reader import Episode  # noqa: E402

WIDTH, HEIGHT, FPS = 640, 360, 15  # 15 fps: a loaded 2-core machine tracks every frame in real time
FRAMES = 45
FOCAL_PX = 500.0
HOLE_FRAMES = range(20, 30)  # no depth around the wrist on these
HOLE_RADIUS_PX = 30
DEPTH_TOLERANCE_M = 0.0015  # the wrist window's median against the plane (1 mm depth units)


def plane_depth_mm(number: int) -> int:
    return 450 + 4 * number  # the hand recedes 4 mm per frame: each frame's depth is its own


@pytest.fixture(scope="module")
def recording(tmp_path_factory):
    need_shared(VIDEO, MODEL)
    from retarget.config import MediaPipeConfig, TrackerConfig
    from retarget.trackers import MediaPipeHandTracker, VideoSource

    colors = []
    with VideoSource(VIDEO) as video:
        for frame in video:
            colors.append(cv2.resize(frame.rgb, (WIDTH, HEIGHT), interpolation=cv2.INTER_AREA))
            if len(colors) == FRAMES:
                break
    # where the wrist is in each image, to punch the holes there
    with MediaPipeHandTracker(TrackerConfig(mediapipe=MediaPipeConfig(model_path=str(MODEL)))) as tracker:
        wrists = [tracker.track(c, k * 33_333_333).keypoints_2d[0] for k, c in enumerate(colors)]
    frames = []
    v, u = np.mgrid[0:HEIGHT, 0:WIDTH]
    for number, color in enumerate(colors):
        depth = np.full((HEIGHT, WIDTH), plane_depth_mm(number), np.uint16)
        if number in HOLE_FRAMES:
            assert np.isfinite(wrists[number]).all()
            depth[(u - wrists[number][0]) ** 2 + (v - wrists[number][1]) ** 2 <= HOLE_RADIUS_PX ** 2] = 0
        frames.append((number, 1000.0 + number * 1000.0 / FPS, color, depth))
    path = tmp_path_factory.mktemp("rgbd") / "operator.db3"
    principal = (WIDTH / 2, HEIGHT / 2)
    record_rgbd_frames(path, frames, WIDTH, HEIGHT, FPS, (FOCAL_PX, principal), (FOCAL_PX, principal))
    return path


@pytest.mark.slow
def test_teleop_from_a_realsense_recording_takes_the_wrist_depth_from_the_camera(recording, tmp_path):
    episode_path = tmp_path / "rgbd.mcap"
    # a queue that holds the whole recording: a loaded machine tracks late, never loses a frame
    result = run_cli("teleop", "--source", recording, "--output", episode_path, "--model", MODEL, "--keys", "off",
                     "--quiet", "--set", f"operator_camera.queue_size={FRAMES}")
    assert "RGB-D camera" in result.stdout and "ended" in result.stdout  # stopped by the end of the recording
    from_depth, fell_back = map(int, re.search(r"wrist position: (\d+) frames from depth, (\d+) without a valid "
                                               r"depth at the wrist", result.stdout).groups())
    assert "no valid depth at the wrist" in result.stderr, result.stdout  # the fallback says so
    with Episode(episode_path) as episode:
        calibration = episode.calibration["camera/operator"]
        hands = {m.publish_time_ns: m.message for m in episode.messages(schema.TOPIC_OPERATOR_HAND)}
        depths = {m.publish_time_ns: decode_depth(m.message) for m in episode.messages("/camera/operator/depth")}
        end_record = episode.end_record
    assert (float(calibration["fx"]), int(calibration["width"])) == (FOCAL_PX, WIDTH)  # the device's intrinsics
    assert f"depth:{from_depth}" in end_record["teleop_wrist_sources"]
    followed = checked = holes = 0
    planes_m = {plane_depth_mm(n) / 1000.0 for n in range(FRAMES)}
    for stamp, hand in hands.items():
        if not hand.tracked or stamp not in depths:
            continue
        followed += 1
        wrist = np.array(hand.wrist_pose_camera).reshape(4, 4)
        u, v = np.round(np.array(hand.keypoints_2d[:2])).astype(int)
        at_wrist = int(depths[stamp][v, u])
        if at_wrist:  # the recorded depth: the wrist's z is that depth, the plane's of this very frame
            assert abs(wrist[2, 3] - at_wrist / 1000.0) < DEPTH_TOLERANCE_M
            assert min(abs(wrist[2, 3] - p) for p in planes_m) < DEPTH_TOLERANCE_M
            checked += 1
        else:  # a hole at the wrist: the monocular fit, finite, not a zero depth
            assert np.isfinite(wrist).all() and wrist[2, 3] > 0.1
            holes += 1
    assert checked >= 15 and holes >= 5 and fell_back >= holes
    zs = [np.array(h.wrist_pose_camera).reshape(4, 4)[2, 3] for s, h in sorted(hands.items())
          if h.tracked and s in depths and depths[s][int(round(h.keypoints_2d[1])), int(round(h.keypoints_2d[0]))]]
    # The wrist follows the receding plane frame by frame (under load librealsense may pair a colour frame with its
    # neighbour's depth: the same depth twice, never an earlier one).
    assert np.all(np.diff(zs) >= 0) and zs[-1] - zs[0] > 0.5 * (plane_depth_mm(FRAMES - 1) - plane_depth_mm(0)) / 1000
