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
        self.undecodable: list[str] = []  # why each depth frame that did not decode failed (appended by the worker)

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
        color = None
        if want_cloud:
            self.next_cloud_ns += self.cloud_period_ns
            if self.next_cloud_ns <= t:  # a gap in the stream: restart the grid here
                self.next_cloud_ns = t + self.cloud_period_ns
            if self.last_color is not None and abs(self.last_color[0] - t) <= cfg.color_depth_match_s * 1e9:
                color = self.last_color[1]
        if self.depth_encoded:  # a small PNG: parsed here, its blob goes to the view as it is
            message = schema.CompressedImage.FromString(raw)
            if want_view:
                self._log_encoded_depth_format(message)
                self._add_view(t, message.data)
            if want_cloud:
                self._add_cloud(t, self._run(self._png_cloud, message, color))
            return
        # raw 16UC1: parsing (a 0.6-2 MB copy), decoding and decimating all happen on the worker, once per frame
        job = self._run(self._raw_depth, raw, want_view, want_cloud, color)
        if want_view:
            self._add_view(t, job)
        if want_cloud:
            self._add_cloud(t, job)

    def _add_view(self, t: int, item) -> None:
        self.depth_times.append(t)
        self.depth_items.append(item)
        if len(self.depth_times) >= 2 * self.logger.config.image_batch_frames:
            self.flush_depth(self.logger.config.image_batch_frames)  # the newest batch stays with the worker

    def _add_cloud(self, t: int, job) -> None:
        self.cloud_times.append(t)
        self.cloud_jobs.append(job)
        if len(self.cloud_times) >= 2 * self.logger.config.image_batch_frames:
            self.flush_cloud(self.logger.config.image_batch_frames)

    def _log_encoded_depth_format(self, message) -> None:
        if not self.depth_format_logged:
            self.logger.rec.log(self.depth_path, rr.EncodedDepthImage.from_fields(
                media_type=MEDIA_TYPES.get(message.format.lower(), "image/png"), meter=1.0 / self.model.depth_scale_m,
                colormap="Turbo"), static=True)
            self.depth_format_logged = True

    def _log_raw_depth_format(self, view: np.ndarray) -> None:
        if not self.depth_format_logged:
            fmt = rr.components.ImageFormat(width=view.shape[1], height=view.shape[0], channel_datatype="U16")
            self.logger.rec.log(self.depth_path, rr.DepthImage.from_fields(
                format=fmt, meter=1.0 / self.model.depth_scale_m, colormap="Turbo"), static=True)
            self.depth_format_logged = True

    def _decode(self, message) -> np.ndarray | None:
        """A depth frame, or None (counted, and named in the episode's notes) when it does not decode: one damaged
        frame must not stop the review of the rest."""
        try:
            return codec.decode_depth(message)
        except codec.DecodeError as exc:
            self.undecodable.append(str(exc))
            return None

    def _raw_depth(self, raw: bytes, want_view: bool, want_cloud: bool, color: bytes | None):
        """Worker thread: -> (the decimated view or None, the point cloud or None) of one RawImage."""
        depth = self._decode(schema.RawImage.FromString(raw))
        view = cloud = None
        if depth is not None and want_view:
            s = self.logger.config.depth_image_stride
            view = np.ascontiguousarray(depth[::s, ::s])
        if depth is not None and want_cloud:
            cloud = self._cloud(depth, color)
        return view, cloud

    def _png_cloud(self, message, color: bytes | None):
        depth = self._decode(message)
        return None if depth is None else self._cloud(depth, color)

    def _cloud(self, depth: np.ndarray, color: bytes | None) -> tuple[np.ndarray, np.ndarray]:
        """Worker thread: the depth frame back-projected (every `pointcloud_stride`-th pixel), coloured from the
        matching colour frame when there is one."""
        cfg = self.logger.config
        s = cfg.pointcloud_stride
        z = depth[::s, ::s].astype(np.float32) * self.model.depth_scale_m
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

    def flush_depth(self, count: int | None = None) -> None:
        """Send the oldest `count` (default: all) depth views."""
        count = len(self.depth_times) if count is None else count
        if count:
            times, items = self.depth_times[:count], self.depth_items[:count]
            self.depth_times, self.depth_items = self.depth_times[count:], self.depth_items[count:]
            if self.depth_encoded:
                columns = rr.EncodedDepthImage.columns(blob=blob_column(items))
            else:
                views = [self._result(item)[0] for item in items]
                times = [t for t, view in zip(times, views) if view is not None]
                views = [view for view in views if view is not None]
                if not views:
                    return
                self._log_raw_depth_format(views[0])
                columns = rr.DepthImage.columns(buffer=buffer_column(views))
            self.logger.send(self.depth_path, times, columns)

    def flush_cloud(self, count: int | None = None) -> None:
        """Send the oldest `count` (default: all) point clouds."""
        count = len(self.cloud_times) if count is None else count
        if count:
            times, jobs = self.cloud_times[:count], self.cloud_jobs[:count]
            self.cloud_times, self.cloud_jobs = self.cloud_times[count:], self.cloud_jobs[count:]
            clouds = [self._cloud_of(job) for job in jobs]
            times = [t for t, cloud in zip(times, clouds) if cloud is not None]
            clouds = [cloud for cloud in clouds if cloud is not None]
            if not clouds:
                return
            # numpy, not a pyarrow array: Rerun infers the rows from np.shape, which would copy a pyarrow array
            positions = np.concatenate([p for p, _ in clouds]).astype(np.float32, copy=False)
            columns = rr.Points3D.columns(positions=positions,
                                          colors=np.concatenate([c for _, c in clouds])
                                          ).partition([len(p) for p, _ in clouds])
            self.logger.send(self.cloud_path, times, columns)

    def _cloud_of(self, job) -> tuple[np.ndarray, np.ndarray] | None:
        result = self._result(job)
        return result if self.depth_encoded else result[1]

    def finish(self) -> None:
        self.flush_color()
        self.flush_depth()
        self.flush_cloud()
        if self.undecodable:
            self.logger.notes.append(f"camera {self.model.name!r}: {len(self.undecodable)} depth frame(s) do not "
                                     f"decode and are not shown (first: {self.undecodable[0]})")
