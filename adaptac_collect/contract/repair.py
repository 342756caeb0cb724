"""Recover an interrupted or damaged recording into a valid episode.

Walks the file record by record (no summary needed) and keeps every chunk that parses and passes its CRC, the
metadata and the attachments (CRC-checked), then writes a fresh, indexed episode beside it. Where a record is
unreadable (a bit flip in a length, a zeroed block, a cut) the walk resynchronises on the next record it can prove:
a chunk found by its header's signature and checked by its CRC, a metadata record of the episode contract, the Data
End record, or an offset from the file's own summary when that summary passes its CRC (which then also supplies the
channel definitions a damaged first chunk took with it). The damaged file is left untouched unless asked otherwise.

Every shape of damage gives either a verified episode or an EpisodeError that says why nothing could be recovered.
"""

from __future__ import annotations

import bisect
import io
import mmap
import os
import struct
from dataclasses import dataclass, field
from pathlib import Path

from mcap.data_stream import ReadDataStream
from mcap.opcode import Opcode
from mcap.records import Attachment, AttachmentIndex, Channel, Message, Metadata, Schema
from mcap.writer import CompressionType, Writer

from adaptac_collect import __version__
from adaptac_collect.contract import integrity, schema
from adaptac_collect.contract.integrity import MCAP_MAGIC, RECORD_HEADER, U32, U64, StructureDamage
from adaptac_collect.contract.reader import Episode, EpisodeError
from adaptac_collect.contract.writer import (
    EPISODE_SUFFIX,
    RECORDING_SUFFIX,
    EpisodeExistsError,
    WriterConfig,
    publish_without_overwrite,
)

NOTHING_TO_RECOVER_FIX = "re-record the episode (keep the damaged file if you need to inspect it)"
_DATA_OPCODES = frozenset({Opcode.SCHEMA, Opcode.CHANNEL, Opcode.MESSAGE, Opcode.CHUNK, Opcode.MESSAGE_INDEX,
                           Opcode.METADATA, Opcode.ATTACHMENT, Opcode.DATA_END})
# Chunk headers found by their compression name: (bytes, distance from the record start).
_CHUNK_OFFSET_OF_COMPRESSION = RECORD_HEADER.size + integrity.CHUNK_FIXED.size
_CHUNK_SIGNATURES = tuple((U32.pack(len(name)) + name, _CHUNK_OFFSET_OF_COMPRESSION) for name in (b"zstd", b"lz4"))
_METADATA_SIGNATURES = tuple((U32.pack(len(n.encode())) + n.encode(), RECORD_HEADER.size)
                             for n in (schema.METADATA_EPISODE, schema.METADATA_CALIBRATION, schema.METADATA_ROBOT,
                                       schema.METADATA_EPISODE_END))
_DATA_END_SIGNATURE = bytes([Opcode.DATA_END]) + U64.pack(4)
_MAX_PROBLEMS = 50  # the report lists at most this many problems, then a count
_MAX_METADATA = 1 << 24  # how far a metadata record with a damaged length is looked for


@dataclass
class RepairReport:
    source: Path
    output: Path
    messages: int = 0
    chunks_kept: int = 0
    chunks_dropped: int = 0
    bytes_unreadable: int = 0  # bytes of damaged records and of stretches no record could be read from
    was_complete: bool = False  # the walk reached the Data End record
    per_topic: dict[str, int] = field(default_factory=dict)
    first_ns: int = 0
    last_ns: int = 0
    problems: list[str] = field(default_factory=list)
    messages_unattributed: int = 0  # messages whose channel definition was lost with a damaged chunk
    expected: dict[str, int] | None = None  # per topic, from the file's own statistics when its summary is intact

    @property
    def lost(self) -> dict[str, int] | None:
        """Messages per topic the original held but the repair could not keep (None: the original's counts are
        unknown, its summary being cut off or damaged)."""
        if self.expected is None:
            return None
        return {t: n - self.per_topic.get(t, 0) for t, n in sorted(self.expected.items())
                if n > self.per_topic.get(t, 0)}

    def note(self, problem: str) -> None:
        if len(self.problems) < _MAX_PROBLEMS:
            self.problems.append(problem)
        elif len(self.problems) == _MAX_PROBLEMS:
            self.problems.append("(more problems not listed)")


