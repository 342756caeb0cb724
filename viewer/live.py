"""The viewer's part in a live recording session: operator labels into the curation index, and `LiveView`, the session
shown in Rerun while it records, with the same entities and blueprint as `adaptac-collect view`.

`register` is called when the CLI loads its commands; it installs both into `adaptac_collect.session.hooks`, so a
session reaches them without `adaptac_collect` importing the viewer.

The live view is a recorder tap: the recorder offers it every message it has written, and `offer` only appends to a
bounded queue (a full queue drops the view's copy, counted; the recording loses nothing). A thread of its own, at
background priority, turns what queued up into Rerun column batches every `flush_interval_s`, with the viewer's own
logging functions (`viewer.topic_logs`, `viewer.scene_log`) and the plan/blueprint of `view`. Camera colour is
thinned to `camera_rate_hz` and the 100 Hz streams to `stream_rate_hz` when offered, before they cost anything.
"""

from __future__ import annotations

import importlib
import os
import queue
import threading
import time
from collections import defaultdict
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from adaptac_collect.contract import schema

_VIEW_THREAD_MODULES = ("rerun", "viewer.blueprint", "viewer.camera_stream", "viewer.entities", "viewer.episode_log",
                        "viewer.hand", "viewer.prepare", "viewer.scene_log", "viewer.topic_logs")
LIVE_MODES = ("native", "web")  # --view; "save:DIR" writes one .rrd per episode (tests, benchmarks)
_BEGIN, _END, _CLOSE = "begin", "end", "close"
# What the live view draws (besides camera colour), and which of those come too fast for a person to need them all.
SHOWN_TOPICS = frozenset((schema.TOPIC_HAND_STATE, schema.TOPIC_HAND_COMMAND, schema.TOPIC_ARM_STATE,
                          schema.TOPIC_ARM_COMMAND, schema.TOPIC_TACTILE, schema.TOPIC_ACTION,
                          schema.TOPIC_OPERATOR_HAND, schema.TOPIC_RECORDER_STATS, schema.TOPIC_POLICY_ATTENTION,
                          schema.TOPIC_RETARGET_DIAGNOSTICS))
FAST_TOPICS = frozenset((schema.TOPIC_HAND_STATE, schema.TOPIC_ARM_STATE, schema.TOPIC_TACTILE))


def label_in_index(dataset_root: Path, episode_path: Path, label: str) -> None:
    """Store the operator's label for a just-recorded episode in the dataset's curation index (created if absent)."""
    from viewer.index import CurationIndex

    with CurationIndex(dataset_root) as index:
        index.label(episode_path, label)


@dataclass(frozen=True)
class LiveViewConfig:
    queue_messages: int = 4000  # messages waiting for the view thread; beyond, the view drops (and counts) its copy
    # The view sends what queued up this often, as Rerun columns: every send has a fixed cost (measured: the view
    # thread took 0.13-0.17 cores at 0.1 s, 0.09 at 0.5 s with the recorder benchmark's streams).
    flush_interval_s: float = 0.25
    camera_rate_hz: float = 10.0  # colour images shown per camera per second (a person watching needs no more)
    stream_rate_hz: float = 30.0  # at most this many samples per second of the 100 Hz streams (tactile, hand, arm)
    niceness: int = 10  # the view thread yields to the recorder's device loops
    close_timeout_s: float = 10.0


@dataclass
class _TopicInfo:
    count: int = 1  # what `plan_entities` reads: the topic has messages


@dataclass
class _LiveEpisode:
    """What the viewer's episode preparation reads from an episode, for one that is still being recorded."""

    path: Path
    info: schema.EpisodeInfo
    calibration: dict
    hand_model_urdf: str | None
    start_ns: int
    duration_s: float = 0.0
    trim_s: tuple | None = None
    end_record: dict | None = None
    topic_infos: dict = field(default_factory=dict)

    def topics(self) -> dict:
        return self.topic_infos

    def messages(self, *_args, **_kwargs):
        return iter(())  # nothing is read back: the calibration records carry the camera models


