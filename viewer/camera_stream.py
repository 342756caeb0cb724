"""Colour and depth of one camera, handled while the episode file streams by: JPEG blobs pass through untouched,
depth is decimated for the view and back-projected into a point cloud at a low rate, all sent in batches."""

from __future__ import annotations

from typing import TYPE_CHECKING

import cv2
import numpy as np
import rerun as rr

from adaptac_collect.contract import codec
from adaptac_collect.contract import schema
from viewer import entities as E
from viewer.prepare import CameraModel

if TYPE_CHECKING:
    from viewer.episode_log import EpisodeLogger

JPEG_REDUCED_FLAGS = {1: cv2.IMREAD_COLOR, 2: cv2.IMREAD_REDUCED_COLOR_2, 4: cv2.IMREAD_REDUCED_COLOR_4,
                      8: cv2.IMREAD_REDUCED_COLOR_8}
MEDIA_TYPES = {"jpeg": "image/jpeg", "jpg": "image/jpeg", "png": "image/png"}


def _pack_rgba(rgb: np.ndarray, bgr: bool = False) -> np.ndarray:
    """(n, 3) uint8 -> (n,) uint32 0xRRGGBBAA, Rerun's packed colour (packing here is ~20x faster than Rerun's own
    conversion of uint8 triples)."""
    rgb = rgb.astype(np.uint32)
    r, b = (rgb[:, 2], rgb[:, 0]) if bgr else (rgb[:, 0], rgb[:, 2])
    return (r << 24) | (rgb[:, 1] << 16) | (b << 8) | np.uint32(0xFF)



class CameraStream:
    """Colour and depth of one camera, handled while the file streams by."""

    def __init__(self, logger: EpisodeLogger, model: CameraModel):
        self.logger, self.model, cfg = logger, model, logger.config
        operator = logger.plan.is_operator_camera(model.name)
        self.color_path, self.depth_path = E.color_entity(model.name, operator), E.depth_entity(model.name)
        self.cloud_path = E.pointcloud_entity(model.name)
        self.with_cloud = logger.plan.has(self.cloud_path)
        self.color_times: list[int] = []
        self.color_blobs: list[bytes] = []
        self.depth_times: list[int] = []
        self.depth_frames: list[np.ndarray] = []
        self.cloud_times: list[int] = []
        self.cloud_points: list[np.ndarray] = []
        self.cloud_colors: list[np.ndarray] = []
        self.last_color: tuple[int, bytes] | None = None
        self.depth_count = 0
        self.media_type = ""
        self.depth_format_logged = False
        self.cloud_period_ns = int(1e9 / cfg.pointcloud_rate_hz)
        self.next_cloud_ns: int | None = None
        s = cfg.pointcloud_stride
        self.reduced_flag = JPEG_REDUCED_FLAGS.get(s)
        v, u = np.mgrid[0:model.height:s, 0:model.width:s].astype(np.float32)
        self.ray_x = (u - model.cx) / model.fx
        self.ray_y = (v - model.cy) / model.fy

    def on_color(self, t: int, raw: bytes) -> None:
        message = schema.CompressedImage.FromString(raw)
        if not self.media_type:
            self.media_type = MEDIA_TYPES.get(message.format.lower(), f"image/{message.format.lower()}")
            self.logger.rec.log(self.color_path, rr.EncodedImage.from_fields(media_type=self.media_type), static=True)
        self.color_times.append(t)
        self.color_blobs.append(message.data)
        self.last_color = (t, message.data)
        if len(self.color_times) >= self.logger.config.image_batch_frames:
            self.flush_color()

    def on_depth(self, t: int, raw: bytes) -> None:
        cfg = self.logger.config
        index, self.depth_count = self.depth_count, self.depth_count + 1
        want_view = index % cfg.depth_image_every == 0
        if self.next_cloud_ns is None:
            self.next_cloud_ns = t
        want_cloud = self.with_cloud and t >= self.next_cloud_ns
        if not (want_view or want_cloud):
            return
        depth = codec.decode_depth(schema.RawImage.FromString(raw))
        if want_view:
            s = cfg.depth_image_stride
            view = np.ascontiguousarray(depth[::s, ::s])
            if not self.depth_format_logged:
                fmt = rr.components.ImageFormat(width=view.shape[1], height=view.shape[0], channel_datatype="U16")
                self.logger.rec.log(self.depth_path, rr.DepthImage.from_fields(
                    format=fmt, meter=1.0 / self.model.depth_scale_m, colormap="Turbo"), static=True)
                self.depth_format_logged = True
            self.depth_times.append(t)
            self.depth_frames.append(view)
            if len(self.depth_times) >= cfg.image_batch_frames:
                self.flush_depth()
        if want_cloud:
            self.next_cloud_ns += self.cloud_period_ns
            if self.next_cloud_ns <= t:  # a gap in the stream: restart the grid here
                self.next_cloud_ns = t + self.cloud_period_ns
            self._add_cloud(t, depth)

    def _add_cloud(self, t: int, depth: np.ndarray) -> None:
        cfg = self.logger.config
        s = cfg.pointcloud_stride
        z = depth[::s, ::s].astype(np.float32) * self.model.depth_scale_m
        valid = (z > cfg.pointcloud_min_depth_m) & (z < cfg.pointcloud_max_depth_m)
        points = np.stack([self.ray_x[valid] * z[valid], self.ray_y[valid] * z[valid], z[valid]], axis=1)
        colors = None
        if self.last_color is not None and abs(self.last_color[0] - t) <= cfg.color_depth_match_s * 1e9:
            image = cv2.imdecode(np.frombuffer(self.last_color[1], np.uint8),
                                 self.reduced_flag if self.reduced_flag is not None else cv2.IMREAD_COLOR)
            if image is not None:
                if self.reduced_flag is None:
                    image = image[::s, ::s]
                if image.shape[:2] != z.shape:
                    image = cv2.resize(image, (z.shape[1], z.shape[0]), interpolation=cv2.INTER_AREA)
                colors = _pack_rgba(image[valid], bgr=True)
        if colors is None:
            colors = np.full(len(points), _pack_rgba(np.array([cfg.colors.uncoloured_point]))[0], np.uint32)
        self.cloud_times.append(t)
        self.cloud_points.append(points)
        self.cloud_colors.append(colors)
        if len(self.cloud_times) >= cfg.image_batch_frames:
            self.flush_cloud()

    def flush_color(self) -> None:
        if self.color_times:
            self.logger.send(self.color_path, self.color_times, rr.EncodedImage.columns(blob=self.color_blobs))
            self.color_times, self.color_blobs = [], []

    def flush_depth(self) -> None:
        if self.depth_times:
            buffers = np.stack(self.depth_frames).reshape(len(self.depth_frames), -1).view(np.uint8)
            self.logger.send(self.depth_path, self.depth_times, rr.DepthImage.columns(buffer=buffers))
            self.depth_times, self.depth_frames = [], []

    def flush_cloud(self) -> None:
        if self.cloud_times:
            lengths = [len(p) for p in self.cloud_points]
            columns = rr.Points3D.columns(positions=np.concatenate(self.cloud_points),
                                          colors=np.concatenate(self.cloud_colors)).partition(lengths)
            self.logger.send(self.cloud_path, self.cloud_times, columns)
            self.cloud_times, self.cloud_points, self.cloud_colors = [], [], []

    def finish(self) -> None:
        self.flush_color()
        self.flush_depth()
        self.flush_cloud()
