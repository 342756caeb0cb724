"""The viewer's part in a live recording session: operator labels into the curation index, and `LiveView`, the session
shown in Rerun while it records, with the same entities and blueprint as `adaptac-collect view`.

`register` is called when the CLI loads its commands; it installs both into `adaptac_collect.session.hooks`, so a
session reaches them without `adaptac_collect` importing the viewer.

The live view is a recorder tap: the recorder offers it every message it has written, and `offer` only appends to a
bounded queue (a full queue drops the view's copy, counted; the recording loses nothing). Camera colour is thinned to
`camera_rate_hz` and the 100 Hz streams to `stream_rate_hz` when offered, before they cost anything. A feeder thread
passes what queued up, serialized, through a pipe to the view's own process, which turns it into Rerun column batches
every `flush_interval_s` with the viewer's own logging functions (`viewer.topic_logs`, `viewer.scene_log`) and the
plan/blueprint of `view`.

Why a process of its own: every Python thread of the recorder's process shares one GIL, and the recorder's device
loops (SCHED_FIFO) stamp each sample only once they hold it. In the recorder's process the view ran ~25 ms of Python
and Rerun calls per 0.25 s flush with the GIL held, and Rerun's file-writer thread takes the GIL too; whenever such a
holder lost its core to another thread, the woken device loops waited for the GIL until it got a core back (the
kernel's scheduler trace shows it; stalls of 11-34 ms on an idle 2-core machine, BENCHMARKS.md "Recorder with the
live view on"). In its own process, at background priority, the view has its own GIL; the recorder's process only
serializes and writes to a pipe, and a view that cannot keep up fills the pipe and its queue and drops its own copies.
"""

from __future__ import annotations

import importlib
import multiprocessing
import os
import queue
import threading
import time
from collections import defaultdict
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from adaptac_collect.contract import schema

# Imported by the view's process before it reports ready, so its first episode starts without them.
_VIEW_MODULES = ("rerun", "viewer.blueprint", "viewer.camera_stream", "viewer.entities", "viewer.episode_log",
                 "viewer.hand", "viewer.prepare", "viewer.scene_log", "viewer.topic_logs")
LIVE_MODES = ("native", "web")  # --view; "save:DIR" writes one .rrd per episode (tests, benchmarks)
_BEGIN, _END, _CLOSE, _MESSAGE = "begin", "end", "close", "message"
# What the view's process sends back: a line to show the operator, an error, its figures when it ends.
_READY, _ANNOUNCE, _ERROR, _DONE = "ready", "announce", "error", "done"
# What the live view draws (besides camera colour), and which of those come too fast for a person to need them all.
SHOWN_TOPICS = frozenset((schema.TOPIC_HAND_STATE, schema.TOPIC_HAND_COMMAND, schema.TOPIC_ARM_STATE,
                          schema.TOPIC_ARM_COMMAND, schema.TOPIC_TACTILE, schema.TOPIC_ACTION,
                          schema.TOPIC_OPERATOR_HAND, schema.TOPIC_RECORDER_STATS, schema.TOPIC_POLICY_ATTENTION,
                          schema.TOPIC_RETARGET_DIAGNOSTICS))
FAST_TOPICS = frozenset((schema.TOPIC_HAND_STATE, schema.TOPIC_ARM_STATE, schema.TOPIC_TACTILE))


class LiveViewError(RuntimeError):
    """The live view stopped (its process failed or could not start); the recording goes on without it."""


def label_in_index(dataset_root: Path, episode_path: Path, label: str) -> None:
    """Store the operator's label for a just-recorded episode in the dataset's curation index (created if absent)."""
    from viewer.index import CurationIndex

    with CurationIndex(dataset_root) as index:
        index.label(episode_path, label)


@dataclass(frozen=True)
class LiveViewConfig:
    queue_messages: int = 4000  # messages waiting for the feeder thread; beyond, the view drops (and counts) its copy
    # The view sends what queued up this often, as Rerun columns: every send has a fixed cost (measured: the view
    # took 0.13-0.17 cores at 0.1 s, 0.09 at 0.5 s with the recorder benchmark's streams).
    flush_interval_s: float = 0.25
    camera_rate_hz: float = 10.0  # colour images shown per camera per second (a person watching needs no more)
    stream_rate_hz: float = 30.0  # at most this many samples per second of the 100 Hz streams (tactile, hand, arm)
    niceness: int = 10  # the feeder thread, in the recorder's process, yields to the device loops
    # The view's process, and every thread Rerun starts in it, runs at the lowest priority: a seventh of the weight
    # of the recorder's niced encoders and writer, so it rarely takes a core from them while they hold the GIL (a
    # starved view fills its pipe and queue and drops its own copies), yet is never starved outright (it still
    # drains what queued up when the session closes).
    process_niceness: int = 19
    start_timeout_s: float = 60.0  # the view's process imports rerun and sets up its sink before recording starts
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


