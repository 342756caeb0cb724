"""Colour and depth of one camera, handled while the episode file streams by: JPEG (and PNG depth) blobs pass through
untouched, raw depth is decimated for the view, and depth is back-projected into a point cloud at a low rate, all sent
in batches.

The per-frame pixel work (depth decoding, decimation, the point cloud and its colours) runs on a worker thread: it is
numpy and OpenCV, which release the GIL, so it uses the second core while the main thread reads the file and hands
columns to Rerun. Results are collected in frame order when a batch is sent.
"""

from __future__ import annotations

from concurrent.futures import Executor, Future
from typing import TYPE_CHECKING

import cv2
import numpy as np
import pyarrow as pa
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
_BLOB_TYPE = rr.components.BlobBatch._ARROW_DATATYPE  # list<uint8>: EncodedImage / EncodedDepthImage blobs
_BUFFER_TYPE = rr.components.ImageBufferBatch._ARROW_DATATYPE  # list<uint8>: image buffers
_POSITIONS_TYPE = rr.components.Position3DBatch._ARROW_DATATYPE  # fixed_size_list<float32>[3]


def _pack_rgba(rgb: np.ndarray, bgr: bool = False) -> np.ndarray:
    """(n, 3) uint8 -> (n,) uint32 0xRRGGBBAA, Rerun's packed colour (packing here is ~20x faster than Rerun's own
    conversion of uint8 triples)."""
    rgb = rgb.astype(np.uint32)
    r, b = (rgb[:, 2], rgb[:, 0]) if bgr else (rgb[:, 0], rgb[:, 2])
    return (r << 24) | (rgb[:, 1] << 16) | (b << 8) | np.uint32(0xFF)


def _list_array(values: np.ndarray, offsets: np.ndarray, data_type: pa.DataType) -> pa.Array:
    """A list<uint8> column built in one go (Rerun's own conversion copies every row through Python)."""
    return pa.ListArray.from_arrays(pa.array(offsets.astype(np.int32)), pa.array(values), type=data_type)


def blob_column(blobs: list[bytes]) -> pa.Array:
    offsets = np.zeros(len(blobs) + 1, np.int64)
    np.cumsum([len(b) for b in blobs], out=offsets[1:])
    return _list_array(np.frombuffer(b"".join(blobs), np.uint8), offsets, _BLOB_TYPE)


def buffer_column(images: list[np.ndarray]) -> pa.Array:
    """Equal-sized images -> one image buffer per row."""
    rows = np.stack(images).reshape(len(images), -1).view(np.uint8)
    return _list_array(rows.reshape(-1), np.arange(len(images) + 1) * rows.shape[1], _BUFFER_TYPE)


