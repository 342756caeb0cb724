"""Logs one episode into a Rerun recording: one pass over the file, columnar sends (`send_columns`) per entity.

Camera frames are handled as they stream by (JPEG blobs pass through untouched; depth is decimated for the view and
back-projected into a point cloud at a low rate) and sent in batches, so Rerun encodes them on its own threads while
this one keeps reading. Every other topic is small: it is collected raw, decoded in bulk and sent as whole columns.
What gets logged where is `viewer.entities.plan_entities`; the blueprint and the tests use the same plan.
"""

from __future__ import annotations

import time
from collections import defaultdict
from dataclasses import dataclass, field

import cv2
import numpy as np
import rerun as rr

from adaptac_collect.contract import codec
from adaptac_collect.contract import schema
from adaptac_collect.contract.reader import Episode
from retarget.tactile_layout import (
    NUM_PADS,
    PAD_NAMES,
    TAXEL_COLS,
    TAXEL_ROWS,
    TAXELS_PER_PAD,
    taxel_positions,
)
from viewer import entities as E
from viewer.config import ViewConfig
from viewer.hand import HandView, hand_for_episode

# MediaPipe's 21-landmark hand topology (wrist 0; thumb 1-4, index 5-8, middle 9-12, ring 13-16, little 17-20).
HAND_SKELETON = ((0, 1), (1, 2), (2, 3), (3, 4), (0, 5), (5, 6), (6, 7), (7, 8), (5, 9), (9, 10), (10, 11), (11, 12),
                 (9, 13), (13, 14), (14, 15), (15, 16), (13, 17), (0, 17), (17, 18), (18, 19), (19, 20))
NUM_KEYPOINTS = 21
DEFAULT_DEPTH_SCALE_M = 0.001  # the contract's 16UC1 depth is millimetres unless the calibration says otherwise
EYE_DISTANCE_FRACTION = 0.7  # the 3D view's eye: this far from the hand towards the camera
EYE_FALLBACK_OFFSET_M = (0.6, -0.6, 0.5)  # where the eye sits relative to the hand when no camera is placed
OPERATOR_CLASS_ID = 0
JPEG_REDUCED_FLAGS = {1: cv2.IMREAD_COLOR, 2: cv2.IMREAD_REDUCED_COLOR_2, 4: cv2.IMREAD_REDUCED_COLOR_4,
                      8: cv2.IMREAD_REDUCED_COLOR_8}
MEDIA_TYPES = {"jpeg": "image/jpeg", "jpg": "image/jpeg", "png": "image/png"}
# Image pixel (row R from the top, column C) shows taxel (TAXEL_ROWS - 1 - R) * TAXEL_COLS + C: the tip row on top.
HEATMAP_PIXEL_TAXELS = np.array([(TAXEL_ROWS - 1 - r) * TAXEL_COLS + c for r in range(TAXEL_ROWS)
                                 for c in range(TAXEL_COLS)])


@dataclass
class CameraModel:
    name: str
    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    depth_scale_m: float
    base_from_camera: np.ndarray | None  # (4, 4), None when the episode does not say where the camera is


@dataclass
class PreparedEpisode:
    """What the viewer knows before reading any data: the plan (hence the blueprint), the hand and the cameras."""

    episode: Episode
    plan: E.EntityPlan
    hand: HandView
    cameras: dict[str, CameraModel]
    joint_names: list[str]
    notes: list[str] = field(default_factory=list)
    eye: tuple[np.ndarray, np.ndarray] | None = None  # (position, look target) of the 3D view, base frame


@dataclass
class LogResult:
    plan: E.EntityPlan
    rows: dict[str, int]  # entity -> temporal rows sent
    notes: list[str]
    seconds: float


def _camera_names(topics) -> list[str]:
    names = set()
    for topic in topics:
        parts = topic.split("/")
        if len(parts) == 4 and parts[1] == "camera" and parts[3] in ("color", "depth"):
            names.add(parts[2])
    return sorted(names)


def _first(episode: Episode, topic: str):
    for sample in episode.messages(topic):
        return sample.message
    return None