class _ViewProcess:
    """The view's side, in its own process: items from the pipe, episodes sent to Rerun every flush interval."""

    def __init__(self, mode: str, config: LiveViewConfig, view_config, send):
        self.config, self.view_config, self.send = config, view_config, send
        self._sink = _Sink(mode, view_config, lambda line: send((_ANNOUNCE, line)))
        self.shown = 0  # messages sent to Rerun
        self.error: BaseException | None = None

    def run(self, receive, poll) -> None:
        episode: _EpisodeView | None = None
        next_flush = time.monotonic() + self.config.flush_interval_s
        while True:
            item = receive() if poll(max(0.0, next_flush - time.monotonic())) else None
            try:
                if item is not None and item[0] != _MESSAGE:  # an episode boundary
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
                    _, topic, type_index, data, log_time_ns = item
                    message = schema.message_types_for_topic(topic)[type_index]()
                    message.ParseFromString(data)
                    episode.add(topic, message, log_time_ns)
                if time.monotonic() >= next_flush:
                    if episode is not None:
                        episode.flush()
                    next_flush = time.monotonic() + self.config.flush_interval_s
            except Exception as exc:  # noqa: BLE001 - a broken view must never disturb the recording
                if self.error is None:
                    self.error = exc
                    self.send((_ERROR, repr(exc)))
                episode = None


def _view_process_main(mode: str, config: LiveViewConfig, view_config, items, replies) -> None:
    """The view's process: background priority first (Rerun's threads inherit it), then the viewer and the sink."""
    try:
        if hasattr(os, "sched_setscheduler"):  # a process started from a real-time thread would inherit its class
            os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
        os.setpriority(os.PRIO_PROCESS, 0, config.process_niceness)  # 0 = this (still the only) thread
    except OSError:
        pass
    try:
        import viewer.startup

        viewer.startup.pyarrow_without_pandas()  # the view's first flush need not import pandas
        for module in _VIEW_MODULES:
            importlib.import_module(module)
        view = _ViewProcess(mode, config, view_config, replies.send)
    except BaseException as exc:  # noqa: BLE001 - reported to the recording session, which goes on without a view
        replies.send((_ERROR, repr(exc)))
        return
    ready_cpu_s = time.process_time()
    replies.send((_READY, None))
    try:
        view.run(items.recv, items.poll)
        replies.send((_DONE, (view.shown, time.process_time() - ready_cpu_s)))
    except (EOFError, OSError):
        pass  # the recording's process went away: nothing left to show, nobody to tell


