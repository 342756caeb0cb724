"""The structure of an episode file checked against itself, so that no damage passes silently.

An MCAP file carries enough redundancy to account for every byte of its data section (spec: https://mcap.dev/spec):
- the footer holds a CRC of the summary section (schemas, channels, statistics, chunk / metadata / attachment
  indexes), so a good summary is exactly what the writer wrote;
- the summary's indexes give the offset and length of every chunk (plus its message index records), metadata and
  attachment record: together they must tile the data section from the header to the Data End record, byte for byte,
  so no chunk exists that the index does not list;
- the statistics record counts chunks, messages per channel, metadata, attachments, schemas and channels;
- each chunk's header must repeat what its chunk index says (times, sizes, compression), and its records carry a
  CRC of their uncompressed bytes; attachments carry a CRC too.

The reader (`reader.Episode`) runs the summary checks at open and the chunk checks on every chunk it reads; a full
read also matches its per-channel counts against the statistics. `repair` uses the same parsers to walk a damaged
file. Functions here raise `StructureDamage` with a one-line description; the reader turns it into an error that
names the file and the fix.
"""

from __future__ import annotations

import io
import struct
import zlib
from dataclasses import dataclass, field

from isal.isal_zlib import crc32 as fast_crc32  # zlib's CRC-32, computed ~6x faster (ISA-L)
from mcap.opcode import Opcode
from mcap.records import (
    Attachment,
    AttachmentIndex,
    Channel,
    ChunkIndex,
    Header,
    MetadataIndex,
    Schema,
    Statistics,
    SummaryOffset,
)
from mcap.data_stream import ReadDataStream
from mcap.summary import Summary

MCAP_MAGIC = b"\x89MCAP0\r\n"
RECORD_HEADER = struct.Struct("<BQ")  # opcode, record content length
FOOTER_RECORD = struct.Struct("<BQQQI")  # opcode, length, summary start, summary offset start, summary CRC
DATA_END_RECORD = struct.Struct("<BQI")  # opcode, length, data section CRC
CHUNK_FIXED = struct.Struct("<QQQI")  # message start time, end time, uncompressed size, uncompressed CRC
MESSAGE_HEADER = struct.Struct("<HIQQ")  # channel id, sequence, log time, publish time
MESSAGE_INDEX_FIXED = struct.Struct("<HI")  # channel id, byte length of the (log time, offset) entries
MESSAGE_INDEX_ENTRY = struct.Struct("<QQ")
U32 = struct.Struct("<I")
U64 = struct.Struct("<Q")
FOOTER_BYTES = FOOTER_RECORD.size
DATA_END_BYTES = DATA_END_RECORD.size
# What a trailing-garbage search looks at (a footer followed by appended bytes).
TAIL_SEARCH_BYTES = 1 << 20


class StructureDamage(Exception):
    """The file's bytes contradict its own structure; the message says where and how."""


@dataclass(frozen=True)
class FileLayout:
    """Where the sections of a complete MCAP file lie (byte offsets)."""

    size: int
    header_end: int  # the data section starts here
    data_end: int  # offset of the Data End record
    summary_start: int  # 0: the file has no summary
    data_section_crc: int  # 0: not computed by the writer
    summary_crc: int  # 0: not computed by the writer (else it was checked)
    header: Header


def _record_at(buffer: bytes | memoryview, offset: int, opcode: int, what: str, file_offset: int | None = None
               ) -> int:
    """The content length of the record of `opcode` at `offset` in `buffer` (at `file_offset` in the file);
    raises when it is something else."""
    where = offset if file_offset is None else file_offset
    if offset + RECORD_HEADER.size > len(buffer):
        raise StructureDamage(f"{what} at byte {where} runs past the end of the file")
    found, length = RECORD_HEADER.unpack_from(buffer, offset)
    if found != opcode:
        raise StructureDamage(f"expected {what} at byte {where}, found record type {found:#04x}")
    return length


