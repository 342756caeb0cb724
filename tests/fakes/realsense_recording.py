"""Write a RealSense recording from synthetic frames with pyrealsense2's own software_device and recorder.

The file is what a real camera's recording looks like to `rs.config.enable_device_from_file`: a depth sensor and a
colour sensor with intrinsics, depth units, depth-to-colour extrinsics and hardware-clock timestamps
(pyrealsense2 2.59 writes rosbag2 .db3; older versions wrote .bag).

The scene has structure (a plate in front of a wall) and the two imagers differ (focal length, principal point, a
25 mm baseline), so the depth image lines up with the colour image only after librealsense's align really ran:
`SyntheticScene.depth_seen_from_color` is what an aligned frame must hold, `depth_image` what the raw one holds.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

DEPTH_BASE_MM = 500
FIRST_TIMESTAMP_MS = 1000.0
SERIAL = "000123456789"
COLOR_STEP = 5  # the wall's red rises (green falls) by this much per frame: unambiguous for frames 0..51
PLATE_DEPTH_MM = 350  # a plate floating in front of the background wall
PLATE_COLOR = (250, 250, 0)
# The depth imager is not the colour imager: its own lens and principal point, 25 mm to the side (the extrinsics
# are a pure translation, so a point's z is the same in both frames and an aligned depth pixel keeps its value).
DEPTH_FX_OVER_COLOR_FX = 0.8
DEPTH_PRINCIPAL_OFFSET_PX = (-5.0, 4.0)
DEPTH_TO_COLOR_TRANSLATION_M = (0.025, 0.0, 0.0)
PLATE_X_M = (-0.07, 0.03)  # in the colour camera's frame, at PLATE_DEPTH_MM
PLATE_Y_M = (-0.06, 0.035)


@dataclass(frozen=True)
class SyntheticFrame:
    number: int
    timestamp_ms: float
    color: tuple[int, int, int]  # RGB of the background wall (the plate is PLATE_COLOR)
    depth_mm: int  # depth of the background wall (the plate is at PLATE_DEPTH_MM)


def synthetic_frame(number: int, fps: int) -> SyntheticFrame:
    return SyntheticFrame(
        number,
        FIRST_TIMESTAMP_MS + number * 1000.0 / fps,
        ((number * COLOR_STEP) % 256, (255 - number * COLOR_STEP) % 256, 128),
        DEPTH_BASE_MM + 10 * number,
    )


def frame_number_from_wall_depth(depth_mm: int) -> int:
    return (int(depth_mm) - DEPTH_BASE_MM) // 10


def frame_number_from_wall_color(rgb, fps: int, numbers=range(52)) -> tuple[int, float]:
    """The frame whose wall colour is closest to `rgb`, and how far off it is (max over channels)."""
    errors = {n: float(np.abs(np.asarray(rgb, float) - synthetic_frame(n, fps).color).max()) for n in numbers}
    number = min(errors, key=errors.get)
    return number, errors[number]


@dataclass(frozen=True)
class SyntheticScene:
    """A wall at the frame's depth with a plate in front of it, seen by a colour and a depth imager that differ in
    focal length, principal point and position. Pixel (u, v) looks along ((u - cx) / fx, (v - cy) / fy, 1), the
    pinhole model librealsense's (de)projection uses without distortion."""

    width: int = 64
    height: int = 48
    color_fx: float = 50.0

    @property
    def color_principal(self) -> tuple[float, float]:
        return self.width / 2, self.height / 2

    @property
    def depth_fx(self) -> float:
        return self.color_fx * DEPTH_FX_OVER_COLOR_FX

    @property
    def depth_principal(self) -> tuple[float, float]:
        cx, cy = self.color_principal
        return cx + DEPTH_PRINCIPAL_OFFSET_PX[0], cy + DEPTH_PRINCIPAL_OFFSET_PX[1]

    def _plate_mask(self, fx: float, principal: tuple[float, float], offset_m: tuple[float, float]) -> np.ndarray:
        """Pixels whose ray hits the plate, for a camera `offset_m` (x, y) from the colour camera."""
        u = np.arange(self.width)[None, :]
        v = np.arange(self.height)[:, None]
        z = PLATE_DEPTH_MM / 1000.0
        x = z * (u - principal[0]) / fx + offset_m[0]
        y = z * (v - principal[1]) / fx + offset_m[1]
        return (x >= PLATE_X_M[0]) & (x <= PLATE_X_M[1]) & (y >= PLATE_Y_M[0]) & (y <= PLATE_Y_M[1])

    def plate_in_color(self) -> np.ndarray:
        return self._plate_mask(self.color_fx, self.color_principal, (0.0, 0.0))

    def plate_in_depth(self) -> np.ndarray:
        return self._plate_mask(self.depth_fx, self.depth_principal, DEPTH_TO_COLOR_TRANSLATION_M[:2])

    def color_image(self, spec: SyntheticFrame) -> np.ndarray:
        image = np.empty((self.height, self.width, 3), np.uint8)
        image[:] = spec.color
        image[self.plate_in_color()] = PLATE_COLOR
        return image

    def depth_image(self, spec: SyntheticFrame) -> np.ndarray:
        """What the depth imager measures (its own view, before any alignment)."""
        depth = np.full((self.height, self.width), spec.depth_mm, np.uint16)
        depth[self.plate_in_depth()] = PLATE_DEPTH_MM
        return depth

    def depth_seen_from_color(self, spec: SyntheticFrame) -> np.ndarray:
        """The depth an aligned image must hold at each colour pixel."""
        depth = np.full((self.height, self.width), spec.depth_mm, np.uint16)
        depth[self.plate_in_color()] = PLATE_DEPTH_MM
        return depth

    def away_from_plate_edges(self, margin_px: int) -> np.ndarray:
        """Colour pixels at least `margin_px` from the plate's outline: alignment's rounding at the edge and the
        strip of wall the plate hides from the depth imager stay inside that margin."""
        plate = self.plate_in_color()
        near_edge = np.zeros_like(plate)
        for dv in range(-margin_px, margin_px + 1):
            for du in range(-margin_px, margin_px + 1):
                shifted = np.roll(np.roll(plate, dv, axis=0), du, axis=1)
                near_edge |= shifted != plate
        return ~near_edge