def default_output_for(source: Path) -> Path:
    name = source.name
    if name.endswith(EPISODE_SUFFIX + RECORDING_SUFFIX):
        return source.with_name(name[: -len(RECORDING_SUFFIX)])
    stem = name[: -len(EPISODE_SUFFIX)] if name.endswith(EPISODE_SUFFIX) else name
    return source.with_name(stem + ".repaired" + EPISODE_SUFFIX)


@dataclass
class _Hints:
    """What a CRC-valid summary of the damaged file tells: record offsets to resynchronise on, channel
    definitions, and how many messages each topic should have."""

    offsets: list[int] = field(default_factory=list)
    schemas: dict[int, Schema] = field(default_factory=dict)
    channels: dict[int, Channel] = field(default_factory=dict)
    expected: dict[str, int] | None = None
    data_end: int | None = None  # where the Data End record lies: the walk never reads into the summary


def _summary_hints(f, size: int) -> _Hints:
    try:
        f.seek(size - len(MCAP_MAGIC) - integrity.FOOTER_BYTES)
        if not integrity.ends_with_footer(f.read(len(MCAP_MAGIC) + integrity.FOOTER_BYTES)):
            size -= integrity.bytes_after_footer(f, size)  # garbage appended after an intact footer
        layout = integrity.read_layout(f, size)
        if not layout.summary_start or not layout.summary_crc:
            return _Hints()  # a summary without a CRC cannot be trusted in a damaged file
        summary = integrity.read_summary(f, layout)
    except (StructureDamage, OSError, ValueError, struct.error):  # no trustworthy summary: walk without hints
        return _Hints()
    offsets = sorted({c.chunk_start_offset for c in summary.chunk_indexes}
                     | {m.offset for m in summary.metadata_indexes} | {a.offset for a in summary.attachment_indexes}
                     | {layout.data_end})
    expected = None
    if summary.statistics is not None:
        expected = {}
        for channel_id, n in summary.statistics.channel_message_counts.items():
            if channel_id in summary.channels:
                topic = summary.channels[channel_id].topic
                expected[topic] = expected.get(topic, 0) + n
    return _Hints(offsets, dict(summary.schemas), dict(summary.channels), expected, layout.data_end)