class LiveView:
    """A `MessageTap` (adaptac_collect.session.hooks) that shows each episode of a session live in Rerun."""

    def __init__(self, mode: str, config: LiveViewConfig = LiveViewConfig(), view_config=None, announce=print):
        from viewer.config import ViewConfig

        if not (mode in LIVE_MODES or mode.startswith("save:")):
            raise ValueError(f"live view mode must be one of {LIVE_MODES} or save:DIR, got {mode!r}")
        self.config = config
        self.view_config = view_config or ViewConfig()
        self.announce = announce
        self._queue: queue.Queue = queue.Queue(maxsize=config.queue_messages)
        self._camera_period_ns = int(1e9 / config.camera_rate_hz)
        self._stream_period_ns = int(1e9 / config.stream_rate_hz)
        self._next_ns: dict[str, int] = {}
        self.dropped = 0  # messages the view could not take (its queue was full, or its process had stopped)
        self.thinned = 0  # camera images left out by `camera_rate_hz`
        self.shown = 0  # messages sent to Rerun (known once the view is closed)
        self.cpu_s = 0.0  # the view process's CPU time after its start-up, Rerun's threads included (known once closed)
        self.error: BaseException | None = None
        # "spawn": a fresh interpreter; forking a process whose threads hold locks can deadlock the child.
        context = multiprocessing.get_context("spawn")
        child_items, self._items = context.Pipe(duplex=False)  # (receiving end, sending end)
        self._replies, child_replies = context.Pipe(duplex=False)
        self.process = context.Process(target=_view_process_main, name="live-view", daemon=True,
                                       args=(mode, config, self.view_config, child_items, child_replies))
        self.process.start()
        child_items.close()  # the child's ends: closed here, so either side sees the other one go
        child_replies.close()
        if not self._replies.poll(config.start_timeout_s):
            self.process.kill()
            raise LiveViewError(f"the live view's process did not start within {config.start_timeout_s} s")
        try:
            kind, payload = self._replies.recv()
        except EOFError:
            self.process.join(config.close_timeout_s)
            kind, payload = _ERROR, f"its process ended while starting (exit code {self.process.exitcode})"
        if kind != _READY:
            self.process.join(config.close_timeout_s)
            raise LiveViewError(f"the live view could not start: {payload}")
        self._done = threading.Event()
        self._reader = threading.Thread(target=self._read_replies, name="live-view-replies", daemon=True)
        self._reader.start()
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

    def offer(self, topic: str, message, data: bytes, log_time_ns: int) -> None:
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
            self._queue.put_nowait((topic, message, data, log_time_ns))
        except queue.Full:
            self.dropped += 1

    def end_episode(self) -> None:
        self._control((_END, None))

    def close(self) -> None:
        self._control((_CLOSE, None))
        self._thread.join(timeout=self.config.close_timeout_s)
        self._done.wait(self.config.close_timeout_s)
        self.process.join(timeout=self.config.close_timeout_s)
        if self.process.is_alive():
            self.process.kill()
        if self.dropped or self.thinned:
            self.announce(f"live view: showed {self.shown} messages; dropped {self.dropped} it could not keep up "
                          f"with, thinned {self.thinned} (the recording has them all)")

    def _control(self, item) -> None:
        """Episode boundaries must arrive: they wait for room (the feeder thread empties the queue)."""
        try:
            self._queue.put(item, timeout=self.config.close_timeout_s)
        except queue.Full:
            self.dropped += 1

    # ---- the feeder thread and the replies, in the recorder's process --------------------------------------------
    def _run(self) -> None:
        """Queue -> pipe. The messages go as the recorder serialized them for the episode (nothing is serialized
        twice); the pipe's write releases the GIL, and blocks while the view's process is behind (then the queue
        fills)."""
        try:
            os.setpriority(os.PRIO_PROCESS, threading.get_native_id(), self.config.niceness)
        except (AttributeError, OSError, PermissionError):
            pass
        while True:
            item = self._queue.get()
            if len(item) == 4:
                topic, message, data, log_time_ns = item
                # By descriptor, not by class: the recorder may hand over a contract.wire.WireMessage (raw depth),
                # whose data is a buffer, not bytes, and pickles only as bytes.
                type_index = next(i for i, t in enumerate(schema.message_types_for_topic(topic))
                                  if t.DESCRIPTOR is message.DESCRIPTOR)
                item = (_MESSAGE, topic, type_index, data if isinstance(data, bytes) else bytes(data), log_time_ns)
            try:
                self._items.send(item)
            except OSError:  # the view's process has gone: what is left is dropped
                if item[0] == _MESSAGE:
                    self.dropped += 1
                if self.error is None:
                    self.error = LiveViewError("the live view's process stopped")
            if item[0] == _CLOSE:
                self._items.close()
                return

    def _read_replies(self) -> None:
        try:
            while True:
                kind, payload = self._replies.recv()
                if kind == _ANNOUNCE:
                    self.announce(payload)
                elif kind == _ERROR:
                    if self.error is None:
                        self.error = LiveViewError(payload)
                        self.announce(f"live view stopped: {payload} (the recording goes on)")
                elif kind == _DONE:
                    self.shown, self.cpu_s = payload
                    return
        except (EOFError, OSError):
            if self.error is None:
                self.error = LiveViewError("the live view's process ended without closing")
        finally:
            self._done.set()


class _EpisodeView:
    """One episode's Rerun recording: the plan grows with the topics seen, batches go out as columns."""

    def __init__(self, view: _ViewProcess, path: Path, info, calibration: dict, hand_model_urdf: str | None,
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