def ends_with_footer(end: bytes) -> bool:
    """Whether `end` is a footer record followed by the closing magic."""
    if len(end) < FOOTER_BYTES + len(MCAP_MAGIC) or end[-len(MCAP_MAGIC):] != MCAP_MAGIC:
        return False
    opcode, length = RECORD_HEADER.unpack_from(end, len(end) - len(MCAP_MAGIC) - FOOTER_BYTES)
    return opcode == Opcode.FOOTER and length == FOOTER_BYTES - RECORD_HEADER.size


def bytes_after_footer(f, size: int) -> int:
    """How many bytes follow a footer record + closing magic near the end of the file (0: none found)."""
    window = min(size, TAIL_SEARCH_BYTES)
    f.seek(size - window)
    tail = f.read(window)
    position = len(tail)
    while (position := tail.rfind(MCAP_MAGIC, 0, position)) >= FOOTER_BYTES:
        opcode, length = RECORD_HEADER.unpack_from(tail, position - FOOTER_BYTES)
        if opcode == Opcode.FOOTER and length == FOOTER_BYTES - RECORD_HEADER.size:
            return len(tail) - position - len(MCAP_MAGIC)
    return 0


def read_layout(f: io.BufferedIOBase, size: int) -> FileLayout:
    """Header, footer and Data End of a file that starts and ends with the MCAP magic; checks the summary CRC."""
    f.seek(len(MCAP_MAGIC))
    head = f.read(RECORD_HEADER.size)
    header_length = _record_at(head, 0, Opcode.HEADER, "the header record")
    header_end = len(MCAP_MAGIC) + RECORD_HEADER.size + header_length
    if header_end > size - len(MCAP_MAGIC) - FOOTER_BYTES:
        raise StructureDamage(f"the header record claims {header_length} bytes, more than the file holds")
    header = parse_record(Header, f.read(header_length), "the header record", exact=True)
    footer_at = size - len(MCAP_MAGIC) - FOOTER_BYTES
    f.seek(footer_at)
    footer = f.read(FOOTER_BYTES)
    opcode, length, summary_start, summary_offset_start, summary_crc = FOOTER_RECORD.unpack(footer)
    if opcode != Opcode.FOOTER or length != FOOTER_BYTES - RECORD_HEADER.size:
        raise StructureDamage(f"the footer record at byte {footer_at} is damaged (type {opcode:#04x}, length {length})")
    if summary_start and not header_end + DATA_END_BYTES <= summary_start <= footer_at:
        raise StructureDamage(f"the footer points the summary at byte {summary_start}, outside the file's "
                              f"{header_end}..{footer_at}")
    if summary_offset_start and not summary_start <= summary_offset_start <= footer_at:
        raise StructureDamage(f"the footer points the summary offsets at byte {summary_offset_start}, outside the "
                              f"summary")
    if summary_start and summary_crc:
        f.seek(summary_start)
        summary_bytes = f.read(footer_at - summary_start)
        actual = zlib.crc32(footer[: FOOTER_BYTES - 4], zlib.crc32(summary_bytes))
        if actual != summary_crc:
            raise StructureDamage(f"the summary section (bytes {summary_start}..{footer_at}) fails its CRC "
                                  f"({actual:#010x}, the footer says {summary_crc:#010x})")
    data_end = (summary_start or footer_at) - DATA_END_BYTES
    f.seek(data_end)
    record = f.read(DATA_END_BYTES)
    opcode, length, data_crc = DATA_END_RECORD.unpack(record)
    if opcode != Opcode.DATA_END or length != 4:
        raise StructureDamage(f"no Data End record at byte {data_end} where the summary begins "
                              f"(found type {opcode:#04x})")
    return FileLayout(size, header_end, data_end, summary_start, data_crc, summary_crc, header)