class _Sink:
    """Where the episodes' recordings go: a spawned native viewer, the web viewer, or .rrd files."""

    def __init__(self, mode: str, view_config, announce):
        if not (mode in LIVE_MODES or mode.startswith("save:")):
            raise ValueError(f"live view mode must be one of {LIVE_MODES} or save:DIR, got {mode!r}")
        self.mode, self.view_config, self.announce = mode, view_config, announce
        self.url: str | None = None
        self.recordings = []  # Rerun shuts a recording's server down when it is garbage-collected: keep them

    def attach(self, recording, blueprint, episode: _LiveEpisode) -> None:
        import rerun as rr

        from viewer.view import ViewError, has_display, rerun_executable

        cfg = self.view_config
        self.recordings.append(recording)
        if self.mode.startswith("save:"):
            folder = Path(self.mode[len("save:"):])
            folder.mkdir(parents=True, exist_ok=True)
            recording.save(folder / f"{episode.path.name.removesuffix('.mcap')}.rrd", default_blueprint=blueprint)
        elif self.url is not None:
            recording.connect_grpc(self.url, default_blueprint=blueprint)
        elif self.mode == "native":
            executable = rerun_executable()
            if executable is None or not has_display():
                raise ViewError("--view needs the Rerun viewer and a display (DISPLAY/WAYLAND_DISPLAY); over SSH use "
                                "--view web and open the printed address")
            rr.spawn(port=cfg.grpc_port, default_blueprint=blueprint, executable_path=executable, recording=recording)
            self.url = f"rerun+http://127.0.0.1:{cfg.grpc_port}/proxy"
        else:
            self.url = recording.serve_grpc(grpc_port=cfg.grpc_port, default_blueprint=blueprint,
                                            server_memory_limit=cfg.server_memory_limit)
            rr.serve_web_viewer(web_port=cfg.web_port, open_browser=False, connect_to=self.url)
            import urllib.parse

            self.announce(f"live view: http://localhost:{cfg.web_port}/?url={urllib.parse.quote(self.url, safe='')}")


def _warm_up_rerun() -> None:
    """Build and log, once, every kind of Rerun data the view thread sends, into a recording that goes nowhere.

    The first conversion of each kind runs lazy imports and one-time set-up inside rerun and pyarrow (pyarrow's
    first numpy conversion imports pandas: 0.3-0.9 s on 2 cores, all of it holding the GIL). Done here, on the
    caller's thread before recording starts, none of it lands in the view thread's first flush, which otherwise
    stalled the recorder's device loops by 40-90 ms (BENCHMARKS.md, "Recorder with the live view on")."""
    import rerun as rr

    rec = rr.RecordingStream(application_id="adaptac-warm-up")
    sink = rec.memory_recording()  # keeps the data in this process: nothing is spawned, served or written
    ns = np.array([0, 1_000_000], dtype=np.int64)
    times = [rr.TimeColumn("t", timestamp=ns.astype("datetime64[ns]")),
             rr.TimeColumn("d", duration=ns.astype("timedelta64[ns]"))]
    xyz, quat = np.zeros((2, 3), np.float32), np.tile(np.array([0, 0, 0, 1], np.float32), (2, 1))
    for archetype in (rr.ViewCoordinates.RIGHT_HAND_Z_UP, rr.TransformAxes3D(0.1),
                      rr.Transform3D(translation=xyz[0], quaternion=quat[0]),
                      rr.Pinhole(image_from_camera=np.eye(3), resolution=[2, 2], camera_xyz=rr.ViewCoordinates.RDF),
                      rr.Boxes3D(half_sizes=xyz + 1, centers=xyz, quaternions=quat, colors=[(1, 2, 3)] * 2),
                      rr.Cylinders3D(lengths=[1.0], radii=[1.0], centers=xyz[:1], quaternions=quat[:1]),
                      rr.Ellipsoids3D(half_sizes=xyz[:1] + 1, centers=xyz[:1], quaternions=quat[:1]),
                      rr.Arrows3D.from_fields(colors=[(1, 2, 3)], radii=0.01), rr.Points3D.from_fields(radii=0.01),
                      rr.Points2D.from_fields(radii=1.0, show_labels=False), rr.SeriesLines(names=["a"]),
                      rr.EncodedImage.from_fields(media_type="image/jpeg"), rr.TextDocument("warm-up"),
                      rr.LineStrips3D([xyz]),
                      rr.AnnotationContext([rr.ClassDescription(info=rr.AnnotationInfo(id=0, label="a"),
                                                                keypoint_connections=[(0, 1)])])):
        rec.log("warm_up", archetype, static=True)
    for columns in (rr.Transform3D.columns(translation=xyz, quaternion=quat),
                    rr.Scalars.columns(scalars=np.zeros((2, 2))),
                    rr.Image.columns(buffer=np.zeros((2, 12), np.uint8)),
                    rr.Arrows3D.columns(vectors=xyz, origins=xyz).partition([1, 1]),
                    rr.Points3D.columns(positions=xyz).partition([1, 1]),
                    rr.Points2D.columns(positions=xyz[:, :2]).partition([1, 1]),
                    rr.EncodedImage.columns(blob=[b"\xff", b"\xff"])):
        rec.send_columns("warm_up", times, columns)
    rec.flush()
    sink.drain_as_bytes()  # taken and dropped here: a sink dropped with data in it warns


