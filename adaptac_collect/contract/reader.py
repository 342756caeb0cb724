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

from mcap.opcode import Opcode
from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory

from adaptac_collect.contract import integrity, schema
from adaptac_collect.contract.integrity import MCAP_MAGIC, DamageLog, StructureDamage
from adaptac_collect.errors import AdaptacError

_RECORD_HEADER = integrity.RECORD_HEADER
_MESSAGE_HEADER = integrity.MESSAGE_HEADER
# on_damage: "raise" (the default: any damage is an error) or "skip" (damaged chunks are left out and counted in
# `Episode.damage`; for tools that report damage, never for training data).
DAMAGE_MODES = ("raise", "skip")
_DATA_CRC_BLOCK_BYTES = 1 << 20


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


def _check_container(path: Path, allow_appended: bool = False) -> tuple[int, str | None]:
    """Tell truncated, corrupt and foreign files apart before the MCAP structure is read. Returns the size of the
    MCAP data and, with `allow_appended`, a note on bytes appended after its footer (else they raise)."""
    if not path.exists():
        raise EpisodeError(path, "no such file", "check the path (episodes end in .mcap)")
    if path.is_dir():
        raise EpisodeError(path, "is a directory, not an episode file", "pass a .mcap file")
    size = path.stat().st_size
    with open(path, "rb") as f:
        head = f.read(len(MCAP_MAGIC))
        if 0 < size < len(MCAP_MAGIC) and MCAP_MAGIC.startswith(head):
            raise TruncatedEpisodeError(path, f"the file is cut inside the MCAP magic ({size} bytes): nothing was "
                                              f"recorded", "re-record the episode")
        if head != MCAP_MAGIC:
            kind = "an empty file" if size == 0 else f"not an MCAP file (starts with {head[:8]!r})"
            raise ForeignFileError(path, kind, "pass an episode recorded by `adaptac-collect record`")
        f.seek(max(0, size - len(MCAP_MAGIC) - integrity.FOOTER_BYTES))
        end = f.read(len(MCAP_MAGIC) + integrity.FOOTER_BYTES)
        tail = end[-len(MCAP_MAGIC):]
        appended = 0 if integrity.ends_with_footer(end) else integrity.bytes_after_footer(f, size)
    if appended:
        problem = (f"{appended} bytes of something else follow the end of the episode (its footer ends at byte "
                   f"{size - appended})")
        if allow_appended:
            return size - appended, problem
        raise CorruptEpisodeError(path, problem, REPAIR_FIX.format(path=path))
    if size < 2 * len(MCAP_MAGIC) + integrity.FOOTER_BYTES or tail != MCAP_MAGIC:
        raise TruncatedEpisodeError(
            path,
            "the file ends without the MCAP footer: it is truncated (an interrupted recording or an incomplete copy)",
            REPAIR_FIX.format(path=path),
        )
    return size, None


@dataclass(frozen=True, slots=True)
class _MessageRecord:
    channel_id: int
    sequence: int
    log_time: int
    publish_time: int
    data: bytes


def _chunk_messages(data: bytes) -> list[_MessageRecord]:
    """The message records of one chunk's uncompressed bytes, parsed with struct (the mcap library's generic record
    reader costs ~10x more per message; schema and channel records come from the summary)."""
    out = []
    offset, size = 0, len(data)
    message_opcode = Opcode.MESSAGE
    header_size = _RECORD_HEADER.size
    while offset < size:
        if offset + header_size > size:
            raise StructureDamage("a record header in the chunk is cut off")
        opcode, length = _RECORD_HEADER.unpack_from(data, offset)
        body = offset + header_size
        offset = body + length
        if offset > size:
            raise StructureDamage(f"a record in the chunk runs {offset - size} bytes past the chunk's end")
        if opcode == message_opcode:
            if length < _MESSAGE_HEADER.size:
                raise StructureDamage("a message record in the chunk is shorter than its header")
            channel_id, sequence, log_time, publish_time = _MESSAGE_HEADER.unpack_from(data, body)
            out.append(_MessageRecord(channel_id, sequence, log_time, publish_time,
                                      data[body + _MESSAGE_HEADER.size : offset]))
    return out