def parse_record(record_type, content: bytes, what: str, exact: bool = False):
    """One record's content parsed by the mcap library; `exact`: it must use every byte (a record whose length
    field is damaged then fails here instead of swallowing the records after it)."""
    stream = ReadDataStream(io.BytesIO(content))
    try:
        record = record_type.read(stream)
    except Exception as exc:  # noqa: BLE001 - EndOfFile, struct and unicode errors: all mean a damaged record
        raise StructureDamage(f"{what} does not parse ({type(exc).__name__}: {exc})") from exc
    if exact and stream.count != len(content):
        raise StructureDamage(f"{what} holds {len(content) - stream.count} bytes more than its fields")
    return record


_SUMMARY_RECORDS = {Opcode.SCHEMA: Schema, Opcode.CHANNEL: Channel, Opcode.STATISTICS: Statistics,
                    Opcode.CHUNK_INDEX: ChunkIndex, Opcode.ATTACHMENT_INDEX: AttachmentIndex,
                    Opcode.METADATA_INDEX: MetadataIndex, Opcode.SUMMARY_OFFSET: SummaryOffset}


def read_summary(f: io.BufferedIOBase, layout: FileLayout) -> Summary | None:
    """The summary section's records (None when the file has none), every record bounded by the section."""
    if not layout.summary_start:
        return None
    f.seek(layout.summary_start)
    data = f.read(layout.size - len(MCAP_MAGIC) - FOOTER_BYTES - layout.summary_start)
    summary = Summary()
    offset = 0
    while offset < len(data):
        opcode, length = RECORD_HEADER.unpack_from(data, offset) if offset + 9 <= len(data) else (None, 0)
        body = offset + RECORD_HEADER.size
        if opcode is None or body + length > len(data):
            raise StructureDamage(f"a summary record at byte {layout.summary_start + offset} runs past the footer")
        record_type = _SUMMARY_RECORDS.get(opcode)
        if record_type is None:
            raise StructureDamage(f"unexpected record type {opcode:#04x} in the summary at byte "
                                  f"{layout.summary_start + offset}")
        record = parse_record(record_type, data[body : body + length], f"the summary record at byte "
                                                                 f"{layout.summary_start + offset}")
        if isinstance(record, Schema):
            summary.schemas[record.id] = record
        elif isinstance(record, Channel):
            summary.channels[record.id] = record
        elif isinstance(record, Statistics):
            summary.statistics = record
        elif isinstance(record, ChunkIndex):
            summary.chunk_indexes.append(record)
        elif isinstance(record, AttachmentIndex):
            summary.attachment_indexes.append(record)
        elif isinstance(record, MetadataIndex):
            summary.metadata_indexes.append(record)
        offset = body + length
    return summary


def check_summary(summary: Summary, layout: FileLayout) -> None:
    """The statistics against the indexes, and the indexes against the data section: every byte between the header
    and the Data End record belongs to exactly one indexed record (a chunk with its message index records, a
    metadata record or an attachment)."""
    stats = summary.statistics
    if stats is None:
        raise StructureDamage("the summary has no statistics record: message counts cannot be accounted for")
    counts = stats.channel_message_counts
    expected = {"chunk": (stats.chunk_count, len(summary.chunk_indexes)),
                "metadata record": (stats.metadata_count, len(summary.metadata_indexes)),
                "attachment": (stats.attachment_count, len(summary.attachment_indexes)),
                "channel": (stats.channel_count, len(summary.channels)),
                "schema": (stats.schema_count, len(summary.schemas)),
                "message": (stats.message_count, sum(counts.values()))}
    for what, (said, found) in expected.items():
        if said != found:
            raise StructureDamage(f"the statistics record counts {said} {what}s, the summary holds {found}")
    in_chunks = {cid for index in summary.chunk_indexes for cid in index.message_index_offsets}
    with_messages = {cid for cid, n in counts.items() if n}
    if summary.chunk_indexes and in_chunks != with_messages:
        raise StructureDamage(f"channels {sorted(in_chunks ^ with_messages)} are in the chunk index but have no "
                              f"messages in the statistics, or the reverse")
    unknown = (with_messages | in_chunks) - set(summary.channels)
    if unknown:
        raise StructureDamage(f"messages on channels {sorted(unknown)} that the summary does not define")
    if stats.message_count and summary.chunk_indexes:
        first = min(c.message_start_time for c in summary.chunk_indexes)
        last = max(c.message_end_time for c in summary.chunk_indexes)
        if (first, last) != (stats.message_start_time, stats.message_end_time):
            raise StructureDamage(f"the chunks span log times {first}..{last}, the statistics "
                                  f"{stats.message_start_time}..{stats.message_end_time}")
    if stats.message_count and not summary.chunk_indexes:
        return  # an unchunked file (not written by adaptac): its messages are counted on a full read
    extents = sorted(
        [(c.chunk_start_offset, c.chunk_length + c.message_index_length, "chunk") for c in summary.chunk_indexes]
        + [(m.offset, m.length, f"metadata record '{m.name}'") for m in summary.metadata_indexes]
        + [(a.offset, a.length, f"attachment '{a.name}'") for a in summary.attachment_indexes])
    position = layout.header_end
    for offset, length, what in extents:
        if offset != position:
            gap = "unaccounted bytes" if offset > position else "overlapping records"
            raise StructureDamage(f"{gap} in the data section at byte {min(offset, position)} (the indexes place a "
                                  f"{what} at byte {offset}, the previous record ends at {position})")
        position = offset + length
    if position != layout.data_end:
        raise StructureDamage(f"the indexed records end at byte {position} but the data section ends at "
                              f"{layout.data_end}: {abs(layout.data_end - position)} bytes unaccounted for")