def _camera_model(episode: Episode, name: str, notes: list[str]) -> CameraModel | None:
    record = episode.calibration.get(f"camera/{name}")
    if record and all(k in record for k in ("width", "height", "fx", "fy", "cx", "cy")):
        extrinsics = record.get("base_from_camera")
        return CameraModel(name, int(record["width"]), int(record["height"]), float(record["fx"]),
                           float(record["fy"]), float(record["cx"]), float(record["cy"]),
                           float(record.get("depth_scale_m", DEFAULT_DEPTH_SCALE_M)),
                           np.asarray(extrinsics, float) if extrinsics is not None else None)
    message = _first(episode, schema.camera_calibration_topic(name))
    if message is None:
        notes.append(f"camera {name!r} has neither calibration metadata nor a calibration topic: its images are "
                     f"not shown")
        return None
    k = codec.intrinsics_from_calibration(message, DEFAULT_DEPTH_SCALE_M)
    notes.append(f"camera {name!r}: calibration metadata missing; intrinsics from its calibration topic, depth scale "
                 f"assumed 1 mm")
    return CameraModel(name, k.width, k.height, k.fx, k.fy, k.cx, k.cy, k.depth_scale_m, None)


def prepare(episode: Episode) -> PreparedEpisode:
    notes: list[str] = []
    topics = episode.topics()
    hand = hand_for_episode(episode)
    if hand.note:
        notes.append(hand.note)
    cameras = {}
    for name in _camera_names(topics):
        model = _camera_model(episode, name, notes)
        if model is not None:
            cameras[name] = model
            if model.base_from_camera is None:
                notes.append(f"camera {name!r} has no extrinsics: drawn at the robot base")
    joint_names: list[str] = []
    first_state = _first(episode, schema.TOPIC_HAND_STATE) if schema.TOPIC_HAND_STATE in topics else None
    if first_state is not None:
        joint_names = list(first_state.names)
    operator_camera = ""
    if schema.TOPIC_OPERATOR_HAND in topics:
        first_operator = _first(episode, schema.TOPIC_OPERATOR_HAND)
        operator_camera = first_operator.camera if first_operator is not None else ""
    pads = {pad: link for pad, (link, _) in hand.pad_mounts.items()}
    plan = E.plan_entities(topics, list(cameras), list(hand.model.links), pads, joint_names, operator_camera)
    return PreparedEpisode(episode, plan, hand, cameras, joint_names, notes,
                           _eye(episode, cameras, topics, operator_camera))


def _eye(episode: Episode, cameras: dict[str, CameraModel], topics,
         operator_camera: str) -> tuple[np.ndarray, np.ndarray] | None:
    """Look at where the hand starts, from part of the way along the first camera's line of sight (the default
    view fits the whole point cloud, which leaves the hand a few pixels wide)."""
    first_arm = _first(episode, schema.TOPIC_ARM_STATE) if schema.TOPIC_ARM_STATE in topics else None
    if first_arm is None or len(first_arm.tcp_pose) < 3:
        return None
    target = np.asarray(first_arm.tcp_pose[:3], float)
    placed = [c.base_from_camera for name, c in cameras.items() if c.base_from_camera is not None
              and name != operator_camera]
    source = placed[0][:3, 3] if placed else target + np.array(EYE_FALLBACK_OFFSET_M)
    return target + EYE_DISTANCE_FRACTION * (source - target), target


def _quat_xyzw(matrices: np.ndarray) -> np.ndarray:
    """(..., 3+, 3+) rotation matrices -> (..., 4) unit quaternions (x, y, z, w), float32, vectorised (Shepperd: per
    matrix the best-conditioned of the four formulas)."""
    m = np.asarray(matrices, dtype=np.float64)[..., :3, :3]
    shape = m.shape[:-2]
    m = m.reshape(-1, 3, 3)
    trace = m[:, 0, 0] + m[:, 1, 1] + m[:, 2, 2]
    diagonal = np.stack([m[:, 0, 0], m[:, 1, 1], m[:, 2, 2], trace], axis=1)
    choice = np.argmax(diagonal, axis=1)
    q = np.empty((len(m), 4))
    for k in range(4):
        sel = choice == k
        if not sel.any():
            continue
        r = m[sel]
        if k == 3:  # w largest
            q[sel] = np.stack([r[:, 2, 1] - r[:, 1, 2], r[:, 0, 2] - r[:, 2, 0], r[:, 1, 0] - r[:, 0, 1],
                               1.0 + trace[sel]], axis=1)
        else:
            i, j, n = k, (k + 1) % 3, (k + 2) % 3
            out = np.empty((sel.sum(), 4))
            out[:, i] = 1.0 + 2.0 * r[:, i, i] - trace[sel]
            out[:, j] = r[:, j, i] + r[:, i, j]
            out[:, n] = r[:, n, i] + r[:, i, n]
            out[:, 3] = r[:, n, j] - r[:, j, n]
            q[sel] = out
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    return q.reshape(*shape, 4).astype(np.float32)


