"""Reads episodes: validation with clear errors, decoded messages per topic, and time-aligned samples at any rate.

Every consumer (viewer, dataset builder, replay, CLI) reads through `Episode`; nobody else parses MCAP bytes.
"""

from __future__ import annotations

import json
import os
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import struct
import zlib

import zstandard
from mcap.data_stream import ReadDataStream
from mcap.exceptions import McapError
from mcap.opcode import Opcode
from mcap.reader import make_reader
from mcap.records import Chunk
from mcap_protobuf.decoder import DecoderFactory

from adaptac_collect.contract import schema
from adaptac_collect.errors import AdaptacError

MCAP_MAGIC = b"\x89MCAP0\r\n"
_RECORD_HEADER = struct.Struct("<BQ")  # opcode, record length
_MESSAGE_HEADER = struct.Struct("<HIQQ")  # channel id, sequence, log time, publish time


class EpisodeError(AdaptacError):
    """An episode cannot be read. The message names the file, the problem and the fix."""

    def __init__(self, path: os.PathLike | str, problem: str, fix: str = ""):
        self.path = Path(path)
        self.problem = problem
        self.fix = fix
        super().__init__(f"{self.path}: {problem}" + (f" — {fix}" if fix else ""))


class TruncatedEpisodeError(EpisodeError):
    pass


class CorruptEpisodeError(EpisodeError):
    pass


class ForeignFileError(EpisodeError):
    pass


REPAIR_FIX = "run `adaptac-collect repair {path}` to recover every complete chunk into a valid episode"


@dataclass(frozen=True)
class TopicInfo:
    topic: str
    schema_name: str
    count: int
    first_ns: int
    last_ns: int

    @property
    def rate_hz(self) -> float:
        span = (self.last_ns - self.first_ns) / 1e9
        return (self.count - 1) / span if self.count > 1 and span > 0 else 0.0


@dataclass(frozen=True)
class Sample:
    topic: str
    log_time_ns: int
    publish_time_ns: int
    message: object


@dataclass(frozen=True)
class AlignedSample:
    """What every topic looked like at `time_ns`. `skew_ns[topic]` = time_ns - log time of the message chosen
    (positive: the message is older than the sample time). Topics with no message yet are absent."""

    time_ns: int
    messages: dict[str, Sample]
    skew_ns: dict[str, int]


def _check_container(path: Path) -> None:
    """Tell truncated, corrupt and foreign files apart before the MCAP library sees them."""
    if not path.exists():
        raise EpisodeError(path, "no such file", "check the path (episodes end in .mcap)")
    if path.is_dir():
        raise EpisodeError(path, "is a directory, not an episode file", "pass a .mcap file")
    size = path.stat().st_size
    with open(path, "rb") as f:
        head = f.read(len(MCAP_MAGIC))
        if head != MCAP_MAGIC:
            kind = "an empty file" if size == 0 else f"not an MCAP file (starts with {head[:8]!r})"
            raise ForeignFileError(path, kind, "pass an episode recorded by `adaptac-collect record`")
        f.seek(max(0, size - len(MCAP_MAGIC)))
        tail = f.read(len(MCAP_MAGIC))
    if size < 2 * len(MCAP_MAGIC) or tail != MCAP_MAGIC:
        raise TruncatedEpisodeError(
            path,
            "the file ends without the MCAP footer: it is truncated (an interrupted recording or an incomplete copy)",
            REPAIR_FIX.format(path=path),
        )


@dataclass(frozen=True, slots=True)
class _MessageRecord:
    channel_id: int
    sequence: int
    log_time: int
    publish_time: int
    data: bytes