def check_attachment(raw: bytes, index: AttachmentIndex) -> Attachment:
    """Parse an attachment record read from its index's offset and length, checking its name and CRC."""
    length = _record_at(raw, 0, Opcode.ATTACHMENT, f"attachment '{index.name}'", index.offset)
    if RECORD_HEADER.size + length != len(raw):
        raise StructureDamage(f"attachment '{index.name}' at byte {index.offset} is {RECORD_HEADER.size + length} "
                              f"bytes, its index says {len(raw)}")
    record = parse_record(Attachment, raw[RECORD_HEADER.size :], f"attachment '{index.name}'", exact=True)
    (crc,) = U32.unpack_from(raw, len(raw) - 4)
    if record.name != index.name:
        raise StructureDamage(f"the attachment at byte {index.offset} is named {record.name!r}, its index says "
                              f"{index.name!r}")
    if crc and zlib.crc32(raw[RECORD_HEADER.size : -4]) != crc:
        raise StructureDamage(f"attachment '{index.name}' at byte {index.offset} fails its CRC")
    return record


def check_metadata(raw: bytes, index: MetadataIndex):
    from mcap.records import Metadata

    length = _record_at(raw, 0, Opcode.METADATA, f"metadata record '{index.name}'", index.offset)
    if RECORD_HEADER.size + length != len(raw):
        raise StructureDamage(f"metadata record '{index.name}' at byte {index.offset} is "
                              f"{RECORD_HEADER.size + length} bytes, its index says {len(raw)}")
    record = parse_record(Metadata, raw[RECORD_HEADER.size :], f"metadata record '{index.name}'", exact=True)
    if record.name != index.name:
        raise StructureDamage(f"the metadata record at byte {index.offset} is named {record.name!r}, its index says "
                              f"{index.name!r}")
    return record


@dataclass(frozen=True)
class ParsedChunk:
    message_start_time: int
    message_end_time: int
    uncompressed_size: int
    uncompressed_crc: int
    compression: str
    records: memoryview  # the compressed record bytes
    length: int  # the whole record, opcode and length included