def _pack_rgba(rgb: np.ndarray, bgr: bool = False) -> np.ndarray:
    """(n, 3) uint8 -> (n,) uint32 0xRRGGBBAA, Rerun's packed colour (packing here is ~20x faster than Rerun's own
    conversion of uint8 triples)."""
    rgb = rgb.astype(np.uint32)
    r, b = (rgb[:, 2], rgb[:, 0]) if bgr else (rgb[:, 0], rgb[:, 2])
    return (r << 24) | (rgb[:, 1] << 16) | (b << 8) | np.uint32(0xFF)


def _ramp_lut(ramp) -> np.ndarray:
    anchors = np.asarray(ramp, dtype=float)
    x = np.linspace(0.0, 1.0, len(anchors))
    grid = np.linspace(0.0, 1.0, 256)
    return np.stack([np.interp(grid, x, anchors[:, c]) for c in range(3)], axis=1).astype(np.uint8)


class _CameraStream:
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


class EpisodeLogger:
    def __init__(self, prepared: PreparedEpisode, recording: rr.RecordingStream, config: ViewConfig = ViewConfig()):
        self.prepared = prepared
        self.episode = prepared.episode
        self.plan = prepared.plan
        self.rec = recording
        self.config = config
        self.rows: dict[str, int] = defaultdict(int)
        self.notes = list(prepared.notes)
        self.start_ns = self.episode.start_ns  # episode time is measured from the untrimmed start, like trims

    # ---- sending ------------------------------------------------------------------------------------------------
    def times(self, ns) -> list[rr.TimeColumn]:
        ns = np.asarray(ns, dtype=np.int64)
        return [rr.TimeColumn(self.config.log_timeline, timestamp=ns.astype("datetime64[ns]")),
                rr.TimeColumn(self.config.episode_timeline, duration=(ns - self.start_ns).astype("timedelta64[ns]"))]

    def send(self, path: str, ns, columns) -> None:
        if len(ns) == 0:
            return
        self.rec.send_columns(path, self.times(ns), columns)
        self.rows[path] += len(ns)

    def static(self, path: str, *archetypes) -> None:
        for archetype in archetypes:
            self.rec.log(path, archetype, static=True)

    def scalars(self, path: str, ns, values: np.ndarray, names: list[str]) -> None:
        """One plot entity: a series per column of `values` (NaN where a sample lacks that series)."""
        values = np.asarray(values, dtype=float).reshape(len(ns), -1)
        self.static(path, rr.SeriesLines(names=names))
        self.send(path, ns, rr.Scalars.columns(scalars=values))

    # ---- the whole episode --------------------------------------------------------------------------------------
    def run(self) -> LogResult:
        started = time.perf_counter()
        self.log_static()
        streams = {name: _CameraStream(self, model) for name, model in self.prepared.cameras.items()}
        handlers = {}
        for name, stream in streams.items():
            handlers[schema.camera_color_topic(name)] = stream.on_color
            handlers[schema.camera_depth_topic(name)] = stream.on_depth
        raw: dict[str, tuple[list[int], list[bytes]]] = defaultdict(lambda: ([], []))
        for sample in self.episode.messages(decode=False):
            handler = handlers.get(sample.topic)
            if handler is not None:
                handler(sample.log_time_ns, sample.message)
            else:
                times, payloads = raw[sample.topic]
                times.append(sample.log_time_ns)
                payloads.append(sample.message)
        for stream in streams.values():
            stream.finish()
        decoded = {topic: (np.asarray(times, dtype=np.int64),
                           [schema.message_type_for_topic(topic).FromString(p) for p in payloads])
                   for topic, (times, payloads) in raw.items()
                   if topic in schema.TOPIC_TYPES}
        hand_state = self.log_hand(decoded.get(schema.TOPIC_HAND_STATE), command=False)
        self.log_hand(decoded.get(schema.TOPIC_HAND_COMMAND), command=True)
        self.log_arm(decoded.get(schema.TOPIC_ARM_STATE), decoded.get(schema.TOPIC_ARM_COMMAND))
        self.log_tactile(decoded.get(schema.TOPIC_TACTILE), hand_state)
        self.log_action(decoded.get(schema.TOPIC_ACTION))
        self.log_operator(decoded.get(schema.TOPIC_OPERATOR_HAND))
        self.log_recorder(decoded.get(schema.TOPIC_RECORDER_STATS))
        self.log_policy(decoded.get(schema.TOPIC_POLICY_ATTENTION))
        self.log_retarget(decoded.get(schema.TOPIC_RETARGET_DIAGNOSTICS))
        self.log_info()
        return LogResult(self.plan, dict(self.rows), self.notes, time.perf_counter() - started)

    # ---- static scene -------------------------------------------------------------------------------------------
    def log_static(self) -> None:
        cfg = self.config
        self.static(E.WORLD, rr.ViewCoordinates.RIGHT_HAND_Z_UP, rr.TransformAxes3D(cfg.base_axes_length_m))
        for name, model in self.prepared.cameras.items():
            operator = self.plan.is_operator_camera(name)
            # the operator's camera is drawn in its own space: its pose is not in the robot base frame
            pose = model.base_from_camera if model.base_from_camera is not None and not operator else np.eye(4)
            self.static(E.camera_entity(name, operator), rr.Transform3D(translation=pose[:3, 3],
                                                                        quaternion=_quat_xyzw(pose[None])[0]))
            k = np.array([[model.fx, 0.0, model.cx], [0.0, model.fy, model.cy], [0.0, 0.0, 1.0]])
            self.static(E.camera_image_entity(name, operator), rr.Pinhole(
                image_from_camera=k, resolution=[model.width, model.height], camera_xyz=rr.ViewCoordinates.RDF,
                image_plane_distance=cfg.frustum_image_plane_m, color=cfg.colors.frustum))
            if self.plan.has(E.pointcloud_entity(name)):
                self.static(E.pointcloud_entity(name), rr.Points3D.from_fields(radii=cfg.pointcloud_radius_m))
        if self.plan.has(E.TCP):
            self.static(E.TCP, rr.TransformAxes3D(cfg.tcp_axes_length_m))
        hand = self.prepared.hand
        for link in self.plan.hand_links:
            for command in (False, True):
                path = E.link_entity(link, command)
                if self.plan.has(path):
                    for archetype in self._link_geometry(hand, link, ghost=command):
                        self.static(path, archetype)
        for pad, (link, mount) in hand.pad_mounts.items():
            path = E.pad_entity(link, pad)
            if self.plan.has(path):
                self.static(path, rr.Transform3D(translation=mount[:3, 3], quaternion=_quat_xyzw(mount[None])[0]),
                            rr.Arrows3D.from_fields(colors=[cfg.colors.taxel_force], radii=cfg.taxel_arrow_radius_m))
        if self.plan.has(E.NET_FORCE):
            self.static(E.NET_FORCE, rr.Arrows3D.from_fields(colors=[cfg.colors.net_force],
                                                             radii=cfg.net_force_arrow_radius_m))
        if any(e.topic == schema.TOPIC_TACTILE for e in self.plan.temporal()):
            fmt = rr.components.ImageFormat(width=TAXEL_COLS, height=TAXEL_ROWS, color_model="RGB",
                                            channel_datatype="U8")
            for pad in PAD_NAMES:
                self.static(E.heatmap_entity(pad), rr.Image.from_fields(format=fmt, magnification_filter="Nearest"))
        if self.plan.has(E.OPERATOR_SKELETON):
            context = rr.AnnotationContext([rr.ClassDescription(
                info=rr.AnnotationInfo(id=OPERATOR_CLASS_ID, label="operator hand",
                                       color=cfg.colors.operator_skeleton),
                keypoint_connections=HAND_SKELETON)])
            self.static(E.OPERATOR, context)
            overlay = (E.operator_overlay_entity(self.plan.operator_camera) if self.plan.operator_camera
                       else E.OPERATOR_IMAGE_KEYPOINTS)
            self.static(overlay, context, rr.Points2D.from_fields(radii=cfg.keypoint_radius_px, show_labels=False))
            self.static(E.OPERATOR_SKELETON, rr.Points3D.from_fields(radii=cfg.keypoint_radius_m, show_labels=False))

    def _link_geometry(self, hand: HandView, link: str, ghost: bool) -> list:
        boxes, cylinders, spheres, meshes = [], [], [], 0
        for visual in hand.model.visuals.get(link, []):
            if visual.kind == "box":
                boxes.append(visual)
            elif visual.kind == "cylinder":
                cylinders.append(visual)
            elif visual.kind == "sphere":
                spheres.append(visual)
            else:
                meshes += 1
        if meshes and not ghost:
            self.notes.append(f"link {link}: {meshes} mesh visual(s) not drawn (the episode carries no mesh files)")
        ghost_color = self.config.colors.hand_command_ghost
        fill = "MajorWireframe" if ghost else "Solid"

        def colors(visuals):
            if ghost:
                return [ghost_color] * len(visuals)
            return [tuple(round(255 * c) for c in v.rgba) for v in visuals]

        def placement(visuals):
            origins = np.stack([v.origin for v in visuals])
            return origins[:, :3, 3], _quat_xyzw(origins)

        out = []
        if boxes:
            centers, quats = placement(boxes)
            out.append(rr.Boxes3D(half_sizes=[np.asarray(v.size) / 2 for v in boxes], centers=centers,
                                  quaternions=quats, colors=colors(boxes), fill_mode=fill))
        if cylinders:
            centers, quats = placement(cylinders)
            out.append(rr.Cylinders3D(lengths=[v.size[1] for v in cylinders], radii=[v.size[0] for v in cylinders],
                                      centers=centers, quaternions=quats, colors=colors(cylinders), fill_mode=fill))
        if spheres:
            centers, quats = placement(spheres)
            out.append(rr.Ellipsoids3D(half_sizes=[[v.size[0]] * 3 for v in spheres], centers=centers,
                                       quaternions=quats, colors=colors(spheres), fill_mode=fill))
        return out

    # ---- hand ---------------------------------------------------------------------------------------------------
    def _joint_matrix(self, messages) -> tuple[np.ndarray, list[str]]:
        names = self.prepared.joint_names or list(messages[0].names)
        if all(list(m.names) == names for m in messages):
            return np.array([m.position for m in messages], dtype=float).reshape(len(messages), len(names)), names
        return np.array([codec.joints_from_message(m, names) for m in messages]), names

    def log_hand(self, data, command: bool):
        """Link transforms (the animated model or its ghost) and the joint plots; returns (times, link poses)."""
        if data is None:
            return None
        ns, messages = data
        q, names = self._joint_matrix(messages)
        model = self.prepared.hand.model
        unknown = [j for j in model.moving_joints if j not in names]
        if unknown and not command:
            self.notes.append(f"/hand/state lacks joints {unknown} of the hand model: drawn at 0")
        poses = model.forward_kinematics(names, q)
        for link in self.plan.hand_links:
            path = E.link_entity(link, command)
            if self.plan.has(path):
                self.send(path, ns, rr.Transform3D.columns(translation=poses[link][:, :3, 3].astype(np.float32),
                                                           quaternion=_quat_xyzw(poses[link])))
        kind = "command" if command else "state"
        column = {n: i for i, n in enumerate(names)}
        for group, joints in self.plan.joint_groups.items():
            path = E.plot_entity("hand", group, kind)
            if self.plan.has(path):
                self.scalars(path, ns, q[:, [column[j] for j in joints]], [f"joint {j} {kind}" for j in joints])
        return ns, poses

    # ---- arm ----------------------------------------------------------------------------------------------------
    def log_arm(self, state, command) -> None:
        cfg = self.config
        if state is not None:
            ns, messages = state
            pose = np.array([m.tcp_pose for m in messages], dtype=float).reshape(len(ns), 7)
            self.send(E.TCP, ns, rr.Transform3D.columns(translation=pose[:, :3].astype(np.float32),
                                                        quaternion=pose[:, [4, 5, 6, 3]].astype(np.float32)))
            self.static(E.TCP_TRAJECTORY, rr.LineStrips3D([pose[:, :3]], colors=[cfg.colors.tcp_trajectory],
                                                          radii=cfg.trajectory_radius_m))
            self.scalars(E.plot_entity("arm", "tcp_position", "state"), ns, pose[:, :3],
                         ["tcp x state", "tcp y state", "tcp z state"])
            wrench = np.array([list(m.external_wrench) or [np.nan] * 6 for m in messages], dtype=float)
            self.scalars(E.plot_entity("arm", "wrench"), ns, wrench, ["fx", "fy", "fz", "tx", "ty", "tz"])
        if command is not None:
            ns, messages = command
            target = np.array([m.tcp_target for m in messages], dtype=float).reshape(len(ns), 7)
            self.static(E.TCP_COMMAND_TRAJECTORY, rr.LineStrips3D(
                [target[:, :3]], colors=[cfg.colors.tcp_command_trajectory], radii=cfg.trajectory_radius_m / 2))
            self.scalars(E.plot_entity("arm", "tcp_position", "command"), ns, target[:, :3],
                         ["tcp x command", "tcp y command", "tcp z command"])

    # ---- tactile ------------------------------------------------------------------------------------------------
    def _tactile_arrays(self, messages) -> tuple[np.ndarray, np.ndarray]:
        canonical = list(PAD_NAMES)
        n = len(messages)
        if all(list(m.pad_names) == canonical and len(m.forces) == NUM_PADS * TAXELS_PER_PAD * 3 for m in messages):
            forces = np.array([m.forces for m in messages], dtype=np.float32).reshape(n, NUM_PADS, TAXELS_PER_PAD, 3)
            valid = np.array([list(m.valid) if len(m.valid) == NUM_PADS else [True] * NUM_PADS for m in messages],
                             dtype=bool)
            return forces, valid
        pairs = [codec.tactile_from_message(m) for m in messages]
        return np.stack([p[0] for p in pairs]), np.stack([p[1] for p in pairs])

    def log_tactile(self, data, hand_state) -> None:
        if data is None:
            return
        cfg = self.config
        ns, messages = data
        forces, valid = self._tactile_arrays(messages)
        nan = ~np.isfinite(forces)
        clean = np.where(nan, 0.0, forces)
        clean[~valid] = 0.0
        n = len(ns)
        # heatmaps of the normal force
        lut = _ramp_lut(cfg.colors.heatmap_ramp)
        level = np.clip(clean[..., 2] / cfg.heatmap_full_scale_n, 0.0, 1.0)
        rgb = lut[(level * 255).astype(np.int64)]  # (n, pads, taxels, 3)
        rgb[nan.any(axis=-1)] = cfg.colors.heatmap_nan
        rgb[~valid] = cfg.colors.heatmap_invalid_pad
        for p, pad in enumerate(PAD_NAMES):
            pixels = np.ascontiguousarray(rgb[:, p, HEATMAP_PIXEL_TAXELS]).reshape(n, -1)
            self.send(E.heatmap_entity(pad), ns, rr.Image.columns(buffer=pixels))
        # per-taxel arrows in each pad frame: the force the object applies, ending at the taxel
        taxels = taxel_positions().astype(np.float32)
        applied = np.concatenate([clean[..., :2], -clean[..., 2:3]], axis=-1)  # (n, pads, taxels, 3) in pad frame
        vectors = applied * cfg.taxel_arrow_m_per_n
        for p, pad in enumerate(PAD_NAMES):
            link = self.plan.pads.get(pad)
            if link is None:
                continue
            v = vectors[:, p].reshape(-1, 3)
            origins = (taxels[None] - vectors[:, p]).reshape(-1, 3)
            columns = rr.Arrows3D.columns(vectors=v, origins=origins).partition([TAXELS_PER_PAD] * n)
            self.send(E.pad_entity(link, pad), ns, columns)
        normal = clean[..., 2].sum(axis=2)  # (n, pads)
        self.scalars(E.plot_entity("tactile", "pad_normal_force"), ns, normal, [f"{pad} normal N" for pad in PAD_NAMES])
        # the net force on the hand, in the hand base frame, at the normal-force-weighted contact centroid
        net = np.full((n, 3), np.nan)
        if hand_state is not None and self.plan.has(E.NET_FORCE):
            hand_ns, poses = hand_state
            index = np.clip(np.searchsorted(hand_ns, ns, side="right") - 1, 0, len(hand_ns) - 1)
            pad_list = [pad for pad in PAD_NAMES if pad in self.prepared.hand.pad_mounts]
            pad_index = [PAD_NAMES.index(pad) for pad in pad_list]
            pad_poses = np.stack([poses[self.prepared.hand.pad_mounts[pad][0]][index]
                                  @ self.prepared.hand.pad_mounts[pad][1] for pad in pad_list], axis=1)  # (n, k, 4, 4)
            R, t = pad_poses[..., :3, :3], pad_poses[..., :3, 3]
            force_base = (R @ applied[:, pad_index].sum(axis=2)[..., None])[..., 0]  # (n, k, 3)
            net = force_base.sum(axis=1)
            taxel_base = R @ taxels.T + t[..., None]  # (n, k, 3, taxels)
            weights = clean[:, pad_index][..., 2]  # (n, k, taxels)
            total = weights.sum(axis=(1, 2))
            weighted = (taxel_base * weights[:, :, None, :]).sum(axis=(1, 3)) / np.maximum(total, 1e-12)[:, None]
            centroid = np.where(total[:, None] > 0, weighted, t.mean(axis=1))
            vec = net * cfg.net_force_arrow_m_per_n
            self.send(E.NET_FORCE, ns, rr.Arrows3D.columns(vectors=vec.astype(np.float32),
                                                           origins=(centroid - vec).astype(np.float32)))
        else:
            net = applied.sum(axis=(1, 2))  # no hand pose: pad frames differ, so this is only a magnitude proxy
        self.scalars(E.plot_entity("tactile", "net_force"), ns, np.linalg.norm(net, axis=1)[:, None], ["|net force| N"])

    # ---- the rest -----------------------------------------------------------------------------------------------
    def log_action(self, data) -> None:
        if data is None:
            return
        ns, messages = data
        width = max(len(m.values) for m in messages)
        values = np.full((len(ns), width), np.nan)
        for i, m in enumerate(messages):
            values[i, :len(m.values)] = m.values
        if messages[0].layout and messages[0].layout != schema.ACTION_LAYOUT:
            self.notes.append(f"/action layout {messages[0].layout!r} is not {schema.ACTION_LAYOUT!r}; plotted as if")
        parts = {"tcp_xyz": (0, 3, ["x", "y", "z"]), "tcp_rot6d": (3, 9, [f"r{k}" for k in range(6)]),
                 "hand_joints": (9, 25, [f"joint {k}" for k in range(16)])}
        for part, (lo, hi, names) in parts.items():
            block = values[:, lo:hi]
            if block.shape[1] < hi - lo:
                block = np.pad(block, ((0, 0), (0, hi - lo - block.shape[1])), constant_values=np.nan)
            self.scalars(E.plot_entity("action", part), ns, block, [f"action {n}" for n in names])

    def log_operator(self, data) -> None:
        if data is None:
            return
        ns, messages = data

        def keypoints(field: str, dims: int, path: str, archetype) -> None:
            """One row per message: the 21 keypoints when tracked, an empty batch (nothing drawn) when not."""
            rows = [np.asarray(getattr(m, field), np.float32).reshape(-1, dims) if m.tracked else None
                    for m in messages]
            rows = [r if r is not None and len(r) == NUM_KEYPOINTS else None for r in rows]
            kept = [r for r in rows if r is not None]
            positions = np.concatenate(kept) if kept else np.zeros((0, dims), np.float32)
            ids = np.tile(np.arange(NUM_KEYPOINTS), len(kept))
            columns = archetype.columns(positions=positions, keypoint_ids=ids,
                                        class_ids=np.full(len(ids), OPERATOR_CLASS_ID, np.uint16))
            self.send(path, ns, columns.partition([NUM_KEYPOINTS if r is not None else 0 for r in rows]))

        keypoints("keypoints_3d", 3, E.OPERATOR_SKELETON, rr.Points3D)
        overlay = (E.operator_overlay_entity(self.plan.operator_camera) if self.plan.operator_camera
                   else E.OPERATOR_IMAGE_KEYPOINTS)
        keypoints("keypoints_2d", 2, overlay, rr.Points2D)
        score = np.array([[m.score, 1.0 if m.tracked else 0.0] for m in messages], dtype=float)
        self.scalars(E.plot_entity("operator", "score"), ns, score, ["tracker score", "tracked"])

    def log_recorder(self, data) -> None:
        if data is None:
            return
        ns, messages = data
        topics: list[str] = []
        for m in messages:
            for stream in m.streams:
                if stream.topic not in topics:
                    topics.append(stream.topic)
        column = {t: i for i, t in enumerate(topics)}
        rate, dropped, depth = (np.full((len(ns), len(topics)), np.nan) for _ in range(3))
        for i, m in enumerate(messages):
            for stream in m.streams:
                j = column[stream.topic]
                rate[i, j] = stream.rate_hz
                dropped[i, j] = stream.dropped + stream.device_dropped
                depth[i, j] = stream.queue_depth
        self.scalars(E.plot_entity("recorder", "rate_hz"), ns, rate, [f"{t} Hz" for t in topics])
        self.scalars(E.plot_entity("recorder", "dropped"), ns, dropped, [f"{t} dropped" for t in topics])
        self.scalars(E.plot_entity("recorder", "queue_depth"), ns, depth, [f"{t} queue" for t in topics])

    def log_policy(self, data) -> None:
        if data is None:
            return
        ns, messages = data
        labels = list(messages[0].labels) or [f"weight {k}" for k in range(len(messages[0].weights))]
        weights = np.full((len(ns), len(labels)), np.nan)
        for i, m in enumerate(messages):
            k = min(len(m.weights), len(labels))
            weights[i, :k] = list(m.weights)[:k]
        self.scalars(E.plot_entity("policy", "attention"), ns, weights, [f"attention {label}" for label in labels])
        force = np.array([[np.linalg.norm(m.observed_force) if len(m.observed_force) else np.nan,
                           np.linalg.norm(m.predicted_force) if len(m.predicted_force) else np.nan]
                          for m in messages], dtype=float)
        self.scalars(E.plot_entity("policy", "force"), ns, force, ["|observed force|", "|predicted force|"])

    def log_retarget(self, data) -> None:
        if data is None:
            return
        ns, messages = data
        values = np.array([[m.cost, 1.0 if m.tracking_lost else 0.0] for m in messages], dtype=float)
        self.scalars(E.plot_entity("retarget", "cost"), ns, values, ["retarget cost", "tracking lost"])

    def log_info(self) -> None:
        episode, info = self.episode, self.episode.info
        topics = episode.topics()
        lines = [f"# {episode.path.name}", "",
                 (f"- **task** {info.task} — **operator** {info.operator} — **rig** {info.rig} — "
                  f"**hand** {info.hand_side}"),
                 f"- **duration** {episode.duration_s:.2f} s — **episode id** `{info.episode_id}`",
                 f"- **schema** v{info.schema_version}, software {info.software_version}",
                 f"- **hand model** {self.prepared.hand.source}"]
        if episode.trim_s is not None:
            lines.append(f"- **trim** {episode.trim_s[0]} s .. {episode.trim_s[1]} s (curation index)")
        if episode.end_record is None:
            lines.append("- **no clean end record** (a repaired recording?)")
        lines += ["", "| topic | messages | rate Hz |", "|---|---:|---:|"]
        lines += [f"| `{t}` | {i.count} | {i.rate_hz:.1f} |" for t, i in sorted(topics.items())]
        if self.notes:
            lines += ["", "## Notes", *[f"- {note}" for note in self.notes]]
        self.static(E.INFO, rr.TextDocument("\n".join(lines), media_type=rr.MediaType.MARKDOWN))


def log_episode(episode: Episode, recording: rr.RecordingStream, config: ViewConfig = ViewConfig(),
                prepared: PreparedEpisode | None = None) -> LogResult:
    """Log `episode` (honouring its trim window) into `recording`."""
    return EpisodeLogger(prepared or prepare(episode), recording, config).run()