class LiveView:
    """A `MessageTap` (adaptac_collect.session.hooks) that shows each episode of a session live in Rerun."""

    def __init__(self, mode: str, config: LiveViewConfig = LiveViewConfig(), view_config=None, announce=print):
        from viewer.config import ViewConfig

        # Import, here on the caller's thread before recording starts, every module the view thread will use:
        # an import on the view thread mid-recording holds the GIL in long C calls (unmarshalling, module set-up)
        # and delays the recorder's device loops' stamps (a 50-70 ms stall at the first flush, BENCHMARKS.md).
        for module in _VIEW_THREAD_MODULES:
            importlib.import_module(module)
        _warm_up_rerun()

        self.config = config
        self.view_config = view_config or ViewConfig()
        self._sink = _Sink(mode, self.view_config, announce)
        self.announce = announce
        self._queue: queue.Queue = queue.Queue(maxsize=config.queue_messages)
        self._camera_period_ns = int(1e9 / config.camera_rate_hz)
        self._stream_period_ns = int(1e9 / config.stream_rate_hz)
        self._next_ns: dict[str, int] = {}
        self.dropped = 0  # messages the view could not take (its queue was full)
        self.thinned = 0  # camera images left out by `camera_rate_hz`
        self.shown = 0  # messages sent to Rerun
        self.thread_cpu_s = 0.0  # the view thread's CPU time (Rerun's own encoder threads not included)
        self.error: BaseException | None = None
        self._thread = threading.Thread(target=self._run, name="live-view", daemon=True)
        self._thread.start()

    @classmethod
    def open(cls, mode: str) -> LiveView:
        """For `--view`: a native viewer needs the `rerun` executable and a display, checked before recording."""
        from adaptac_collect.errors import UsageError
        from viewer.view import has_display, rerun_executable

        if mode == "native" and (rerun_executable() is None or not has_display()):
            raise UsageError("--view needs the Rerun viewer (pip install rerun-sdk) and a display (DISPLAY / "
                             "WAYLAND_DISPLAY unset here); over SSH use --view web and open the printed address")
        return cls(mode)

    # ---- the tap (called on the recorder's writer thread: never blocks) -----------------------------------------
    def begin_episode(self, episode_path, info, calibration, hand_model_urdf, joint_names) -> None:
        self._next_ns.clear()
        self._control((_BEGIN, (Path(episode_path), info, dict(calibration), hand_model_urdf, tuple(joint_names))))

    def offer(self, topic: str, message, log_time_ns: int) -> None:
        if topic.startswith("/camera/"):
            if not topic.endswith("/color"):
                if topic.endswith("/depth"):
                    self.thinned += 1  # depth is not shown live (the point cloud is the costliest part of a view)
                return  # calibrations: the episode's calibration record has them
            period = self._camera_period_ns
        elif topic in SHOWN_TOPICS:
            period = self._stream_period_ns if topic in FAST_TOPICS else 0
        else:
            return  # /tf and the like: the live view draws nothing from them
        if period:
            if log_time_ns < self._next_ns.get(topic, 0):
                self.thinned += 1
                return
            self._next_ns[topic] = log_time_ns + period
        try:
            self._queue.put_nowait((topic, message, log_time_ns))
        except queue.Full:
            self.dropped += 1

    def end_episode(self) -> None:
        self._control((_END, None))

    def close(self) -> None:
        self._control((_CLOSE, None))
        self._thread.join(timeout=self.config.close_timeout_s)
        if self.dropped or self.thinned:
            self.announce(f"live view: showed {self.shown} messages; dropped {self.dropped} it could not keep up "
                          f"with, thinned {self.thinned} (the recording has them all)")

    def _control(self, item) -> None:
        """Episode boundaries must arrive: they wait for room (the view thread empties the queue)."""
        try:
            self._queue.put(item, timeout=self.config.close_timeout_s)
        except queue.Full:
            self.dropped += 1

    # ---- the view thread ------------------------------------------------------------------------------------------
    def _run(self) -> None:
        try:
            os.setpriority(os.PRIO_PROCESS, threading.get_native_id(), self.config.niceness)
        except (AttributeError, OSError, PermissionError):
            pass
        try:
            self._loop()
        finally:
            self.thread_cpu_s = time.thread_time()

    def _loop(self) -> None:
        episode: _EpisodeView | None = None
        next_flush = time.monotonic() + self.config.flush_interval_s
        while True:
            try:
                item = self._queue.get(timeout=max(0.0, next_flush - time.monotonic()))
            except queue.Empty:
                item = None
            try:
                if item is not None and len(item) == 2:  # an episode boundary (messages are 3-tuples)
                    kind, payload = item
                    if episode is not None:
                        episode.flush()
                        episode.finish()
                        episode = None
                    if kind == _CLOSE:
                        return
                    if kind == _BEGIN:
                        episode = _EpisodeView(self, *payload)
                    continue
                if item is not None and episode is not None:
                    episode.add(*item)
                if time.monotonic() >= next_flush:
                    if episode is not None:
                        episode.flush()
                    next_flush = time.monotonic() + self.config.flush_interval_s
            except Exception as exc:  # noqa: BLE001 - a broken view must never disturb the recording
                if self.error is None:
                    self.error = exc
                    self.announce(f"live view stopped: {exc!r} (the recording goes on)")
                episode = None


