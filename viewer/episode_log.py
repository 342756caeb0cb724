"""Logs one episode into a Rerun recording: one pass over the file, columnar sends (`send_columns`) per entity.

Camera frames are handled as they stream by (`viewer.camera_stream`) and sent in batches, so Rerun encodes them on
its own threads while this one keeps reading. Every other topic is small: it is collected raw, decoded in bulk and
sent as whole columns (`viewer.topic_logs`); the static scene is `viewer.scene_log`. What gets logged where is
`viewer.entities.plan_entities`, worked out up front by `viewer.prepare`; the blueprint and the tests use the same plan.
"""

from __future__ import annotations

import time
from collections import defaultdict
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass

import numpy as np
import rerun as rr

from adaptac_collect.contract import schema
from adaptac_collect.contract.reader import Episode
from viewer import entities as E
from viewer import topic_logs
from viewer.camera_stream import CameraStream
from viewer.config import ViewConfig
from viewer.prepare import CameraModel, PreparedEpisode, prepare
from viewer.read_ahead import read_ahead
from viewer.scene_log import log_static
from viewer.scene_log import quat_xyzw as _quat_xyzw

__all__ = ["CameraModel", "EpisodeLogger", "LogResult", "PreparedEpisode", "log_episode", "prepare", "_quat_xyzw"]


@dataclass
class LogResult:
    plan: E.EntityPlan
    rows: dict[str, int]  # entity -> temporal rows sent
    notes: list[str]
    seconds: float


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
        log_static(self)
        raw: dict[str, tuple[list[int], list[bytes]]] = defaultdict(lambda: ([], []))
        # Three threads share the work: this one (Rerun columns), the reader (decompression) and the pixel worker.
        with ThreadPoolExecutor(1, thread_name_prefix="viewer-pixels") as pixels:
            streams = {name: CameraStream(self, model, pixels) for name, model in self.prepared.cameras.items()}
            handlers = {}
            for name, stream in streams.items():
                handlers[schema.camera_color_topic(name)] = stream.on_color
                handlers[schema.camera_depth_topic(name)] = stream.on_depth
            for sample in read_ahead(self.episode.messages(decode=False)):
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
            # the hand's forward kinematics (numpy) on the worker while this thread logs the other topics
            kinematics = {command: pixels.submit(topic_logs.hand_kinematics, self, decoded.get(topic), command)
                          for command, topic in ((False, schema.TOPIC_HAND_STATE), (True, schema.TOPIC_HAND_COMMAND))}
            topic_logs.log_arm(self, decoded.get(schema.TOPIC_ARM_STATE), decoded.get(schema.TOPIC_ARM_COMMAND))
            topic_logs.log_action(self, decoded.get(schema.TOPIC_ACTION))
            topic_logs.log_operator(self, decoded.get(schema.TOPIC_OPERATOR_HAND))
            topic_logs.log_recorder(self, decoded.get(schema.TOPIC_RECORDER_STATS))
            topic_logs.log_policy(self, decoded.get(schema.TOPIC_POLICY_ATTENTION))
            topic_logs.log_retarget(self, decoded.get(schema.TOPIC_RETARGET_DIAGNOSTICS))
            hand_state = topic_logs.log_hand(self, decoded.get(schema.TOPIC_HAND_STATE), False,
                                             kinematics[False].result())
            topic_logs.log_hand(self, decoded.get(schema.TOPIC_HAND_COMMAND), True, kinematics[True].result())
            topic_logs.log_tactile(self, decoded.get(schema.TOPIC_TACTILE), hand_state)
        topic_logs.log_info(self)
        return LogResult(self.plan, dict(self.rows), self.notes, time.perf_counter() - started)


def log_episode(episode: Episode, recording: rr.RecordingStream, config: ViewConfig = ViewConfig(),
                prepared: PreparedEpisode | None = None) -> LogResult:
    """Log `episode` (honouring its trim window) into `recording`."""
    return EpisodeLogger(prepared or prepare(episode), recording, config).run()
