"""Write a RealSense recording from synthetic frames with pyrealsense2's own software_device and recorder.

The file is what a real camera's recording looks like to `rs.config.enable_device_from_file`: a depth sensor and a
colour sensor with intrinsics, depth units, depth-to-colour extrinsics and hardware-clock timestamps
(pyrealsense2 2.59 writes rosbag2 .db3; older versions wrote .bag).
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

DEPTH_BASE_MM = 500
FIRST_TIMESTAMP_MS = 1000.0
SERIAL = "000123456789"


@dataclass(frozen=True)
class SyntheticFrame:
    number: int
    timestamp_ms: float
    color: tuple[int, int, int]  # flat RGB
    depth_mm: int  # flat depth


def synthetic_frame(number: int, fps: int) -> SyntheticFrame:
    return SyntheticFrame(
        number,
        FIRST_TIMESTAMP_MS + number * 1000.0 / fps,
        ((number * 8) % 256, (255 - number * 8) % 256, 128),
        DEPTH_BASE_MM + 10 * number,
    )


def record_synthetic_rgbd(path: Path, frame_numbers, width=64, height=48, fps=30, fx=50.0, serial=SERIAL):
    """Frames are fed at the camera rate: real-time playback replays the recording's own timeline."""
    import pyrealsense2 as rs

    device = rs.software_device()
    depth_sensor = device.add_sensor("Depth")
    color_sensor = device.add_sensor("Color")
    intrinsics = rs.intrinsics()
    intrinsics.width, intrinsics.height = width, height
    intrinsics.ppx, intrinsics.ppy = width / 2, height / 2
    intrinsics.fx = intrinsics.fy = fx
    intrinsics.model = rs.distortion.brown_conrady
    intrinsics.coeffs = [0.0] * 5

    def stream(kind, uid, bpp, fmt):
        s = rs.video_stream()
        s.type, s.index, s.uid = kind, 0, uid
        s.width, s.height, s.fps, s.bpp, s.fmt = width, height, fps, bpp, fmt
        s.intrinsics = intrinsics
        return s

    depth_profile = depth_sensor.add_video_stream(stream(rs.stream.depth, 0, 2, rs.format.z16))
    color_profile = color_sensor.add_video_stream(stream(rs.stream.color, 1, 3, rs.format.rgb8))
    depth_sensor.add_read_only_option(rs.option.depth_units, 0.001)
    identity = rs.extrinsics()
    identity.rotation = [1, 0, 0, 0, 1, 0, 0, 0, 1]
    identity.translation = [0, 0, 0]
    depth_profile.register_extrinsics_to(color_profile, identity)
    device.register_info(rs.camera_info.serial_number, serial)
    device.register_info(rs.camera_info.name, "adaptac synthetic D400")
    recorder = rs.recorder(str(path), device)
    queue = rs.frame_queue(64)
    depth_sensor.open(depth_profile)
    color_sensor.open(color_profile)
    depth_sensor.start(queue)
    color_sensor.start(queue)
    sent = []
    next_time = time.monotonic()
    for number in frame_numbers:
        spec = synthetic_frame(number, fps)
        depth = np.full((height, width), spec.depth_mm, np.uint16)
        color = np.empty((height, width, 3), np.uint8)
        color[:] = spec.color
        for sensor, pixels, bpp, profile in (
            (depth_sensor, depth, 2, depth_profile),
            (color_sensor, color, 3, color_profile),
        ):
            frame = rs.software_video_frame()
            frame.pixels = pixels
            frame.bpp = bpp
            frame.stride = bpp * width
            frame.timestamp = spec.timestamp_ms
            frame.domain = rs.timestamp_domain.hardware_clock
            frame.frame_number = number
            frame.profile = profile.as_video_stream_profile()
            if sensor is depth_sensor:
                frame.depth_units = 0.001
            sensor.on_video_frame(frame)
        sent.append(spec)
        next_time += 1.0 / fps
        time.sleep(max(0.0, next_time - time.monotonic()))
    for sensor in (depth_sensor, color_sensor):
        sensor.stop()
        sensor.close()
    del recorder  # finalises the file
    return sent