def _chunk_messages(chunk: Chunk, validate_crc: bool) -> list[_MessageRecord]:
    """The message records of one chunk, parsed with struct over the decompressed bytes (the mcap library's
    generic record reader costs ~10x more per message; schema and channel records come from the summary)."""
    if chunk.compression == "zstd":
        data = zstandard.ZstdDecompressor().decompress(chunk.data, max_output_size=chunk.uncompressed_size)
    elif chunk.compression == "":
        data = bytes(chunk.data)
    else:  # lz4 and whatever else the library knows
        from mcap.stream_reader import get_chunk_data_stream

        stream, _ = get_chunk_data_stream(chunk, validate_crc)
        data = stream.read(chunk.uncompressed_size)
    if len(data) != chunk.uncompressed_size:
        raise McapError(f"chunk decompressed to {len(data)} bytes, its header says {chunk.uncompressed_size}")
    if validate_crc and chunk.uncompressed_crc != 0 and zlib.crc32(data) != chunk.uncompressed_crc:
        raise McapError(f"chunk CRC mismatch (expected {chunk.uncompressed_crc:#x})")
    out = []
    offset, size = 0, len(data)
    message_opcode = Opcode.MESSAGE
    while offset < size:
        opcode, length = _RECORD_HEADER.unpack_from(data, offset)
        body = offset + _RECORD_HEADER.size
        offset = body + length
        if offset > size:
            raise McapError(f"a record in a chunk runs {offset - size} bytes past the chunk's end")
        if opcode == message_opcode:
            channel_id, sequence, log_time, publish_time = _MESSAGE_HEADER.unpack_from(data, body)
            out.append(_MessageRecord(channel_id, sequence, log_time, publish_time,
                                      data[body + _MESSAGE_HEADER.size : offset]))
    return out