class _EpisodeView:
    """One episode's Rerun recording: the plan grows with the topics seen, batches go out as columns."""

    def __init__(self, view: LiveView, path: Path, info, calibration: dict, hand_model_urdf: str | None,
                 joint_names: tuple[str, ...]):
        import rerun as rr

        from viewer.episode_log import EpisodeLogger
        from viewer.hand import hand_for_episode
        from viewer.prepare import PreparedEpisode, _camera_model

        self.view = view
        self.episode = _LiveEpisode(path, info, calibration, hand_model_urdf, int(info.start_time_ns))
        notes: list[str] = []
        hand = hand_for_episode(self.episode)
        cameras = {}
        for key in calibration:
            if key.startswith("camera/"):
                model = _camera_model(self.episode, key.split("/", 1)[1], notes)
                if model is not None:
                    cameras[model.name] = model
        self.operator_camera = "operator" if "operator" in cameras else ""
        self.prepared = PreparedEpisode(self.episode, None, hand, cameras, list(joint_names), notes)
        self.recording = rr.RecordingStream(application_id="adaptac", recording_id=info.episode_id)
        self.logger = EpisodeLogger.__new__(EpisodeLogger)  # its sending helpers, on a live episode
        self.logger.prepared, self.logger.episode, self.logger.rec = self.prepared, self.episode, self.recording
        self.logger.config = view.view_config
        self.logger.rows, self.logger.notes = defaultdict(int), notes
        self.logger.start_ns = self.episode.start_ns
        self.batches: dict[str, tuple[list[int], list]] = defaultdict(lambda: ([], []))
        self.media_types: dict[str, str] = {}
        self._replan(set())
        view._sink.attach(self.recording, self.blueprint, self.episode)

    def _replan(self, topics: set[str]) -> None:
        """The entity plan (and blueprint, and static scene) for the topics seen so far."""
        from viewer import entities as E
        from viewer.blueprint import build_blueprint
        from viewer.scene_log import log_static

        self.episode.topic_infos = {t: _TopicInfo() for t in topics}
        pads = {pad: link for pad, (link, _) in self.prepared.hand.pad_mounts.items()}
        plan = E.plan_entities(self.episode.topic_infos, list(self.prepared.cameras), list(self.prepared.hand.model.links),
                               pads, self.prepared.joint_names, self.operator_camera)
        self.prepared.plan = self.logger.plan = plan
        self.topics = set(topics)
        log_static(self.logger)
        self.blueprint = build_blueprint(plan, self.view.view_config, self.prepared.eye)

    def add(self, topic: str, message, log_time_ns: int) -> None:
        times, messages = self.batches[topic]
        times.append(log_time_ns)
        messages.append(message)

    def flush(self) -> None:
        from viewer import topic_logs

        if not self.batches:
            return
        batches, self.batches = self.batches, defaultdict(lambda: ([], []))
        new = set(batches) - self.topics
        if new:  # a topic seen for the first time: its entities join the plan and the layout
            self._replan(self.topics | new)
            self.recording.send_blueprint(self.blueprint, make_active=True)
        data = {t: (np.asarray(times, dtype=np.int64), messages) for t, (times, messages) in batches.items()}
        for topic, (ns, messages) in data.items():
            if topic.startswith("/camera/") and topic.endswith("/color"):
                self._images(topic, ns, messages)
        hand_state = topic_logs.log_hand(self.logger, data.get(schema.TOPIC_HAND_STATE), command=False)
        topic_logs.log_hand(self.logger, data.get(schema.TOPIC_HAND_COMMAND), command=True)
        topic_logs.log_arm(self.logger, data.get(schema.TOPIC_ARM_STATE), data.get(schema.TOPIC_ARM_COMMAND))
        topic_logs.log_tactile(self.logger, data.get(schema.TOPIC_TACTILE), hand_state)
        topic_logs.log_action(self.logger, data.get(schema.TOPIC_ACTION))
        topic_logs.log_operator(self.logger, data.get(schema.TOPIC_OPERATOR_HAND))
        topic_logs.log_recorder(self.logger, data.get(schema.TOPIC_RECORDER_STATS))
        topic_logs.log_policy(self.logger, data.get(schema.TOPIC_POLICY_ATTENTION))
        topic_logs.log_retarget(self.logger, data.get(schema.TOPIC_RETARGET_DIAGNOSTICS))
        self.view.shown += sum(len(ns) for ns, _ in data.values())

    def _images(self, topic: str, ns: np.ndarray, messages: list) -> None:
        import rerun as rr

        from viewer import entities as E
        from viewer.camera_stream import MEDIA_TYPES

        name = topic.split("/")[2]
        path = E.color_entity(name, name == self.operator_camera)
        if path not in self.media_types:
            fmt = messages[0].format.lower()
            self.media_types[path] = MEDIA_TYPES.get(fmt, f"image/{fmt}")
            self.logger.static(path, rr.EncodedImage.from_fields(media_type=self.media_types[path]))
        self.logger.send(path, ns, rr.EncodedImage.columns(blob=[m.data for m in messages]))

    def finish(self) -> None:
        self.recording.flush(timeout_sec=self.view.view_config.live_flush_timeout_s)
        if self.view._sink.mode.startswith("save:"):
            self.recording.disconnect()


def open_live_view(mode: str) -> LiveView:
    return LiveView.open(mode)


def register(_sub) -> None:
    """No sub-command of its own: plugs the labeller and the live view into recording sessions."""
    from adaptac_collect.session.hooks import HOOKS

    HOOKS.label_episode = label_in_index
    HOOKS.open_live_view = open_live_view
