"""Recover an interrupted or damaged recording into a valid episode.

Reads the file record by record (no summary needed), keeps every complete chunk whose CRC checks, the metadata and
attachments, and writes a fresh, indexed episode beside it. The damaged file is left untouched unless asked otherwise.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path

from mcap.exceptions import McapError
from mcap.records import Attachment, Channel, Chunk, DataEnd, Footer, Header, Message, Metadata, Schema
from mcap.stream_reader import StreamReader, breakup_chunk
from mcap.writer import CompressionType, Writer

from adaptac_collect import __version__
from adaptac_collect.contract import schema
from adaptac_collect.contract.reader import MCAP_MAGIC, Episode, EpisodeError
from adaptac_collect.contract.writer import EPISODE_SUFFIX, RECORDING_SUFFIX, EpisodeExistsError, publish_without_overwrite


@dataclass
class RepairReport:
    source: Path
    output: Path
    messages: int = 0
    chunks_kept: int = 0
    chunks_dropped: int = 0
    bytes_unreadable: int = 0  # bytes after the last readable record
    was_complete: bool = False
    per_topic: dict[str, int] = field(default_factory=dict)
    first_ns: int = 0
    last_ns: int = 0
    problems: list[str] = field(default_factory=list)


def default_output_for(source: Path) -> Path:
    name = source.name
    if name.endswith(EPISODE_SUFFIX + RECORDING_SUFFIX):
        return source.with_name(name[: -len(RECORDING_SUFFIX)])
    stem = name[: -len(EPISODE_SUFFIX)] if name.endswith(EPISODE_SUFFIX) else name
    return source.with_name(stem + ".repaired" + EPISODE_SUFFIX)


class _CountingFile:
    """Tracks how far the stream reader got, to report the unreadable tail."""

    def __init__(self, f):
        self._f = f
        self.position = 0

    def read(self, n=-1):
        data = self._f.read(n)
        self.position += len(data)
        return data

    def readinto(self, buffer):
        n = self._f.readinto(buffer)
        self.position += n or 0
        return n


def repair(source: os.PathLike | str, output: os.PathLike | str | None = None,
           delete_source: bool = False) -> RepairReport:
    source = Path(source)
    if not source.exists():
        raise EpisodeError(source, "no such file", "check the path")
    output = Path(output) if output is not None else default_output_for(source)
    if output.exists():
        raise EpisodeExistsError(f"{output} exists; repair never overwrites an episode — pass --out elsewhere")
    with open(source, "rb") as f:
        if f.read(len(MCAP_MAGIC)) != MCAP_MAGIC:
            raise EpisodeError(source, "not an MCAP file (bad magic); there is nothing to recover",
                               "pass the episode's .mcap or .mcap.recording file")
    report = RepairReport(source=source, output=output)
    size = source.stat().st_size
    temporary = output.with_name(output.name + ".repairing")
    with open(source, "rb") as raw, open(temporary, "xb") as out:
        counting = _CountingFile(raw)
        writer = Writer(out, compression=CompressionType.ZSTD)
        header_seen = False
        schema_ids: dict[int, int] = {}
        channel_ids: dict[int, int] = {}
        channels: dict[int, Channel] = {}
        pending_schemas: dict[int, Schema] = {}
        last_good = 0

        def take(record) -> None:
            nonlocal header_seen
            if isinstance(record, Schema):
                pending_schemas[record.id] = record
                if record.id not in schema_ids and record.id != 0:
                    schema_ids[record.id] = writer.register_schema(record.name, record.encoding, record.data)
            elif isinstance(record, Channel):
                if record.id not in channel_ids:
                    channels[record.id] = record
                    channel_ids[record.id] = writer.register_channel(
                        record.topic, record.message_encoding, schema_ids.get(record.schema_id, 0), record.metadata
                    )
            elif isinstance(record, Message):
                if record.channel_id not in channel_ids:
                    report.problems.append(f"message on unknown channel {record.channel_id} dropped")
                    return
                writer.add_message(channel_ids[record.channel_id], record.log_time, record.data,
                                   record.publish_time, record.sequence)
                topic = channels[record.channel_id].topic
                report.per_topic[topic] = report.per_topic.get(topic, 0) + 1
                report.messages += 1
                report.first_ns = record.log_time if not report.first_ns else min(report.first_ns, record.log_time)
                report.last_ns = max(report.last_ns, record.log_time)
            elif isinstance(record, Metadata):
                writer.add_metadata(record.name, record.metadata)
            elif isinstance(record, Attachment):
                writer.add_attachment(record.create_time, record.log_time, record.name, record.media_type,
                                      record.data)

        try:
            for record in StreamReader(counting, emit_chunks=True, record_size_limit=size).records:
                if isinstance(record, Header):
                    writer.start(profile=record.profile or schema.MCAP_PROFILE,
                                 library=f"adaptac {__version__} (repaired)")
                    header_seen = True
                elif isinstance(record, Chunk):
                    try:
                        inner = breakup_chunk(record, validate_crc=True)
                    except Exception as exc:  # bad CRC or undecompressible: skip this chunk, keep the rest
                        report.chunks_dropped += 1
                        report.problems.append(f"chunk at log time {record.message_start_time} dropped: {exc}")
                        continue
                    report.chunks_kept += 1
                    for item in inner:
                        take(item)
                elif isinstance(record, (DataEnd, Footer)):
                    report.was_complete = True
                    break
                else:
                    take(record)
                last_good = counting.position
        except (McapError, EOFError, ValueError, OSError, KeyError) as exc:
            report.problems.append(f"stopped reading at byte {last_good} of {size}: {type(exc).__name__}: {exc}")
        if not header_seen:
            out.close()
            temporary.unlink()
            raise EpisodeError(source, "the MCAP header itself is unreadable; nothing can be recovered")
        report.bytes_unreadable = 0 if report.was_complete else size - last_good
        writer.finish()
    publish_without_overwrite(temporary, output)
    try:
        with Episode(output) as episode:
            episode.verify()
    except EpisodeError:
        raise
    if delete_source:
        source.unlink()
    return report