class Episode:
    """An open, validated episode. Use as a context manager or call `close()`.

    `trim_s=(start, end)` restricts every read to that window, in seconds from the episode start (the curation
    index stores trims this way; every reader honours them here).

    Damage never passes silently. Opening checks the summary (its CRC, the statistics against the indexes, the
    indexes against the data section); every chunk a read touches is checked against its index and its CRC; a read
    of every message matches the per-channel counts of the statistics record. With `on_damage="raise"` (the
    default) any damage raises CorruptEpisodeError naming the file, the damage and `adaptac-collect repair`; with
    `on_damage="skip"` damaged chunks are left out and `self.damage` counts them and, after a full read, exactly
    which messages of which topic are missing.
    """

    def __init__(self, path: os.PathLike | str, trim_s: tuple[float | None, float | None] | None = None,
                 on_damage: str = "raise"):
        if on_damage not in DAMAGE_MODES:
            raise ValueError(f"on_damage must be one of {DAMAGE_MODES}, got {on_damage!r}")
        self.path = Path(path)
        self.on_damage = on_damage
        size, appended = _check_container(self.path, allow_appended=on_damage == "skip")
        self._file = open(self.path, "rb")
        try:
            self._open(size)
            if appended:
                self.damage.problems.append(appended)
            self.trim_s = trim_s
            self.window_ns = self._window(trim_s)
        except BaseException:
            self._file.close()
            raise

    def _damaged(self, problem: str) -> CorruptEpisodeError:
        return CorruptEpisodeError(self.path, problem, REPAIR_FIX.format(path=self.path))

    def _open(self, size: int) -> None:
        try:
            self._layout = integrity.read_layout(self._file, size)
            summary = integrity.read_summary(self._file, self._layout)
        except StructureDamage as exc:
            raise self._damaged(f"the MCAP structure is damaged: {exc}") from exc
        if summary is None:
            raise TruncatedEpisodeError(self.path, "the file has no summary section", REPAIR_FIX.format(path=self.path))
        self._summary = summary
        self.header = self._layout.header
        self.damage = DamageLog()
        self.metadata, self._attachments = {}, {}
        for indexes, check, into in ((summary.metadata_indexes, integrity.check_metadata, self.metadata),
                                     (summary.attachment_indexes, integrity.check_attachment, self._attachments)):
            for index in indexes:
                try:
                    record = check(self._read_extent(index.offset, index.length), index)
                except StructureDamage as exc:
                    # Skipping damage may do without a damaged calibration, end record or attachment, never without
                    # the episode record itself.
                    if self.on_damage == "raise" or index.name == schema.METADATA_EPISODE:
                        raise self._damaged(f"the MCAP structure is damaged: {exc}") from exc
                    self.damage.problems.append(f"{exc} (left out)")
                    continue
                into[record.name] = dict(record.metadata) if into is self.metadata else record
        if schema.METADATA_EPISODE not in self.metadata:
            raise ForeignFileError(
                self.path,
                f"an MCAP file but not an adaptac episode: it has no '{schema.METADATA_EPISODE}' metadata record "
                f"(profile {self.header.profile!r}, written by {self.header.library!r})",
                "pass an episode recorded by `adaptac-collect record`",
            )
        try:
            self.info = schema.EpisodeInfo.from_record(self.metadata[schema.METADATA_EPISODE])
        except (KeyError, ValueError) as exc:
            raise CorruptEpisodeError(self.path, f"the episode metadata record is malformed ({exc})") from exc
        major = self.info.schema_version.split(".")[0]
        if major != str(schema.SCHEMA_MAJOR):
            if self._data_section_crc_fails():  # a flipped bit in the version string, not another adaptac's file
                raise self._damaged(f"the episode metadata is damaged (schema version reads "
                                    f"{self.info.schema_version!r} and the data section fails its CRC)")
            raise EpisodeError(
                self.path,
                f"episode schema version {self.info.schema_version} is not readable by this adaptac "
                f"(reads {schema.SCHEMA_MAJOR}.x)",
                "install the adaptac version that recorded it",
            )
        try:
            integrity.check_summary(summary, self._layout)
        except StructureDamage as exc:
            if self.on_damage == "raise":
                raise self._damaged(f"the file does not account for its own contents: {exc}") from exc
            self.damage.problems.append(str(exc))
        self._decoders = DecoderFactory()
        stats = summary.statistics
        for channel_id, count in (stats.channel_message_counts if stats else {}).items():
            topic = summary.channels[channel_id].topic if channel_id in summary.channels else f"channel {channel_id}"
            self.damage.expected[topic] = self.damage.expected.get(topic, 0) + count
        self._chunk_numbers = {c.chunk_start_offset: k for k, c in
                               enumerate(sorted(summary.chunk_indexes, key=lambda c: c.chunk_start_offset))}
        self.start_ns = stats.message_start_time if stats and stats.message_count else self.info.start_time_ns
        self.end_ns = stats.message_end_time if stats and stats.message_count else self.start_ns
        self.damage.total_chunks, self.damage.start_ns = len(self._chunk_numbers), self.start_ns

    def _read_extent(self, offset: int, length: int) -> bytes:
        """`length` bytes at `offset`, which an index claims lie inside the data section."""
        if not (self._layout.header_end <= offset and offset + length <= self._layout.data_end):
            raise StructureDamage(f"an index points at bytes {offset}..{offset + length}, outside the data section "
                                  f"({self._layout.header_end}..{self._layout.data_end})")
        self._file.seek(offset)
        return self._file.read(length)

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
    ) -> Iterator[Sample]:
        """Messages in log-time order within the trim window (and [start_ns, end_ns] if given).

        Every chunk read is checked (header against the chunk index, CRC, records); a read of every message also
        checks the per-topic counts against the statistics record. Damage raises CorruptEpisodeError, or with
        `on_damage="skip"` leaves the chunk out and counts it in `self.damage`.
        """
        if isinstance(topics, str):
            topics = [topics]
        start = self.window_ns[0] if start_ns is None else max(start_ns, self.window_ns[0])
        end = self.window_ns[1] if end_ns is None else min(end_ns, self.window_ns[1])
        channels = self._summary.channels
        topic_set = None if topics is None else set(topics)
        wanted = {cid for cid, ch in channels.items() if topic_set is None or ch.topic in topic_set}
        stats = self._summary.statistics
        whole = (topic_set is None and stats is not None
                 and start <= stats.message_start_time and end >= stats.message_end_time)
        counts: dict[str, int] = {}
        try:
            for record in self._ordered_records(wanted, start, end):
                channel = channels[record.channel_id]
                if whole:
                    counts[channel.topic] = counts.get(channel.topic, 0) + 1
                if decode:
                    schema_record = self._summary.schemas.get(channel.schema_id)
                    payload = self._decode(schema_record, channel, record)
                else:
                    payload = record.data
                yield Sample(channel.topic, record.log_time, record.publish_time, payload)
        except EpisodeError:
            raise
        except Exception as exc:  # McapError, zstd/lz4 errors, struct errors: all mean a damaged chunk
            raise self._damaged(f"a chunk is corrupt ({type(exc).__name__}: {exc})") from exc
        if whole:
            self._account_full_read(counts)

    def _account_full_read(self, counts: dict[str, int]) -> None:
        """Every message was read: what came back must be what the statistics record counts, topic by topic."""
        self.damage.read_in_full = {t: counts.get(t, 0) for t in self.damage.expected} | counts
        if self.damage.lost and self.on_damage == "raise":
            raise self._damaged(f"a read of every message returned {sum(counts.values())} of "
                                f"{self.damage.total_expected} messages the statistics record counts "
                                f"({integrity.format_counts(self.damage.lost)} missing)")

    def _chunk_records(self, index) -> list[_MessageRecord] | None:
        """The message records of one chunk, checked; None for a damaged chunk when skipping damage."""
        try:
            return _chunk_messages(self._checked_chunk_data(index))
        except StructureDamage as exc:
            damaged = self._note_damaged_chunk(index, str(exc))
            if self.on_damage == "raise":
                raise self._damaged(damaged.describe(len(self._chunk_numbers), self.start_ns)) from exc
            return None

    def _checked_chunk_data(self, index) -> bytes:
        """One chunk's uncompressed records, its header checked against its index and its CRC checked."""
        chunk = integrity.parse_chunk(self._read_extent(index.chunk_start_offset, index.chunk_length),
                                      file_offset=index.chunk_start_offset)
        integrity.check_chunk_against_index(chunk, index)
        return integrity.decompress_chunk(chunk)

    def _note_damaged_chunk(self, index, reason: str) -> integrity.DamagedChunk:
        held = None
        try:
            entries = integrity.message_index_entries(
                self._read_extent(index.chunk_start_offset + index.chunk_length, index.message_index_length),
                index.chunk_start_offset + index.chunk_length)
            channels = self._summary.channels
            held = {}
            for channel_id, items in entries.items():
                topic = channels[channel_id].topic if channel_id in channels else f"channel {channel_id}"
                held[topic] = held.get(topic, 0) + len(items)
        except StructureDamage:
            pass  # the message index records are damaged too: what the chunk held is known after a full read
        damaged = integrity.DamagedChunk(self._chunk_numbers.get(index.chunk_start_offset, -1),
                                         index.chunk_start_offset, index.chunk_length, index.message_start_time,
                                         index.message_end_time, reason, held)
        self.damage.chunks.setdefault(index.chunk_start_offset, damaged)
        return damaged

    def _ordered_records(self, channel_ids: set[int], start: int, end: int) -> Iterator:
        """Message records of `channel_ids` in [start, end], in log-time order, one chunk in memory at a time.

        Chunks are read in order of their first message; a message is released once no later chunk can hold an
        earlier one (every later chunk starts after it). One sort per chunk instead of a heap operation per message:
        this is the reader's hot path (a 60 s episode holds ~30k messages).
        """
        if not self._summary.chunk_indexes:  # an unchunked file: let the library read it linearly
            if not self._summary.statistics or not self._summary.statistics.message_count:
                return
            topics = [self._summary.channels[cid].topic for cid in channel_ids]
            self._file.seek(0)
            for _, _, record in make_reader(self._file).iter_messages(topics=topics, starting_at=start,
                                                                      ending_at=end):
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
            for record in self._chunk_records(index) or ():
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

    def damage_report(self) -> DamageLog:
        """Check everything, whatever the trim or damage mode: every chunk (as a read does), each chunk's message
        index records against its messages, the data section CRC where the writer computed one, and the counts of
        every topic against the statistics. Never raises for damage: returns what it found."""
        log = DamageLog(expected=dict(self.damage.expected), problems=list(self.damage.problems),
                        total_chunks=self.damage.total_chunks, start_ns=self.damage.start_ns)
        counts: dict[str, int] = {}
        channels = self._summary.channels

        def count(channel_id: int) -> None:
            topic = channels[channel_id].topic if channel_id in channels else f"channel {channel_id}"
            counts[topic] = counts.get(topic, 0) + 1

        if not self._summary.chunk_indexes:
            for record in self._ordered_records(set(channels), 0, 2**64 - 1):
                count(record.channel_id)
        saved, self.damage = self.damage, log
        try:
            for index in sorted(self._summary.chunk_indexes, key=lambda c: c.chunk_start_offset):
                try:
                    data = self._checked_chunk_data(index)
                    found: dict[int, list[tuple[int, int]]] = {}
                    for opcode, body, _ in integrity.chunk_record_spans(data):
                        if opcode == Opcode.MESSAGE:
                            channel_id, _, log_time, _ = _MESSAGE_HEADER.unpack_from(data, body)
                            found.setdefault(channel_id, []).append((log_time, body - _RECORD_HEADER.size))
                except StructureDamage as exc:
                    self._note_damaged_chunk(index, str(exc))
                    continue
                for channel_id, entries in found.items():
                    for _ in entries:
                        count(channel_id)
                problem = self._message_index_problem(index, found)
                if problem:
                    log.problems.append(problem)
        finally:
            self.damage = saved
        log.read_in_full = {t: counts.get(t, 0) for t in log.expected} | counts
        if self._data_section_crc_fails():
            log.problems.append(f"the data section fails its CRC (the Data End record says "
                                f"{self._layout.data_section_crc:#010x}): a metadata, attachment or index record "
                                f"is damaged")
        return log

    def _data_section_crc_fails(self) -> bool:
        """Whether the data section's bytes disagree with the CRC in its Data End record (False when the writer
        computed none). Reads the whole data section: for verify() and for explaining a metadata record that looks
        wrong, not for every open."""
        if not self._layout.data_section_crc:
            return False
        crc = 0
        self._file.seek(0)
        remaining = self._layout.data_end
        while remaining > 0:
            block = self._file.read(min(remaining, _DATA_CRC_BLOCK_BYTES))
            if not block:
                break
            crc = integrity.fast_crc32(block, crc)
            remaining -= len(block)
        return crc != self._layout.data_section_crc

    def _message_index_problem(self, index, found: dict[int, list[tuple[int, int]]]) -> str | None:
        """Why a readable chunk's message index records disagree with its messages (`found`: channel id ->
        [(log time, record offset)]), or None."""
        if not index.message_index_length:
            return None  # written without message indexes
        number = self._chunk_numbers.get(index.chunk_start_offset, -1) + 1
        after = index.chunk_start_offset + index.chunk_length
        try:
            indexed = integrity.message_index_entries(self._read_extent(after, index.message_index_length), after)
        except StructureDamage as exc:
            return f"the message index records of chunk {number} are damaged: {exc}"
        if {c: sorted(v) for c, v in indexed.items()} != {c: sorted(v) for c, v in found.items()}:
            return f"the message index records of chunk {number} do not match its messages"
        if set(index.message_index_offsets) != set(indexed):
            return f"the chunk index of chunk {number} lists channels its message index records do not"
        return None

    def verify(self) -> int:
        """Check the whole file (`damage_report`); returns the number of messages. Raises CorruptEpisodeError naming
        everything found damaged and what is lost."""
        log = self.damage_report()
        if log.damaged:
            raise self._damaged(log.describe())
        return sum(log.read_in_full.values())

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

