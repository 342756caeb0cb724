"""Damage never passes silently: real episodes on disk, damaged the ways files get damaged, read back.

Two sources of real MCAP files: an episode recorded by the real CLI on the sim rig in lockstep (a 44-copy sweep after
issue 14's 43: truncations, bit flips, zeroed 4 KB blocks, garbage tails, empty, foreign, not MCAP), and small episodes
the episode writer puts on disk with many chunks (the hypothesis property: random damage, every read returns exactly
the original messages or raises EpisodeError; repair never raises anything else and keeps only original messages).
"""

from __future__ import annotations

import random
import subprocess
import sys
import uuid
from collections import Counter
from pathlib import Path

import numpy as np
import pytest
from episode_factory import REPO, record_sim_episodes
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from adaptac_collect.contract import codec, schema
from adaptac_collect.contract.reader import CorruptEpisodeError, Episode, EpisodeError
from adaptac_collect.contract.repair import repair
from adaptac_collect.contract.writer import EpisodeWriter, WriterConfig
from adaptac_collect.devices.base import TactileFrame
from viewer.index import analyze_file

T0 = 1_800_000_000_000_000_000
JOINTS = [str(i) for i in range(16)]
ZERO_BLOCK = 4096


def read_all(path: Path, **kwargs) -> list[tuple]:
    with Episode(path, **kwargs) as episode:
        return [(s.topic, s.log_time_ns, s.publish_time_ns, s.message) for s in episode.messages(decode=False)]