class CameraStream:
    """Colour and depth of one camera, handled while the file streams by."""

    def __init__(self, logger: EpisodeLogger, model: CameraModel, worker: Executor | None = None):
        self.logger, self.model, cfg = logger, model, logger.config
        self.worker = worker
        operator = logger.plan.is_operator_camera(model.name)
        self.color_path, self.depth_path = E.color_entity(model.name, operator), E.depth_entity(model.name)
        self.cloud_path = E.pointcloud_entity(model.name)
        self.with_cloud = logger.plan.has(self.cloud_path)
        self.depth_spec = logger.plan.entities.get(self.depth_path)
        # PNG depth passes through to the view as EncodedDepthImage; raw 16UC1 is decimated into a DepthImage
        self.depth_encoded = self.depth_spec is not None and self.depth_spec.column.startswith("EncodedDepthImage")
        self.color_times: list[int] = []
        self.color_blobs: list[bytes] = []
        self.depth_times: list[int] = []
        self.depth_items: list = []  # bytes (PNG pass-through) or Future -> decimated uint16 view
        self.cloud_times: list[int] = []
        self.cloud_jobs: list = []  # Future | tuple -> (points, packed colours)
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
        self.uncoloured = _pack_rgba(np.array([cfg.colors.uncoloured_point]))[0]

    def _run(self, fn, *args):
        """On the worker thread when there is one (a Future), else now."""
        return self.worker.submit(fn, *args) if self.worker is not None else fn(*args)

    @staticmethod
    def _result(item):
        return item.result() if isinstance(item, Future) else item

    # ---- colour -------------------------------------------------------------------------------------------------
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

    # ---- depth --------------------------------------------------------------------------------------------------
    def on_depth(self, t: int, raw: bytes) -> None:
        cfg = self.logger.config
        index, self.depth_count = self.depth_count, self.depth_count + 1
        want_view = self.depth_spec is not None and index % cfg.depth_image_every == 0
        if self.next_cloud_ns is None:
            self.next_cloud_ns = t
        want_cloud = self.with_cloud and t >= self.next_cloud_ns
        if not (want_view or want_cloud):
            return
        message = (schema.CompressedImage if self.depth_encoded else schema.RawImage).FromString(raw)
        if want_view:
            self._log_depth_format(message)
            self.depth_times.append(t)
            self.depth_items.append(message.data if self.depth_encoded else self._run(self._depth_view, message))
            if len(self.depth_times) >= cfg.image_batch_frames:
                self.flush_depth()
        if want_cloud:
            self.next_cloud_ns += self.cloud_period_ns
            if self.next_cloud_ns <= t:  # a gap in the stream: restart the grid here
                self.next_cloud_ns = t + self.cloud_period_ns
            color = None
            if self.last_color is not None and abs(self.last_color[0] - t) <= cfg.color_depth_match_s * 1e9:
                color = self.last_color[1]
            self.cloud_times.append(t)
            self.cloud_jobs.append(self._run(self._cloud, message, color))
            if len(self.cloud_times) >= cfg.image_batch_frames:
                self.flush_cloud()

    def _log_depth_format(self, message) -> None:
        if self.depth_format_logged:
            return
        meter, colormap = 1.0 / self.model.depth_scale_m, "Turbo"
        if self.depth_encoded:
            self.logger.rec.log(self.depth_path, rr.EncodedDepthImage.from_fields(
                media_type=MEDIA_TYPES.get(message.format.lower(), "image/png"), meter=meter, colormap=colormap),
                static=True)
        else:
            s = self.logger.config.depth_image_stride
            width, height = len(range(0, message.width, s)), len(range(0, message.height, s))
            fmt = rr.components.ImageFormat(width=width, height=height, channel_datatype="U16")
            self.logger.rec.log(self.depth_path, rr.DepthImage.from_fields(format=fmt, meter=meter,
                                                                           colormap=colormap), static=True)
        self.depth_format_logged = True

    def _depth_view(self, message) -> np.ndarray:
        s = self.logger.config.depth_image_stride
        return np.ascontiguousarray(codec.decode_depth(message)[::s, ::s])

    def _cloud(self, message, color: bytes | None) -> tuple[np.ndarray, np.ndarray]:
        """Worker thread: the depth frame back-projected (every `pointcloud_stride`-th pixel), coloured from the
        matching colour frame when there is one."""
        cfg = self.logger.config
        s = cfg.pointcloud_stride
        z = codec.decode_depth(message)[::s, ::s].astype(np.float32) * self.model.depth_scale_m
        valid = (z > cfg.pointcloud_min_depth_m) & (z < cfg.pointcloud_max_depth_m)
        zv = z[valid]
        points = np.stack([self.ray_x[valid] * zv, self.ray_y[valid] * zv, zv], axis=1)
        colors = None
        if color is not None:
            image = cv2.imdecode(np.frombuffer(color, np.uint8),
                                 self.reduced_flag if self.reduced_flag is not None else cv2.IMREAD_COLOR)
            if image is not None:
                if self.reduced_flag is None:
                    image = image[::s, ::s]
                if image.shape[:2] != z.shape:
                    image = cv2.resize(image, (z.shape[1], z.shape[0]), interpolation=cv2.INTER_AREA)
                colors = _pack_rgba(image[valid], bgr=True)
        if colors is None:
            colors = np.full(len(points), self.uncoloured, np.uint32)
        return points, colors

    # ---- sending ------------------------------------------------------------------------------------------------
    def flush_color(self) -> None:
        if self.color_times:
            self.logger.send(self.color_path, self.color_times, rr.EncodedImage.columns(
                blob=blob_column(self.color_blobs)))
            self.color_times, self.color_blobs = [], []

    def flush_depth(self) -> None:
        if self.depth_times:
            if self.depth_encoded:
                columns = rr.EncodedDepthImage.columns(blob=blob_column(self.depth_items))
            else:
                columns = rr.DepthImage.columns(buffer=buffer_column([self._result(i) for i in self.depth_items]))
            self.logger.send(self.depth_path, self.depth_times, columns)
            self.depth_times, self.depth_items = [], []

    def flush_cloud(self) -> None:
        if self.cloud_times:
            clouds = [self._result(job) for job in self.cloud_jobs]
            positions = np.concatenate([p for p, _ in clouds]).astype(np.float32)
            flat = pa.FixedSizeListArray.from_arrays(pa.array(positions.reshape(-1)), type=_POSITIONS_TYPE)
            columns = rr.Points3D.columns(positions=flat,
                                          colors=np.concatenate([c for _, c in clouds])
                                          ).partition([len(p) for p, _ in clouds])
            self.logger.send(self.cloud_path, self.cloud_times, columns)
            self.cloud_times, self.cloud_jobs = [], []

    def finish(self) -> None:
        self.flush_color()
        self.flush_depth()
        self.flush_cloud()