class _Salvage:
    """Walks the damaged bytes and writes what survives to `writer`."""

    def __init__(self, buf, size: int, writer: Writer, report: RepairReport, hints: _Hints):
        self.buf, self.size, self.writer, self.report, self.hints = buf, size, writer, report, hints
        self.schemas: dict[int, Schema] = {}
        self.channels: dict[int, Channel] = {}
        self.schema_ids: dict[int, int] = {}
        self.channel_ids: dict[int, int] = {}
        self.metadata_names: set[str] = set()
        self._searches: dict[bytes, tuple[int, int | None]] = {}  # signature -> (searched from, first valid hit)

    # ---- finding the next record after damage -----------------------------------------------------------------
    def resync(self, after: int) -> int:
        """The first position past `after` where a record provably starts (the file's size when none does)."""
        k = bisect.bisect_right(self.hints.offsets, after)
        candidates = self.hints.offsets[k : k + 1]
        for signature, distance in _CHUNK_SIGNATURES:
            candidates += self._signature_hit(signature, distance, after, Opcode.CHUNK)
        for signature, distance in _METADATA_SIGNATURES:
            candidates += self._signature_hit(signature, distance, after, Opcode.METADATA)
        candidates += self._signature_hit(_DATA_END_SIGNATURE, 0, after, Opcode.DATA_END)
        return min(candidates, default=self.size)

    def _signature_hit(self, signature: bytes, distance: int, after: int, opcode: int) -> list[int]:
        search_from = after + 1 + distance
        # A search answers every later one that starts before its hit: without this, a signature that no longer
        # occurs (the episode's metadata, near the file's start) would cost a scan to the end at every resync.
        cached_from, cached_hit = self._searches.get(signature, (None, None))
        if cached_from is not None and cached_from <= search_from and (cached_hit is None or search_from <= cached_hit):
            return [] if cached_hit is None else [cached_hit - distance]
        first = search_from
        while (hit := self.buf.find(signature, search_from)) >= 0:
            start = hit - distance
            if self.buf[start] == opcode and self._fits(start):
                self._searches[signature] = (first, hit)
                return [start]
            search_from = hit + 1
        self._searches[signature] = (first, None)
        return []

    def _fits(self, position: int) -> bool:
        if position + RECORD_HEADER.size > self.size:
            return False
        opcode, length = RECORD_HEADER.unpack_from(self.buf, position)
        return opcode in _DATA_OPCODES and position + RECORD_HEADER.size + length <= self.size

    def _is_footer(self, position: int) -> bool:
        if position + integrity.FOOTER_BYTES > self.size:
            return False
        opcode, length = RECORD_HEADER.unpack_from(self.buf, position)
        return opcode == Opcode.FOOTER and length == integrity.FOOTER_BYTES - RECORD_HEADER.size

    def skip_to(self, position: int, target: int, why: str) -> int:
        self.report.bytes_unreadable += target - position
        self.report.note(f"bytes {position}..{target} unreadable ({why})")
        return target

    # ---- the walk ---------------------------------------------------------------------------------------------
    def walk(self, start: int) -> None:
        position = start
        limit = self.hints.data_end if self.hints.data_end is not None else self.size
        while position < limit:
            if not self._fits(position):
                if self._is_footer(position):
                    break  # a writer that wrote no Data End record: the footer ends the data
                position = self.skip_to(position, min(limit, self.resync(position)), "no record starts there")
                continue
            opcode, length = RECORD_HEADER.unpack_from(self.buf, position)
            end = position + RECORD_HEADER.size + length
            if opcode == Opcode.DATA_END:
                self.report.was_complete = True
                return
            try:
                end = self._take(opcode, position, end)
            except StructureDamage as exc:
                if opcode == Opcode.CHUNK:
                    self.report.chunks_dropped += 1
                # Never trust a damaged record's length (the damage may be in it): go on from the next record that
                # proves itself.
                position = self.skip_to(position, min(limit, self.resync(position)),
                                        f"a damaged {Opcode(opcode).name.lower()} record: {exc}")
                continue
            position = end

    def _take(self, opcode: int, position: int, end: int) -> int:
        """Keep the record at `position`; returns where it ends (a metadata record's own fields can prove a
        damaged length wrong)."""
        body = self.buf[position + RECORD_HEADER.size : end]
        if opcode == Opcode.CHUNK:
            data = integrity.decompress_chunk(integrity.parse_chunk(self.buf[position:end]))
            inner = [(op, data[b:e]) for op, b, e in integrity.chunk_record_spans(data)]
            parsed = [(op, self._parse_inner(op, content)) for op, content in inner]
            self.report.chunks_kept += 1
            for op, record in parsed:
                self._record(op, record)
        elif opcode == Opcode.METADATA:
            record, end = self._metadata(position, end)
            self._record(opcode, record)
        elif opcode == Opcode.ATTACHMENT:
            raw = self.buf[position:end]
            self._record(opcode, integrity.check_attachment(
                raw, AttachmentIndex(offset=position, length=len(raw), log_time=0, create_time=0, data_size=0,
                                     name=_attachment_name(raw), media_type="")))
        elif opcode in (Opcode.SCHEMA, Opcode.CHANNEL, Opcode.MESSAGE):  # an unchunked writer's records
            self._record(opcode, self._parse_inner(opcode, body))
        # message index records are rebuilt by the writer; nothing else belongs in the data section
        return end

    def _metadata(self, position: int, end: int) -> tuple[Metadata, int]:
        """A metadata record, or one whose length field is damaged but whose fields end where a record provably
        starts."""
        body_start = position + RECORD_HEADER.size
        try:
            return integrity.parse_record(Metadata, self.buf[body_start:end], f"the metadata record at byte "
                                                                               f"{position}", exact=True), end
        except StructureDamage:
            stream = ReadDataStream(io.BytesIO(self.buf[body_start : min(self.size, body_start + _MAX_METADATA)]))
            try:
                record = Metadata.read(stream)
            except Exception as exc:  # noqa: BLE001 - a damaged record in any way
                raise StructureDamage(f"the metadata record at byte {position} does not parse ({exc})") from exc
            true_end = body_start + stream.count
            if not self._fits(true_end):
                raise
            self.report.note(f"the metadata record '{record.name}' at byte {position} has a damaged length field "
                             f"(kept: its fields end at byte {true_end}, where the next record starts)")
            return record, true_end

    @staticmethod
    def _parse_inner(opcode: int, content: bytes):
        if opcode == Opcode.MESSAGE:
            try:
                return Message.read(ReadDataStream(io.BytesIO(content)), len(content))
            except Exception as exc:  # noqa: BLE001 - a damaged record in any way
                raise StructureDamage(f"a message record does not parse ({exc})") from exc
        record_type = {Opcode.SCHEMA: Schema, Opcode.CHANNEL: Channel}.get(opcode)
        return integrity.parse_record(record_type, content, "a record") if record_type else None

    # ---- writing what survived --------------------------------------------------------------------------------
    def _record(self, opcode: int, record) -> None:
        if isinstance(record, Schema):
            self.schemas.setdefault(record.id, record)
        elif isinstance(record, Channel):
            self.channels.setdefault(record.id, record)
        elif isinstance(record, Message):
            self._message(record)
        elif isinstance(record, Metadata):
            if record.name in self.metadata_names:
                self.report.note(f"a second metadata record '{record.name}' ignored")
                return
            self.metadata_names.add(record.name)
            self.writer.add_metadata(record.name, record.metadata)
        elif isinstance(record, Attachment):
            self.writer.add_attachment(record.create_time, record.log_time, record.name, record.media_type,
                                       record.data)

    def _output_channel(self, channel_id: int) -> int | None:
        if channel_id in self.channel_ids:
            return self.channel_ids[channel_id]
        channel = self.channels.get(channel_id) or self.hints.channels.get(channel_id)
        if channel is None:
            return None
        schema_id = 0
        if channel.schema_id:
            if channel.schema_id not in self.schema_ids:
                record = self.schemas.get(channel.schema_id) or self.hints.schemas.get(channel.schema_id)
                if record is None:
                    return None
                self.schema_ids[channel.schema_id] = self.writer.register_schema(record.name, record.encoding,
                                                                                 record.data)
            schema_id = self.schema_ids[channel.schema_id]
        self.channels[channel_id] = channel
        self.channel_ids[channel_id] = self.writer.register_channel(channel.topic, channel.message_encoding,
                                                                    schema_id, channel.metadata)
        return self.channel_ids[channel_id]

    def _message(self, record: Message) -> None:
        report = self.report
        channel = self._output_channel(record.channel_id)
        if channel is None:
            if not report.messages_unattributed:
                report.note(f"messages on channel {record.channel_id}, whose definition was lost with a damaged "
                            f"chunk, dropped")
            report.messages_unattributed += 1
            return
        self.writer.add_message(channel, record.log_time, record.data, record.publish_time, record.sequence)
        topic = self.channels[record.channel_id].topic
        report.per_topic[topic] = report.per_topic.get(topic, 0) + 1
        report.messages += 1
        report.first_ns = record.log_time if report.messages == 1 else min(report.first_ns, record.log_time)
        report.last_ns = max(report.last_ns, record.log_time)


