"""What `adaptac-collect info` prints and the curation index stores: topics, rates, counts, drops, duration, skew."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from adaptac_collect.contract import schema
from adaptac_collect.contract.integrity import DamageLog
from adaptac_collect.contract.reader import Episode

SUMMARY_ALIGNMENT_RATE_HZ = 5.0  # the policy's rate: the skew a dataset built from this episode would see


@dataclass
class TopicSummary:
    topic: str
    schema_name: str
    count: int
    rate_hz: float
    dropped: int = 0
    stamp_skew_max_ms: float = 0.0  # max |host receive - device stamp|
    align_skew_max_ms: float = 0.0  # max |sample time - message time| when aligned at 5 Hz (nearest)


@dataclass
class EpisodeSummary:
    path: str
    info: schema.EpisodeInfo
    duration_s: float
    topics: dict[str, TopicSummary] = field(default_factory=dict)
    total_dropped: int = 0
    disconnected: list[str] = field(default_factory=list)
    errors: dict[str, str] = field(default_factory=dict)  # topic -> "N (last error)": failed commands
    inter_stream_skew_ms: float = 0.0  # spread of stamp skews across streams (sensor streams only)
    complete: bool = True  # has the end record of a clean stop
    pacing: str = ""  # lockstep (sim time) or realtime, from the end record
    real_time_factor: str = ""  # lockstep: sim seconds per wall second the recording ran at
    damage: DamageLog | None = None  # what is lost, when the episode was read with on_damage="skip" and is damaged

    @property
    def worst_align_skew_ms(self) -> float:
        return max((t.align_skew_max_ms for t in self.topics.values()), default=0.0)


_SENSOR_PREFIXES = ("/camera/", schema.TOPIC_TACTILE, schema.TOPIC_HAND_STATE, schema.TOPIC_ARM_STATE,
                    schema.TOPIC_OPERATOR_HAND)


def summarize(episode: Episode, alignment_rate_hz: float = SUMMARY_ALIGNMENT_RATE_HZ) -> EpisodeSummary:
    topics = episode.topics()
    end = episode.end_record or {}
    summary = EpisodeSummary(str(episode.path), episode.info, episode.duration_s, complete=episode.end_record is not None,
                             pacing=end.get("pacing", ""), real_time_factor=end.get("real_time_factor", ""))
    skews: dict[str, list[int]] = {t: [] for t in topics}
    first: dict[str, int] = {}
    last: dict[str, int] = {}
    last_stats = None
    for sample in episode.messages(decode=False):
        skews[sample.topic].append(sample.log_time_ns - sample.publish_time_ns)
        first.setdefault(sample.topic, sample.log_time_ns)
        last[sample.topic] = sample.log_time_ns
        if sample.topic == schema.TOPIC_RECORDER_STATS:
            last_stats = sample
    drops: dict[str, int] = {}
    if last_stats is not None:
        stats = schema.RecorderStatsMsg.FromString(last_stats.message)
        for stream in stats.streams:
            drops[stream.topic] = stream.dropped + stream.device_dropped
            if stream.disconnected:
                summary.disconnected.append(stream.topic)
            if stream.errors:
                summary.errors[stream.topic] = f"{stream.errors} ({stream.last_error})"
    sensor_topics = [t for t in topics if t.startswith(_SENSOR_PREFIXES) and not t.endswith("/calibration")]
    align_max: dict[str, int] = dict.fromkeys(sensor_topics, 0)
    if sensor_topics:
        # Align where every sensor stream has begun: before that a sample has nothing to be skewed against.
        common_start = max(first.get(t, episode.start_ns) for t in sensor_topics)
        for sample in episode.aligned(alignment_rate_hz, sensor_topics, mode="nearest", start_ns=common_start):
            for topic, skew in sample.skew_ns.items():
                align_max[topic] = max(align_max[topic], abs(skew))
    for topic, info in topics.items():
        values = np.abs(np.array(skews[topic] or [0]))
        count = len(skews[topic])
        span_s = (last.get(topic, 0) - first.get(topic, 0)) / 1e9
        summary.topics[topic] = TopicSummary(
            topic=topic,
            schema_name=info.schema_name,
            count=count,
            rate_hz=(count - 1) / span_s if count > 1 and span_s > 0 else 0.0,
            dropped=drops.get(topic, 0),
            stamp_skew_max_ms=float(values.max()) / 1e6,
            align_skew_max_ms=align_max.get(topic, 0) / 1e6,
        )
    summary.total_dropped = sum(drops.values())
    if episode.damage.damaged:
        summary.damage = episode.damage
    sensor_skews = [summary.topics[t].stamp_skew_max_ms for t in sensor_topics]
    summary.inter_stream_skew_ms = max(sensor_skews, default=0.0)
    return summary


def format_summary(summary: EpisodeSummary) -> str:
    info = summary.info
    lines = [
        f"episode   {summary.path}",
        f"task      {info.task}   operator {info.operator}   rig {info.rig}   hand {info.hand_side}",
        f"schema    v{info.schema_version}   software {info.software_version}   id {info.episode_id}",
        f"duration  {summary.duration_s:.2f} s" + ("" if summary.complete else "   (no clean end record: repaired?)")
        + (f"   pacing {summary.pacing}" if summary.pacing else "")
        + (f" (real-time factor {float(summary.real_time_factor):.2f}x)" if summary.real_time_factor else ""),
        "",
        f"{'topic':32s} {'count':>7s} {'rate Hz':>8s} {'drops':>6s} {'stamp skew ms':>14s} {'5Hz align ms':>13s}",
    ]
    for topic in sorted(summary.topics):
        t = summary.topics[topic]
        lines.append(f"{topic:32s} {t.count:7d} {t.rate_hz:8.1f} {t.dropped:6d} {t.stamp_skew_max_ms:14.2f} "
                     f"{t.align_skew_max_ms:13.1f}")
    lines += [
        "",
        f"drops total {summary.total_dropped}   worst stamp skew {summary.inter_stream_skew_ms:.2f} ms   "
        f"worst 5 Hz alignment skew {summary.worst_align_skew_ms:.1f} ms",
    ]
    if summary.damage is not None:
        lines.append(f"DAMAGED: {summary.damage.describe()}; the counts above are what could be read — run "
                     f"`adaptac-collect repair {summary.path}`")
    if summary.disconnected:
        lines.append(f"DISCONNECTED during recording: {', '.join(summary.disconnected)}")
    for topic, error in summary.errors.items():
        lines.append(f"ERRORS on {topic}: {error}")
    return "\n".join(lines)