def parse_chunk(raw: bytes | memoryview, offset: int = 0, file_offset: int | None = None) -> ParsedChunk:
    """A chunk record at `offset` of `raw` (which starts at `file_offset` in the file), every length bounded by
    `raw`."""
    view = memoryview(raw)
    length = _record_at(view, offset, Opcode.CHUNK, "a chunk record", file_offset)
    end = offset + RECORD_HEADER.size + length
    if end > len(view):
        raise StructureDamage(f"the chunk record claims {length} bytes, {end - len(view)} more than there are")
    position = offset + RECORD_HEADER.size
    if position + CHUNK_FIXED.size + 4 > end:
        raise StructureDamage("the chunk record is too short for its header")
    start_time, end_time, uncompressed_size, crc = CHUNK_FIXED.unpack_from(view, position)
    position += CHUNK_FIXED.size
    (name_length,) = U32.unpack_from(view, position)
    position += 4
    if position + name_length + 8 > end:
        raise StructureDamage(f"the chunk's compression name claims {name_length} bytes")
    try:
        compression = bytes(view[position : position + name_length]).decode()
    except UnicodeDecodeError:
        raise StructureDamage("the chunk's compression name is not text") from None
    position += name_length
    (records_length,) = U64.unpack_from(view, position)
    position += 8
    if position + records_length != end:
        raise StructureDamage(f"the chunk's records claim {records_length} bytes, the record holds "
                              f"{end - position}")
    return ParsedChunk(start_time, end_time, uncompressed_size, crc, compression, view[position:end], end - offset)


def check_chunk_against_index(chunk: ParsedChunk, index: ChunkIndex) -> None:
    said = (index.chunk_length, index.message_start_time, index.message_end_time, index.uncompressed_size,
            index.compression, index.compressed_size)
    found = (chunk.length, chunk.message_start_time, chunk.message_end_time, chunk.uncompressed_size,
             chunk.compression, len(chunk.records))
    if said != found:
        names = ("length", "first log time", "last log time", "uncompressed size", "compression", "compressed size")
        diffs = ", ".join(f"{n} {f!r} (index: {s!r})" for n, s, f in zip(names, said, found) if s != f)
        raise StructureDamage(f"the chunk's header contradicts the chunk index: {diffs}")


def decompress_chunk(chunk: ParsedChunk) -> bytes:
    """The chunk's uncompressed records, their size and CRC checked (a CRC of 0 means the writer computed none)."""
    try:
        if chunk.compression == "zstd":
            import zstandard

            data = zstandard.ZstdDecompressor().decompress(chunk.records, max_output_size=chunk.uncompressed_size)
        elif chunk.compression == "lz4":
            import lz4.frame

            data = lz4.frame.decompress(chunk.records)
        elif chunk.compression == "":
            data = bytes(chunk.records)
        else:
            raise StructureDamage(f"unknown chunk compression {chunk.compression!r}")
    except StructureDamage:
        raise
    except Exception as exc:  # noqa: BLE001 - zstd / lz4 raise their own error types on damaged frames
        raise StructureDamage(f"the chunk does not decompress ({type(exc).__name__}: {exc})") from exc
    if len(data) != chunk.uncompressed_size:
        raise StructureDamage(f"the chunk decompressed to {len(data)} bytes, its header says "
                              f"{chunk.uncompressed_size}")
    if chunk.uncompressed_crc and fast_crc32(data) != chunk.uncompressed_crc:
        raise StructureDamage(f"the chunk fails its CRC (expected {chunk.uncompressed_crc:#010x})")
    return data


def chunk_record_spans(data: bytes):
    """(opcode, content start, end) of each record in a chunk's uncompressed bytes."""
    offset, size = 0, len(data)
    while offset < size:
        if offset + RECORD_HEADER.size > size:
            raise StructureDamage("a record header in the chunk is cut off")
        opcode, length = RECORD_HEADER.unpack_from(data, offset)
        body = offset + RECORD_HEADER.size
        end = body + length
        if end > size:
            raise StructureDamage(f"a record in the chunk runs {end - size} bytes past the chunk's end")
        yield opcode, body, end
        offset = end