def _attachment_name(raw: bytes) -> str:
    """The name field of an attachment record (for the CRC check's error message; checked again by parsing)."""
    at = RECORD_HEADER.size + 16
    try:
        (length,) = U32.unpack_from(raw, at)
        return bytes(raw[at + 4 : at + 4 + length]).decode()
    except Exception:  # noqa: BLE001 - struct or unicode errors: a damaged record
        raise StructureDamage("the attachment's name does not parse") from None


def _header(buf, size: int, source: Path):
    """(profile, where the data section starts) from the header record; a damaged header costs only its profile."""
    start = len(MCAP_MAGIC)
    if size < start + RECORD_HEADER.size:
        raise EpisodeError(source, f"the file is cut inside its MCAP header ({size} bytes): nothing was recorded "
                                   f"past it, there is nothing to recover", NOTHING_TO_RECOVER_FIX)
    opcode, length = RECORD_HEADER.unpack_from(buf, start)
    end = start + RECORD_HEADER.size + length
    if opcode == Opcode.HEADER and end <= size:
        try:
            from mcap.records import Header

            header = integrity.parse_record(Header, buf[start + RECORD_HEADER.size : end], "the header record",
                                            exact=True)
            return header.profile, end
        except StructureDamage:
            pass
    if opcode == Opcode.HEADER and end > size and size < 4096:
        raise EpisodeError(source, f"the file is cut inside its MCAP header ({size} bytes): nothing was recorded "
                                   f"past it, there is nothing to recover", NOTHING_TO_RECOVER_FIX)
    return "", None