def reads_exactly_or_reports(path: Path, original: list[tuple], trim_s=(0.3, 0.7)) -> bool:
    """Every way of reading `path` returns exactly what the same read of the intact file returns, or raises
    EpisodeError. Returns True when every read raised or the file verified as damaged (damage was reported)."""
    def attempt(read):
        try:
            return read()
        except EpisodeError:
            return None

    whole = attempt(lambda: read_all(path))
    assert whole is None or whole == original, "a full read returned other messages without an error"
    topic = original[len(original) // 2][0]
    subset = attempt(lambda: read_all_topic(path, topic))
    assert subset is None or subset == [m for m in original if m[0] == topic], "a one-topic read differs silently"
    start, end = original[0][1], original[-1][1]
    window = (start + int(trim_s[0] * (end - start)), start + int(trim_s[1] * (end - start)))
    trimmed = attempt(lambda: read_window(path, *window))
    assert trimmed is None or trimmed == [m for m in original if window[0] <= m[1] <= window[1]], \
        "a windowed read differs silently"

    def verified():
        with Episode(path) as episode:
            return episode.verify()

    count = attempt(verified)
    assert count is None or count == len(original)
    return count is None


def skips_with_an_exact_count(path: Path, original: list[tuple]) -> None:
    """The explicit lenient mode returns original messages only, and counts exactly, per topic, what it left out."""
    try:
        with Episode(path, on_damage="skip") as episode:
            got = [(s.topic, s.log_time_ns, s.publish_time_ns, s.message) for s in episode.messages(decode=False)]
            damage = episode.damage
    except EpisodeError:
        return  # not even the summary can be trusted: nothing is read
    assert not Counter(got) - Counter(original), "skip mode returned messages the original does not hold"
    missing = Counter(m[0] for m in (Counter(original) - Counter(got)).elements())
    assert damage.lost == dict(missing), "skip mode left messages out without counting them"
    if missing:
        assert damage.damaged and f"{sum(missing.values())} of {len(original)} messages lost" in damage.describe()


def read_all_topic(path, topic):
    with Episode(path) as episode:
        return [(s.topic, s.log_time_ns, s.publish_time_ns, s.message) for s in episode.messages(topic, decode=False)]


def read_window(path, start_ns, end_ns):
    with Episode(path) as episode:
        return [(s.topic, s.log_time_ns, s.publish_time_ns, s.message)
                for s in episode.messages(start_ns=start_ns, end_ns=end_ns, decode=False)]


def chunk_extents(path: Path) -> list[tuple[int, int, list[tuple]]]:
    """(start, end, messages) of every chunk of an intact file, from the mcap library's own reader."""
    from mcap.reader import make_reader
    from mcap.records import Chunk, Message
    from mcap.stream_reader import StreamReader, breakup_chunk

    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
        topics = {cid: ch.topic for cid, ch in summary.channels.items()}
        out = []
        for index in sorted(summary.chunk_indexes, key=lambda c: c.chunk_start_offset):
            f.seek(index.chunk_start_offset)
            record = next(iter(StreamReader(f, skip_magic=True, emit_chunks=True).records))
            assert isinstance(record, Chunk)
            messages = [(topics[m.channel_id], m.log_time, m.publish_time, m.data)
                        for m in breakup_chunk(record, validate_crc=True) if isinstance(m, Message)]
            out.append((index.chunk_start_offset, index.chunk_start_offset + index.chunk_length, messages))
    return out


def check_repair(path: Path, original: list[tuple], untouched: list[tuple] | None, out: Path) -> str:
    """Repair never raises anything but EpisodeError; what it keeps verifies, is original messages only, and
    includes every message of the chunks the damage did not touch (`untouched`; None: not known)."""
    try:
        report = repair(path, out)
    except EpisodeError as exc:
        assert str(path) in str(exc)
        assert not out.exists()
        return f"refused: {exc.problem}"
    with Episode(out) as repaired:
        assert repaired.verify() == report.messages
        kept = [(s.topic, s.log_time_ns, s.publish_time_ns, s.message) for s in repaired.messages(decode=False)]
    invented = Counter(kept) - Counter(original)
    assert not invented, f"repair invented or duplicated {sum(invented.values())} messages"
    if untouched is not None:
        # an undamaged chunk loses messages only when the damaged chunk that defined their channel took the
        # definition with it (and no intact summary has a copy): those are counted, never silently gone
        missing = Counter(untouched) - Counter(kept)
        assert sum(missing.values()) <= report.messages_unattributed, (
            f"repair lost {sum(missing.values())} messages of undamaged chunks "
            f"({sorted({(m[0], m[1]) for m in missing})[:5]}); {report.problems[:5]}")
    assert sum(report.per_topic.values()) == len(kept) == report.messages
    return f"kept {len(kept)} of {len(original)}"


# ---- the 43-copy sweep on a real sim episode -------------------------------------------------------------------------
@pytest.fixture(scope="module")
def sim_episode(tmp_path_factory) -> Path:
    return record_sim_episodes(tmp_path_factory.mktemp("sim"), ["grasp"], seconds=3.0)[0]


def damaged_copies(path: Path) -> dict[str, tuple[bytes, tuple[int, int] | None]]:
    """name -> (bytes, damaged byte range or None for damage outside every chunk) for each of the sweep's shapes."""
    data = path.read_bytes()
    n = len(data)
    with Episode(path) as episode:
        layout, summary = episode._layout, episode._summary
    chunks = sorted(summary.chunk_indexes, key=lambda c: c.chunk_start_offset)
    middle = chunks[len(chunks) // 2]
    metadata = {m.name: m for m in summary.metadata_indexes}[schema.METADATA_EPISODE]
    attachment = summary.attachment_indexes[0]
    data_start, data_end = layout.header_end, layout.data_end

    def flip(position, bit=0):
        damaged = bytearray(data)
        damaged[position] ^= 1 << bit
        return bytes(damaged), (position, position + 1)

    def zero(position):
        damaged = bytearray(data)
        damaged[position : position + ZERO_BLOCK] = bytes(ZERO_BLOCK)
        return bytes(damaged), (position, position + ZERO_BLOCK)

    def cut(at):
        return data[:at], (at, n)

    rng = random.Random(14)
    copies = {f"cut at {at}": cut(at) for at in (4, 12, 20, 40, n // 4, n // 2, 3 * n // 4, n - 1, n - 8, n - 37,
                                                 layout.summary_start, data_end + 13)}
    copies |= {
        "flip in the header record": flip(20),
        "flip in the episode metadata's length": flip(metadata.offset + 3, 2),
        "flip in the hand model attachment": flip(attachment.offset + 60),
        "flip in the first chunk's records": flip(chunks[0].chunk_start_offset + 100, 7),
        "flip in a middle chunk's records": flip(middle.chunk_start_offset + middle.chunk_length // 2),
        "flip in the last chunk's records": flip(chunks[-1].chunk_start_offset + chunks[-1].chunk_length - 10, 3),
        "flip in a chunk's length": flip(middle.chunk_start_offset + 3),
        "flip in a chunk's start time": flip(middle.chunk_start_offset + 10),
        "flip in a chunk's CRC": flip(middle.chunk_start_offset + 34),
        "flip in a message index": flip(middle.chunk_start_offset + middle.chunk_length + 30),
        "flip in the summary": flip(layout.summary_start + 200),
        "flip in the footer": flip(n - 20),
        "flip in the Data End record": flip(data_end + 10),
    }
    for k in range(1, 9):
        copies[f"4 KB zeroed at {k}/9 of the data section"] = zero(data_start + (data_end - data_start) * k // 9)
    copies["4 KB zeroed over a chunk's header"] = zero(middle.chunk_start_offset)
    copies["4 KB zeroed over the metadata and attachment"] = zero(data_start)
    copies |= {
        "1 byte appended": (data + b"\0", None),
        "100 random bytes appended": (data + rng.randbytes(100), None),
        "4 KB of zeros appended": (data + bytes(ZERO_BLOCK), None),
        "an MCAP magic appended": (data + b"\x89MCAP0\r\n", None),
        "the start of the episode appended again": (data + data[:5000], None),
        "empty": (b"", (0, n)),
        "text, not MCAP": (b"operator notes, not an episode\n", (0, n)),
        "random bytes, not MCAP": (rng.randbytes(5000), (0, n)),
        "a PNG, not MCAP": (b"\x89PNG\r\n\x1a\n" + rng.randbytes(200), (0, n)),
    }
    return copies


def foreign_mcap(path: Path) -> Path:
    from mcap.writer import Writer

    with open(path, "wb") as f:
        writer = Writer(f)
        writer.start(profile="ros2", library="someone-else")
        writer.add_metadata("note", {"by": "someone else"})
        writer.finish()
    return path


@pytest.mark.slow
def test_every_damaged_copy_is_reported_and_repair_handles_every_shape(sim_episode, tmp_path):
    original = read_all(sim_episode)
    extents = chunk_extents(sim_episode)
    assert len(original) > 1000 and len(extents) > 5
    copies = damaged_copies(sim_episode)
    assert len(copies) == 43
    copies_on_disk = {name: (tmp_path / f"copy{k}.mcap", hit) for k, (name, (blob, hit)) in enumerate(copies.items())}
    for (path, _), (blob, _) in zip(copies_on_disk.values(), copies.values()):
        path.write_bytes(blob)
    copies_on_disk["a foreign MCAP file"] = (foreign_mcap(tmp_path / "foreign.mcap"), None)
    outcomes = {}
    for name, (path, hit) in copies_on_disk.items():
        # 1. every read returns the original or raises; every one of these shapes is reported by some read
        assert reads_exactly_or_reports(path, original), name
        skips_with_an_exact_count(path, original)
        # 2. the index records it as damaged, never ok
        row, flags = analyze_file(str(path))
        assert row["status"] != "ok" and flags[0][0] == row["status"], name
        if row["status"] in ("corrupt", "truncated"):  # the fix: repair, or re-record when nothing was recorded
            assert "adaptac-collect repair" in row["error"] or "re-record" in row["error"], name
        else:
            assert row["status"] == "foreign" and ("not an" in row["error"] or "empty" in row["error"]), name
        # 3. repair: a verified episode of original messages only, none lost from untouched chunks, or a clear refusal
        untouched = None
        if hit is not None and name != "a foreign MCAP file":
            untouched = [m for start, end, messages in extents if end <= hit[0] or start >= hit[1] for m in messages]
        elif name != "a foreign MCAP file":
            untouched = original
        outcomes[name] = check_repair(path, original, untouched, tmp_path / f"repaired{len(outcomes)}.mcap")
    assert outcomes["a foreign MCAP file"].startswith("refused") and "not an adaptac episode" in \
        outcomes["a foreign MCAP file"]
    for name in ("empty", "text, not MCAP", "cut at 4", "cut at 12", "cut at 20"):
        assert outcomes[name].startswith("refused"), (name, outcomes[name])
    # damage outside every chunk's records costs no message
    size = sim_episode.stat().st_size
    for name in ("flip in the header record", "flip in the episode metadata's length", "flip in a message index",
                 "flip in the summary", "flip in the footer", "flip in the Data End record",
                 "flip in a chunk's start time", "1 byte appended", f"cut at {size - 1}"):
        assert outcomes[name] == f"kept {len(original)} of {len(original)}", (name, outcomes[name])


def test_a_zeroed_4kb_block_mid_file_is_an_error_naming_what_is_lost(sim_episode, tmp_path):
    """The issue's case: 4 KB zeroed in the middle of the data section used to lose ~130 messages silently."""
    extents = chunk_extents(sim_episode)
    data = bytearray(sim_episode.read_bytes())
    start, end, lost_messages = extents[len(extents) // 2]
    data[start : start + ZERO_BLOCK] = bytes(ZERO_BLOCK)  # the chunk's header and the start of its records
    damaged = tmp_path / "zeroed.mcap"
    damaged.write_bytes(bytes(data))
    expected_lost = Counter(m[0] for m in lost_messages)
    with pytest.raises(CorruptEpisodeError) as excinfo:
        read_all(damaged)
    message = str(excinfo.value)
    assert str(damaged) in message and "adaptac-collect repair" in message
    assert f"it held {len(lost_messages)} messages" in message
    # the explicit lenient mode: the rest is read, and the loss is counted exactly, topic by topic
    with Episode(damaged, on_damage="skip") as episode:
        kept = [(s.topic, s.log_time_ns, s.publish_time_ns, s.message) for s in episode.messages(decode=False)]
        assert len(episode.damage.chunks) == 1
        assert episode.damage.lost == dict(expected_lost)
        assert episode.damage.total_lost == len(lost_messages)
    assert Counter(kept) == Counter(read_all(sim_episode)) - Counter(lost_messages)
    # `info` refuses it by default and, asked to, prints what is left and what is lost (exit status 1 both times)
    strict = subprocess.run([sys.executable, "-m", "adaptac_collect.cli", "info", str(damaged)], cwd=REPO,
                            capture_output=True, text=True, timeout=120)
    assert strict.returncode == 1 and "Traceback" not in strict.stderr and str(damaged) in strict.stderr
    assert f"{len(lost_messages)} of {len(read_all(sim_episode))} messages lost" in strict.stderr
    lenient = subprocess.run([sys.executable, "-m", "adaptac_collect.cli", "info", "--skip-damaged", str(damaged)],
                             cwd=REPO, capture_output=True, text=True, timeout=120)
    assert lenient.returncode == 1 and f"{len(lost_messages)} of {len(read_all(sim_episode))} messages lost" in \
        lenient.stdout
    assert all(f"{topic} {n}" in lenient.stdout for topic, n in expected_lost.items())


def test_repair_of_a_file_cut_inside_its_header_is_a_clear_error(sim_episode, tmp_path):
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(sim_episode.read_bytes()[:20])
    result = subprocess.run([sys.executable, "-m", "adaptac_collect.cli", "repair", str(cut)], cwd=REPO,
                            capture_output=True, text=True, timeout=120)
    assert result.returncode == 1 and "Traceback" not in result.stderr
    assert str(cut) in result.stderr and "cut inside its MCAP header" in result.stderr
    assert not (tmp_path / "cut.repaired.mcap").exists()


# ---- the property: random damage on small real episodes ------------------------------------------------------------
def write_small_episode(path: Path) -> Path:
    """A 1 s episode of 3 topics at 100 / 30 Hz in ~20 chunks, with metadata, an end record and an attachment."""
    info = schema.EpisodeInfo(str(uuid.uuid4()), "damage", "tester", "sim", "right", T0, "test")
    writer = EpisodeWriter(path, info, calibration={"camera/main": {"fx": 50.0}}, robot={"hand": "leap"},
                           hand_model_urdf="<robot name='leap'/>",
                           config=WriterConfig(chunk_size_bytes=4096, flush_interval_s=1e9))
    rng = np.random.default_rng(0)
    events = sorted([(k * 10_000_000, schema.TOPIC_HAND_STATE) for k in range(100)]
                    + [(k * 10_000_000 + 3_000_000, schema.TOPIC_TACTILE) for k in range(100)]
                    + [(k * 33_333_333, schema.TOPIC_ACTION) for k in range(30)])
    for t, topic in events:
        if topic == schema.TOPIC_TACTILE:
            message = codec.tactile_message(TactileFrame(rng.normal(size=(8, 15, 3)).astype(np.float32),
                                                         np.ones(8, bool), T0 + t, T0 + t))
        elif topic == schema.TOPIC_ACTION:
            message = codec.action_message(rng.normal(size=schema.ACTION_DIM), T0 + t, "scripted")
        else:
            message = codec.joint_message(JOINTS, T0 + t, rng.normal(size=16))
        writer.write(topic, message, T0 + t)
    return writer.close(end_record={"stopped_by": "duration"})


@pytest.fixture(scope="module")
def small_episode(tmp_path_factory) -> tuple[Path, bytes, list[tuple], list]:
    path = write_small_episode(tmp_path_factory.mktemp("small") / "small.mcap")
    extents = chunk_extents(path)
    assert len(extents) >= 10
    return path, path.read_bytes(), read_all(path), extents


damage = st.one_of(
    st.tuples(st.just("truncate"), st.floats(0, 1), st.just(0)),
    st.tuples(st.just("flip"), st.floats(0, 1), st.integers(0, 7)),
    st.tuples(st.just("zero"), st.floats(0, 1), st.sampled_from([1, 16, 512, ZERO_BLOCK])),
    st.tuples(st.just("append"), st.floats(0, 1), st.integers(1, 300)),
)


def apply(data: bytes, kind: str, where: float, amount: int, seed: int) -> tuple[bytes, tuple[int, int]]:
    n = len(data)
    position = max(0, min(n - 1, int(where * n)))
    if kind in ("flip", "zero") and not n:
        return data, (0, 0)
    if kind == "truncate":
        return data[:position], (position, n)
    if kind == "flip":
        damaged = bytearray(data)
        damaged[position] ^= 1 << amount
        return bytes(damaged), (position, position + 1)
    if kind == "zero":
        damaged = bytearray(data)
        damaged[position : position + amount] = bytes(len(damaged[position : position + amount]))
        return bytes(damaged), (position, position + amount)
    return data + random.Random(seed).randbytes(amount), (n, n)


@settings(max_examples=80, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(damages=st.lists(damage, min_size=1, max_size=3), seed=st.integers(0, 2**16))
def test_random_damage_reads_exactly_or_reports(small_episode, tmp_path_factory, damages, seed):
    path, data, original, extents = small_episode
    hits = []
    for kind, where, amount in damages:
        data, hit = apply(data, kind, where, amount, seed)
        hits.append(hit)
    folder = tmp_path_factory.mktemp("damaged")
    damaged = folder / "damaged.mcap"
    damaged.write_bytes(data)
    changed = data != path.read_bytes()
    reported = reads_exactly_or_reports(damaged, original)
    skips_with_an_exact_count(damaged, original)
    touched_records = any(not (end <= lo or start >= hi) for start, end, _ in extents for lo, hi in hits)
    if changed and touched_records:
        assert reported, "damage inside a chunk passed every read and verify()"
    untouched = [m for start, end, messages in extents
                 if all(end <= lo or start >= hi for lo, hi in hits) for m in messages]
    check_repair(damaged, original, untouched if _only_chunks_or_tail_hit(hits, extents, data) else None,
                 folder / "repaired.mcap")


def _only_chunks_or_tail_hit(hits, extents, data) -> bool:
    """Whether every damaged range lies inside chunk records or after the data section, where repair must keep
    every other chunk (damage to the metadata record may make the file unrecoverable as an episode)."""
    first_chunk = extents[0][0]
    return all(lo >= first_chunk for lo, _ in hits)


# ---- every chunk accounted for, even behind a consistent summary ----------------------------------------------------
def rewrite_summary(path: Path, out: Path, drop_chunk: int) -> None:
    """A copy of `path` whose summary no longer lists one chunk, with statistics adjusted to match and a correct
    summary CRC: only the data section, which still holds the chunk, can tell."""
    import zlib

    from mcap.records import Footer, Statistics
    from mcap.data_stream import RecordBuilder

    data = path.read_bytes()
    with Episode(path) as episode:
        layout, summary = episode._layout, episode._summary
    chunks = sorted(summary.chunk_indexes, key=lambda c: c.chunk_start_offset)
    dropped = chunks[drop_chunk]
    lost = Counter(m[0] for start, _, messages in chunk_extents(path) if start == dropped.chunk_start_offset
                   for m in messages)
    by_topic = {ch.topic: cid for cid, ch in summary.channels.items()}
    stats = summary.statistics
    counts = dict(stats.channel_message_counts)
    for topic, n in lost.items():
        counts[by_topic[topic]] -= n
    kept = [c for c in chunks if c is not dropped]
    builder = RecordBuilder()
    for record in [*summary.schemas.values(), *summary.channels.values()]:
        record.write(builder)
    Statistics(message_count=sum(counts.values()), schema_count=stats.schema_count,
               channel_count=stats.channel_count, attachment_count=stats.attachment_count,
               metadata_count=stats.metadata_count, chunk_count=len(kept),
               message_start_time=min(c.message_start_time for c in kept),
               message_end_time=max(c.message_end_time for c in kept),
               channel_message_counts=counts).write(builder)
    for record in [*kept, *summary.attachment_indexes, *summary.metadata_indexes]:
        record.write(builder)
    section = builder.end()
    start = layout.summary_start

    def footer(crc: int) -> bytes:
        builder = RecordBuilder()
        Footer(summary_start=start, summary_offset_start=0, summary_crc=crc).write(builder)
        return builder.end()

    crc = zlib.crc32(footer(0)[:-4], zlib.crc32(section))  # the CRC covers the footer up to its own field
    out.write_bytes(data[:start] + section + footer(crc) + b"\x89MCAP0\r\n")


def test_a_chunk_the_index_does_not_list_is_reported(small_episode, tmp_path):
    path, _, original, extents = small_episode
    hidden = tmp_path / "hidden.mcap"
    rewrite_summary(path, hidden, drop_chunk=len(extents) // 2)
    with pytest.raises(CorruptEpisodeError, match="unaccounted bytes in the data section") as excinfo:
        Episode(hidden)
    assert str(hidden) in str(excinfo.value) and "adaptac-collect repair" in str(excinfo.value)
    # skip mode opens it, says so, and the reads return what the index lists
    with Episode(hidden, on_damage="skip") as episode:
        assert episode.damage.damaged and "unaccounted" in episode.damage.describe()
    # repair walks the data section itself: every message comes back
    report = repair(hidden, tmp_path / "back.mcap")
    assert report.messages == len(original) and Counter(read_all(tmp_path / "back.mcap")) == Counter(original)


def test_the_damage_mode_is_checked(small_episode):
    with pytest.raises(ValueError, match="on_damage"):
        Episode(small_episode[0], on_damage="ignore")


@pytest.mark.parametrize("value", [b"demo", b"1.1"], ids=["task", "schema version"])
def test_a_flipped_bit_in_a_metadata_value_is_reported(sim_episode, tmp_path, value):
    """The episode metadata (task, schema version, ...) sits outside every chunk: only the data section CRC the
    writer computes protects it, so a flip inside its strings must make verify() and index say damaged, and a
    damaged version string must not read as another adaptac's episode."""
    with Episode(sim_episode) as episode:
        metadata = {m.name: m for m in episode._summary.metadata_indexes}[schema.METADATA_EPISODE]
    data = bytearray(sim_episode.read_bytes())
    record = bytes(data[metadata.offset : metadata.offset + metadata.length])
    assert record.count(value) == 1
    data[metadata.offset + record.index(value)] ^= 0x02  # inside the value string, not its length prefix
    damaged = tmp_path / "metadata_flip.mcap"
    damaged.write_bytes(bytes(data))
    with pytest.raises(CorruptEpisodeError, match="CRC"):
        with Episode(damaged) as episode:
            episode.verify()
    row, _ = analyze_file(str(damaged))
    assert row["status"] == "corrupt" and "adaptac-collect repair" in row["error"]