def record_synthetic_rgbd(path: Path, frame_numbers, width=64, height=48, fps=30, fx=50.0, serial=SERIAL):
    """Frames are fed at the camera rate: real-time playback replays the recording's own timeline. The scene is
    `SyntheticScene(width, height, fx)` (fx is the colour imager's)."""
    scene = SyntheticScene(width, height, fx)
    specs = [synthetic_frame(number, fps) for number in frame_numbers]
    record_rgbd_frames(path, ((spec.number, spec.timestamp_ms, scene.color_image(spec), scene.depth_image(spec))
                              for spec in specs), width, height, fps,
                       color_intrinsics=(scene.color_fx, scene.color_principal),
                       depth_intrinsics=(scene.depth_fx, scene.depth_principal),
                       depth_to_color_m=DEPTH_TO_COLOR_TRANSLATION_M, serial=serial)
    return specs


def record_rgbd_frames(path: Path, frames, width: int, height: int, fps: int, color_intrinsics, depth_intrinsics,
                       depth_to_color_m=(0.0, 0.0, 0.0), serial=SERIAL) -> None:
    """Write (frame number, timestamp ms, RGB uint8 (H, W, 3), depth mm uint16 (H, W)) frames as a RealSense
    recording through pyrealsense2's software_device and recorder, fed at `fps` on the wall clock. Intrinsics are
    (focal length px, (cx, cy)) of each imager; the depth imager sits `depth_to_color_m` from the colour one."""
    import pyrealsense2 as rs

    device = rs.software_device()
    depth_sensor = device.add_sensor("Depth")
    color_sensor = device.add_sensor("Color")

    def intrinsics(focal, principal):
        intr = rs.intrinsics()
        intr.width, intr.height = width, height
        intr.ppx, intr.ppy = principal
        intr.fx = intr.fy = focal
        intr.model = rs.distortion.brown_conrady
        intr.coeffs = [0.0] * 5
        return intr

    def stream(kind, uid, bpp, fmt, intr):
        s = rs.video_stream()
        s.type, s.index, s.uid = kind, 0, uid
        s.width, s.height, s.fps, s.bpp, s.fmt = width, height, fps, bpp, fmt
        s.intrinsics = intr
        return s

    depth_profile = depth_sensor.add_video_stream(stream(rs.stream.depth, 0, 2, rs.format.z16,
                                                         intrinsics(*depth_intrinsics)))
    color_profile = color_sensor.add_video_stream(stream(rs.stream.color, 1, 3, rs.format.rgb8,
                                                         intrinsics(*color_intrinsics)))
    depth_sensor.add_read_only_option(rs.option.depth_units, 0.001)
    depth_to_color = rs.extrinsics()
    depth_to_color.rotation = [1, 0, 0, 0, 1, 0, 0, 0, 1]  # column-major; the imagers are parallel
    depth_to_color.translation = list(depth_to_color_m)
    depth_profile.register_extrinsics_to(color_profile, depth_to_color)
    device.register_info(rs.camera_info.serial_number, serial)
    device.register_info(rs.camera_info.name, "adaptac synthetic D400")
    recorder = rs.recorder(str(path), device)
    queue = rs.frame_queue(64)
    depth_sensor.open(depth_profile)
    color_sensor.open(color_profile)
    depth_sensor.start(queue)
    color_sensor.start(queue)
    next_time = time.monotonic()
    for number, timestamp_ms, color, depth in frames:
        for sensor, pixels, bpp, profile in (
            (depth_sensor, np.ascontiguousarray(depth, np.uint16), 2, depth_profile),
            (color_sensor, np.ascontiguousarray(color, np.uint8), 3, color_profile),
        ):
            frame = rs.software_video_frame()
            frame.pixels = pixels
            frame.bpp = bpp
            frame.stride = bpp * width
            frame.timestamp = timestamp_ms
            frame.domain = rs.timestamp_domain.hardware_clock
            frame.frame_number = number
            frame.profile = profile.as_video_stream_profile()
            if sensor is depth_sensor:
                frame.depth_units = 0.001
            sensor.on_video_frame(frame)
        next_time += 1.0 / fps
        time.sleep(max(0.0, next_time - time.monotonic()))
    for sensor in (depth_sensor, color_sensor):
        sensor.stop()
        sensor.close()
    del recorder  # finalises the file