def repair(source: os.PathLike | str, output: os.PathLike | str | None = None,
           delete_source: bool = False) -> RepairReport:
    source = Path(source)
    if not source.exists():
        raise EpisodeError(source, "no such file", "check the path")
    if source.is_dir():
        raise EpisodeError(source, "is a directory, not an episode file", "pass the episode's .mcap or "
                                                                          ".mcap.recording file")
    output = Path(output) if output is not None else default_output_for(source)
    if output.exists():
        raise EpisodeExistsError(f"{output} exists; repair never overwrites an episode — pass --out elsewhere")
    size = source.stat().st_size
    if size == 0:
        raise EpisodeError(source, "an empty file: nothing was ever written to it, there is nothing to recover",
                           NOTHING_TO_RECOVER_FIX)
    with open(source, "rb") as f:
        head = f.read(len(MCAP_MAGIC))
        if size < len(MCAP_MAGIC) and MCAP_MAGIC.startswith(head):
            raise EpisodeError(source, f"the file is cut inside the MCAP magic ({size} bytes): nothing was recorded, "
                                       f"there is nothing to recover", NOTHING_TO_RECOVER_FIX)
        if head != MCAP_MAGIC:
            raise EpisodeError(source, "not an MCAP file (bad magic); there is nothing to recover",
                               "pass the episode's .mcap or .mcap.recording file")
        hints = _summary_hints(f, size)
    report = RepairReport(source=source, output=output, expected=hints.expected)
    temporary = output.with_name(output.name + ".repairing")
    try:
        _salvage(source, size, temporary, report, hints)
        publish_without_overwrite(temporary, output)
    finally:
        temporary.unlink(missing_ok=True)
    try:
        with Episode(output) as episode:
            episode.verify()
    except EpisodeError as exc:
        output.unlink()
        raise EpisodeError(source, f"the records that survive do not form a readable episode ({exc.problem}); "
                                   f"nothing was kept", NOTHING_TO_RECOVER_FIX) from exc
    if delete_source:
        source.unlink()
    return report


def _salvage(source: Path, size: int, temporary: Path, report: RepairReport, hints: _Hints) -> None:
    with open(source, "rb") as raw, mmap.mmap(raw.fileno(), 0, access=mmap.ACCESS_READ) as buf, \
            open(temporary, "xb") as out:
        profile, data_start = _header(buf, size, source)
        writer = Writer(out, chunk_size=WriterConfig().chunk_size_bytes, compression=CompressionType.ZSTD,
                        enable_data_crcs=True)
        writer.start(profile=profile or schema.MCAP_PROFILE, library=f"adaptac {__version__} (repaired)")
        salvage = _Salvage(buf, size, writer, report, hints)
        if data_start is None:
            report.note("the MCAP header record is damaged")
            data_start = salvage.skip_to(len(MCAP_MAGIC), salvage.resync(len(MCAP_MAGIC)), "a damaged header")
        salvage.walk(data_start)
        if not salvage.metadata_names and not report.messages and not report.chunks_kept:
            raise EpisodeError(source, f"nothing past the MCAP header survives ({size} bytes, "
                                       f"{report.bytes_unreadable} of them unreadable): there is nothing to recover",
                               NOTHING_TO_RECOVER_FIX)
        if schema.METADATA_EPISODE not in salvage.metadata_names:
            what = (f"{report.messages} messages survive, but " if report.messages else "")
            raise EpisodeError(source, f"{what}no '{schema.METADATA_EPISODE}' metadata record does: it is damaged, "
                                       f"or this MCAP file is not an adaptac episode; nothing can be recovered as an "
                                       f"episode", "pass an episode recorded by `adaptac-collect record`")
        if not report.messages:
            raise EpisodeError(source, f"no message survives ({report.chunks_dropped} damaged chunk(s), "
                                       f"{report.bytes_unreadable} of {size} bytes unreadable): there is nothing to "
                                       f"recover", NOTHING_TO_RECOVER_FIX)
        writer.finish()