def message_index_entries(raw: bytes, first_offset: int) -> dict[int, list[tuple[int, int]]]:
    """channel id -> [(log time, offset in the uncompressed chunk)] from a chunk's message index records."""
    out: dict[int, list[tuple[int, int]]] = {}
    for opcode, body, end in chunk_record_spans(raw):
        if opcode != Opcode.MESSAGE_INDEX:
            raise StructureDamage(f"a record of type {opcode:#04x} among the message index records at byte "
                                  f"{first_offset + body - RECORD_HEADER.size}")
        if body + MESSAGE_INDEX_FIXED.size > end:
            raise StructureDamage("a message index record is too short")
        channel_id, entries_length = MESSAGE_INDEX_FIXED.unpack_from(raw, body)
        start = body + MESSAGE_INDEX_FIXED.size
        if start + entries_length != end or entries_length % MESSAGE_INDEX_ENTRY.size:
            raise StructureDamage(f"the message index of channel {channel_id} has a bad length")
        out[channel_id] = list(MESSAGE_INDEX_ENTRY.iter_unpack(raw[start:end]))
    return out


@dataclass
class DamagedChunk:
    """One chunk a read could not use: where it lies, why, and what it held (per topic, from its message index
    records when those are intact; None when they are damaged too)."""

    number: int  # position in the file, 0-based
    offset: int
    length: int
    start_ns: int
    end_ns: int
    reason: str
    messages: dict[str, int] | None = None

    def describe(self, total_chunks: int, episode_start_ns: int) -> str:
        held = ""
        if self.messages is not None:
            held = f"; it held {sum(self.messages.values())} messages ({format_counts(self.messages)})"
        return (f"chunk {self.number + 1} of {total_chunks} (bytes {self.offset}..{self.offset + self.length}, "
                f"{(self.start_ns - episode_start_ns) / 1e9:.2f}..{(self.end_ns - episode_start_ns) / 1e9:.2f} s) "
                f"is damaged: {self.reason}{held}")


@dataclass
class DamageLog:
    """What reads of one episode found damaged. `lost` is exact after a full read (statistics minus what was
    read); before that it sums the damaged chunks' message indexes."""

    chunks: dict[int, DamagedChunk] = field(default_factory=dict)  # by chunk offset
    problems: list[str] = field(default_factory=list)  # damage outside chunks (message indexes, data CRC)
    expected: dict[str, int] = field(default_factory=dict)  # topic -> messages the statistics record counts
    read_in_full: dict[str, int] | None = None  # topic -> messages a complete read returned
    total_chunks: int = 0
    start_ns: int = 0  # the episode's first log time (chunk times are described from it)

    @property
    def damaged(self) -> bool:
        return bool(self.chunks or self.problems or self.total_lost)

    @property
    def lost(self) -> dict[str, int]:
        if self.read_in_full is not None:
            return {t: n - self.read_in_full.get(t, 0) for t, n in sorted(self.expected.items())
                    if n != self.read_in_full.get(t, 0)}
        out: dict[str, int] = {}
        for chunk in self.chunks.values():
            for topic, n in (chunk.messages or {}).items():
                out[topic] = out.get(topic, 0) + n
        return dict(sorted(out.items()))

    @property
    def total_lost(self) -> int:
        return sum(self.lost.values())

    @property
    def total_expected(self) -> int:
        return sum(self.expected.values())

    def describe(self) -> str:
        parts = []
        if self.chunks:
            reasons = "; ".join(f"chunk {c.number + 1} of {self.total_chunks} at "
                                f"{(c.start_ns - self.start_ns) / 1e9:.2f}..{(c.end_ns - self.start_ns) / 1e9:.2f} s: "
                                f"{c.reason}" for c in list(self.chunks.values())[:3])
            more = f"; and {len(self.chunks) - 3} more" if len(self.chunks) > 3 else ""
            parts.append(f"{len(self.chunks)} damaged chunk(s) ({reasons}{more})")
        if self.total_lost or self.chunks:
            bound = "" if self.read_in_full is not None else "at least "
            lost = f" ({format_counts(self.lost)})" if self.lost else ""
            parts.append(f"{bound}{self.total_lost} of {self.total_expected} messages lost{lost}")
        parts += self.problems
        return "; ".join(parts)


def format_counts(counts: dict[str, int]) -> str:
    return ", ".join(f"{topic} {n}" for topic, n in sorted(counts.items()))
