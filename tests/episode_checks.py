"""Checks on recorded episodes that several test files share."""

from __future__ import annotations

from pathlib import Path

from adaptac_collect.contract import schema
from adaptac_collect.contract.reader import Episode


def assert_clean_stop(out: Path, stdout: str) -> None:
    """A clean stop drains every queue: each sample received is in the file or counted as dropped, the file holds
    exactly what the last stats say was written, and the printed summary reports those drops."""
    with Episode(out) as episode:
        assert episode.end_record is not None
        topics = episode.topics()
        assert episode.verify() == sum(t.count for t in topics.values())
        streams = list(episode.messages(schema.TOPIC_RECORDER_STATS))[-1].message.streams
        # /tf also carries the static camera poses the writer adds itself (not a device stream): count the TCP poses
        in_file = {t: info.count for t, info in topics.items()}
        in_file[schema.TOPIC_TF] = sum(any(t.child_frame_id == schema.FRAME_TCP for t in s.message.transforms)
                                       for s in episode.messages(schema.TOPIC_TF))
        for stream in streams:
            assert stream.written == stream.received - stream.dropped, stream.topic
            assert stream.written == in_file.get(stream.topic, 0), stream.topic
        for topic in ("/camera/main/color", "/tactile", "/hand/state", "/arm/state"):
            assert topics[topic].count > 0, topic
        total = sum(s.dropped + s.device_dropped for s in streams)
        assert episode.end_record["total_dropped"] == str(total)
    assert f"drops total {total} " in stdout