class Episode:
    """An open, validated episode. Use as a context manager or call `close()`.

    `trim_s=(start, end)` restricts every read to that window, in seconds from the episode start (the curation
    index stores trims this way; every reader honours them here).
    """

    def __init__(self, path: os.PathLike | str, trim_s: tuple[float | None, float | None] | None = None):
        self.path = Path(path)
        _check_container(self.path)
        self._file = open(self.path, "rb")
        try:
            self._reader = make_reader(self._file)
            summary = self._reader.get_summary()
            if summary is None:
                raise TruncatedEpisodeError(self.path, "the file has no summary section", REPAIR_FIX.format(path=path))
            self._summary = summary
            self.header = self._reader.get_header()
            self.metadata = {m.name: dict(m.metadata) for m in self._reader.iter_metadata()}
            self._attachments = {a.name: a for a in self._reader.iter_attachments()}
        except EpisodeError:
            self._file.close()
            raise
        except (McapError, ValueError, KeyError, OSError, EOFError) as exc:
            self._file.close()
            raise CorruptEpisodeError(self.path, f"the MCAP structure is corrupt ({type(exc).__name__}: {exc})",
                                      REPAIR_FIX.format(path=path)) from exc
        if schema.METADATA_EPISODE not in self.metadata:
            self._file.close()
            raise ForeignFileError(
                self.path,
                f"an MCAP file but not an adaptac episode: it has no '{schema.METADATA_EPISODE}' metadata record "
                f"(profile {self.header.profile!r}, written by {self.header.library!r})",
                "pass an episode recorded by `adaptac-collect record`",
            )
        try:
            self.info = schema.EpisodeInfo.from_record(self.metadata[schema.METADATA_EPISODE])
        except (KeyError, ValueError) as exc:
            self._file.close()
            raise CorruptEpisodeError(self.path, f"the episode metadata record is malformed ({exc})") from exc
        major = self.info.schema_version.split(".")[0]
        if major != str(schema.SCHEMA_MAJOR):
            self._file.close()
            raise EpisodeError(
                self.path,
                f"episode schema version {self.info.schema_version} is not readable by this adaptac "
                f"(reads {schema.SCHEMA_MAJOR}.x)",
                "install the adaptac version that recorded it",
            )
        self._decoders = DecoderFactory()
        stats = summary.statistics
        self.start_ns = stats.message_start_time if stats and stats.message_count else self.info.start_time_ns
        self.end_ns = stats.message_end_time if stats and stats.message_count else self.start_ns
        self.trim_s = trim_s
        self.window_ns = self._window(trim_s)

    # ---- metadata ----------------------------------------------------------------------------------------------
    def _window(self, trim_s) -> tuple[int, int]:
        start, end = self.start_ns, self.end_ns
        if trim_s is not None:
            if trim_s[0] is not None:
                start = max(start, self.start_ns + int(trim_s[0] * 1e9))
            if trim_s[1] is not None:
                end = min(end, self.start_ns + int(trim_s[1] * 1e9))
            if end < start:
                raise EpisodeError(self.path, f"trim {trim_s} leaves nothing of a {self.duration_s:.1f} s episode",
                                   "choose a trim inside the episode")
        return start, end

    @property
    def duration_s(self) -> float:
        return (self.end_ns - self.start_ns) / 1e9

    @property
    def calibration(self) -> dict:
        record = self.metadata.get(schema.METADATA_CALIBRATION, {})
        return {k: json.loads(v) for k, v in record.items()}

    @property
    def hand_model_urdf(self) -> str | None:
        attachment = self._attachments.get(schema.ATTACHMENT_HAND_MODEL)
        return attachment.data.decode() if attachment is not None else None

    @property
    def end_record(self) -> dict[str, str] | None:
        return self.metadata.get(schema.METADATA_EPISODE_END)

    def topics(self) -> dict[str, TopicInfo]:
        """Topic -> counts and time span, from the summary (no message is read). Counts are exact; first/last times
        (and so rates) are those of the chunks holding the topic, exact to within one chunk's span. Exact times:
        `topic_times()` or `episode_summary.summarize()`."""
        counts = self._summary.statistics.channel_message_counts if self._summary.statistics else {}
        spans: dict[int, list[int]] = {}
        for index in self._summary.chunk_indexes:
            for channel_id in index.message_index_offsets:
                span = spans.setdefault(channel_id, [index.message_end_time, index.message_start_time])
                span[0] = min(span[0], index.message_start_time)
                span[1] = max(span[1], index.message_end_time)
        out = {}
        for channel_id, channel in self._summary.channels.items():
            schema_record = self._summary.schemas.get(channel.schema_id)
            first, last = spans.get(channel_id, [0, 0])
            out[channel.topic] = TopicInfo(
                channel.topic, schema_record.name if schema_record else "", counts.get(channel_id, 0), first, last
            )
        return out

    def topic_times(self, topic: str) -> np.ndarray:
        """Exact log times (ns) of a topic's messages within the window (reads the topic's chunks)."""
        return np.array([s.log_time_ns for s in self.messages(topic, decode=False)], dtype=np.int64)

    # ---- messages ----------------------------------------------------------------------------------------------
    def _decode(self, schema_record, channel, message):
        cls = schema.MESSAGE_TYPES.get(schema_record.name) if schema_record else None
        try:
            if cls is not None:
                return cls.FromString(message.data)
            decoder = self._decoders.decoder_for(channel.message_encoding, schema_record)
            if decoder is None:
                return message.data
            return decoder(message.data)
        except Exception as exc:  # protobuf raises its own DecodeError type
            raise CorruptEpisodeError(
                self.path, f"message on {channel.topic} at log time {message.log_time} does not decode ({exc})"
            ) from exc

    def messages(
        self,
        topics: str | Iterable[str] | None = None,
        start_ns: int | None = None,
        end_ns: int | None = None,
        decode: bool = True,
        validate_crcs: bool = False,
    ) -> Iterator[Sample]:
        """Messages in log-time order within the trim window (and [start_ns, end_ns] if given).

        Damaged chunks raise CorruptEpisodeError (decompression and record parsing catch damage; `validate_crcs`
        also checks every chunk's CRC, as `verify()` does).
        """
        if isinstance(topics, str):
            topics = [topics]
        start = self.window_ns[0] if start_ns is None else max(start_ns, self.window_ns[0])
        end = self.window_ns[1] if end_ns is None else min(end_ns, self.window_ns[1])
        channels = self._summary.channels
        topic_set = None if topics is None else set(topics)
        wanted = {cid for cid, ch in channels.items() if topic_set is None or ch.topic in topic_set}
        try:
            for record in self._ordered_records(wanted, start, end, validate_crcs):
                channel = channels[record.channel_id]
                if decode:
                    schema_record = self._summary.schemas.get(channel.schema_id)
                    payload = self._decode(schema_record, channel, record)
                else:
                    payload = record.data
                yield Sample(channel.topic, record.log_time, record.publish_time, payload)
        except EpisodeError:
            raise
        except Exception as exc:  # McapError, CRC errors, zstd/lz4 errors, struct errors: all mean a damaged chunk
            raise CorruptEpisodeError(
                self.path, f"a chunk is corrupt ({type(exc).__name__}: {exc})", REPAIR_FIX.format(path=self.path)
            ) from exc

    def _ordered_records(self, channel_ids: set[int], start: int, end: int, validate_crcs: bool) -> Iterator:
        """Message records of `channel_ids` in [start, end], in log-time order, one chunk in memory at a time.

        Chunks are read in order of their first message; a message is released once no later chunk can hold an
        earlier one (every later chunk starts after it). One sort per chunk instead of a heap operation per message:
        this is the reader's hot path (a 60 s episode holds ~30k messages).
        """
        if not self._summary.chunk_indexes:  # an unchunked file: let the library read it linearly
            topics = [self._summary.channels[cid].topic for cid in channel_ids]
            for _, _, record in self._reader.iter_messages(topics=topics, starting_at=start, ending_at=end):
                yield record
            return
        chunks = sorted(
            (c for c in self._summary.chunk_indexes
             if c.message_end_time >= start and c.message_start_time <= end
             and any(cid in channel_ids for cid in c.message_index_offsets)),
            key=lambda c: (c.message_start_time, c.chunk_start_offset),
        )
        pending: list = []
        for k, index in enumerate(chunks):
            self._file.seek(index.chunk_start_offset + 1 + 8)  # past the record's opcode and length
            chunk = Chunk.read(ReadDataStream(self._file))
            for record in _chunk_messages(chunk, validate_crcs):
                if record.channel_id in channel_ids and start <= record.log_time <= end:
                    pending.append(record)
            horizon = chunks[k + 1].message_start_time if k + 1 < len(chunks) else None
            pending.sort(key=lambda r: r.log_time)  # stable: equal stamps keep their write order
            if horizon is None:
                yield from pending
                pending = []
                continue
            cut = 0
            while cut < len(pending) and pending[cut].log_time < horizon:
                cut += 1
            yield from pending[:cut]
            del pending[:cut]

    def verify(self) -> int:
        """Read and CRC-check every chunk; returns the number of messages. Raises CorruptEpisodeError."""
        return sum(1 for _ in self.messages(decode=False, validate_crcs=True))

    def aligned(
        self,
        rate_hz: float,
        topics: Iterable[str],
        mode: str = "previous",
        start_ns: int | None = None,
        end_ns: int | None = None,
    ) -> list[AlignedSample]:
        """Samples on a regular grid at `rate_hz` across the window.

        mode "previous": the newest message at or before each sample time (causal: what a controller had then);
        mode "nearest": the message closest in time. One streaming pass; only chosen messages are decoded.
        """
        if rate_hz <= 0:
            raise ValueError(f"rate must be positive, got {rate_hz}")
        if mode not in ("previous", "nearest"):
            raise ValueError(f"mode must be 'previous' or 'nearest', got {mode!r}")
        topics = list(topics)
        start = self.window_ns[0] if start_ns is None else start_ns
        end = self.window_ns[1] if end_ns is None else end_ns
        period_ns = 1e9 / rate_hz
        # Integer arithmetic: epoch nanoseconds exceed float64's exact range.
        grid = [start + round(i * period_ns) for i in range(int((end - start) // period_ns) + 1)]
        choice: dict[str, list[tuple[int, int, bytes] | None]] = {t: [None] * len(grid) for t in topics}
        previous: dict[str, tuple[int, int, bytes]] = {}
        next_index = dict.fromkeys(topics, 0)
        # Messages after the window can still be the nearest to its last sample: read one period beyond it.
        read_end = end + (int(period_ns) if mode == "nearest" else 0)
        for sample in self.messages(topics, start_ns=None, end_ns=read_end, decode=False):
            topic = sample.topic
            current = (sample.log_time_ns, sample.publish_time_ns, sample.message)
            j = next_index[topic]
            while j < len(grid) and grid[j] < current[0]:
                before = previous.get(topic)
                if mode == "previous":
                    choice[topic][j] = before
                elif before is None:
                    choice[topic][j] = current
                else:
                    choice[topic][j] = before if grid[j] - before[0] <= current[0] - grid[j] else current
                j += 1
            next_index[topic] = j
            previous[topic] = current
        for topic in topics:
            for j in range(next_index[topic], len(grid)):
                choice[topic][j] = previous.get(topic)
        schema_names = {t: info.schema_name for t, info in self.topics().items()}
        decoded: dict[int, object] = {}  # a message chosen for several sample times is decoded once
        out = []
        for j, t in enumerate(grid):
            messages, skews = {}, {}
            for topic in topics:
                chosen = choice[topic][j]
                if chosen is None or (mode == "previous" and chosen[0] > t):
                    continue
                if id(chosen) not in decoded:
                    cls = schema.MESSAGE_TYPES.get(schema_names.get(topic, "")) or schema.message_type_for_topic(topic)
                    decoded[id(chosen)] = cls.FromString(chosen[2])
                message = decoded[id(chosen)]
                messages[topic] = Sample(topic, chosen[0], chosen[1], message)
                skews[topic] = t - chosen[0]
            out.append(AlignedSample(t, messages, skews))
        return out

    # ---- lifecycle ---------------------------------------------------------------------------------------------
    def close(self) -> None:
        self._file.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def open_episode(path, trim_s=None) -> Episode:
    return Episode(path, trim_s=trim_s)

