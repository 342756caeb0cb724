"""The episode contract on real MCAP files: every message type round-trips, alignment, and bad files."""

from __future__ import annotations

import uuid

import numpy as np
import pytest
from hypothesis import example, given, settings
from hypothesis import strategies as st

from adaptac_collect.contract import codec
from adaptac_collect.contract import schema
from adaptac_collect.devices.base import ArmState, CameraIntrinsics, HandState, OperatorHandFrame, TactileFrame
from adaptac_collect.contract.reader import (
    CorruptEpisodeError,
    Episode,
    EpisodeError,
    ForeignFileError,
    TruncatedEpisodeError,
)
from adaptac_collect.contract.writer import EpisodeExistsError, EpisodeWriter, WriterConfig
from adaptac_collect.contract.repair import repair

T0 = 1_800_000_000_000_000_000  # an epoch-ns start time far beyond float64's exact range
JOINTS = [str(i) for i in range(16)]


def make_info(task="contract") -> schema.EpisodeInfo:
    return schema.EpisodeInfo(str(uuid.uuid4()), task, "tester", "sim", "right", T0, "test")


def test_every_message_type_round_trips(tmp_path):
    rng = np.random.default_rng(0)
    color = rng.integers(0, 255, (48, 64, 3), dtype=np.uint8)
    color[:] = cv2_smooth(color)
    depth = rng.integers(0, 4000, (48, 64)).astype(np.uint16)
    intrinsics = CameraIntrinsics(64, 48, 50.0, 51.0, 32.0, 24.0)
    forces = rng.normal(size=(8, 15, 3)).astype(np.float32)
    valid = np.array([True] * 7 + [False])
    hand = HandState(rng.normal(size=16), rng.normal(size=16), rng.normal(size=16), T0 + 1, T0)
    arm = ArmState(np.array([0.4, 0.1, 0.3, 1, 0, 0, 0.0]), rng.normal(size=7), rng.normal(size=6), T0 + 2, T0 + 1)
    pose = np.eye(4)
    pose[:3, 3] = [0.1, 0.2, 0.5]
    operator = OperatorHandFrame(rng.normal(size=(21, 3)).astype(np.float32),
                                 rng.normal(size=(21, 2)).astype(np.float32), "right", 0.9, pose, True, T0 + 3, T0 + 3)
    action = codec.action_vector(arm.tcp_pose, hand.position)
    tf = [(schema.FRAME_BASE, "camera_main", pose)]

    path = tmp_path / "episode.mcap"
    writer = EpisodeWriter(path, make_info(), calibration={"camera/main": {"fx": 50.0}}, robot={"hand": "leap"},
                           hand_model_urdf="<robot name='leap'/>")
    writer.write("/camera/main/color", codec.encode_color(color, T0, "camera_main", 100), T0)
    writer.write("/camera/main/depth", codec.encode_depth(depth, T0, "camera_main"), T0)
    writer.write("/camera/main/calibration", codec.calibration_message(intrinsics, T0, "camera_main"), T0)
    writer.write(schema.TOPIC_TF, codec.transforms_message(tf, T0), T0)
    writer.write(schema.TOPIC_TACTILE, codec.tactile_message(TactileFrame(forces, valid, T0, T0)), T0)
    writer.write(schema.TOPIC_HAND_STATE, codec.hand_state_message(hand, JOINTS), hand.host_time_ns, hand.device_time_ns)
    writer.write(schema.TOPIC_HAND_COMMAND, codec.joint_message(JOINTS, T0, hand.velocity), T0)
    writer.write(schema.TOPIC_ARM_STATE, codec.arm_state_message(arm), arm.host_time_ns, arm.device_time_ns)
    writer.write(schema.TOPIC_ARM_COMMAND, codec.arm_command_message(arm.tcp_pose, T0), T0)
    writer.write(schema.TOPIC_OPERATOR_HAND, codec.operator_hand_message(operator, "operator"), T0 + 3)
    writer.write(schema.TOPIC_ACTION, codec.action_message(action, T0, "scripted"), T0)
    stats = schema.RecorderStatsMsg(elapsed_s=1.0)
    stats.streams.add(topic="/tactile", received=5, written=4, dropped=1)
    writer.write(schema.TOPIC_RECORDER_STATS, stats, T0)
    attention = schema.PolicyAttentionMsg(labels=["visual", "tactile"], weights=[0.25, 0.75])
    writer.write(schema.TOPIC_POLICY_ATTENTION, attention, T0)
    writer.write(schema.TOPIC_RETARGET_DIAGNOSTICS, schema.RetargetDiagnosticsMsg(cost=0.5, iterations=7), T0)
    assert writer.close() == path

    with Episode(path) as episode:
        assert episode.info.task == "contract" and episode.info.schema_version == schema.SCHEMA_VERSION
        assert episode.calibration == {"camera/main": {"fx": 50.0}}
        assert episode.metadata[schema.METADATA_ROBOT] == {"hand": "leap"}
        assert episode.hand_model_urdf == "<robot name='leap'/>"
        got = {s.topic: s for s in episode.messages()}
        assert len(got) == 14
        assert np.abs(codec.decode_color(got["/camera/main/color"].message).astype(int) - color).max() <= 12
        np.testing.assert_array_equal(codec.decode_depth(got["/camera/main/depth"].message), depth)
        back = codec.intrinsics_from_calibration(got["/camera/main/calibration"].message, 0.001)
        assert back == intrinsics
        np.testing.assert_allclose(codec.transforms_from_message(got["/tf"].message)[("base", "camera_main")], pose,
                                   atol=1e-12)
        f, v = codec.tactile_from_message(got["/tactile"].message)
        np.testing.assert_array_equal(f, forces)
        np.testing.assert_array_equal(v, valid)
        np.testing.assert_allclose(codec.joints_from_message(got["/hand/state"].message, JOINTS), hand.position)
        assert got["/hand/state"].publish_time_ns == T0 and got["/hand/state"].log_time_ns == T0 + 1
        np.testing.assert_allclose(got["/arm/state"].message.external_wrench, arm.external_wrench)
        np.testing.assert_allclose(got["/arm/command"].message.tcp_target, arm.tcp_pose)
        op = got["/operator/hand"].message
        np.testing.assert_allclose(np.reshape(op.keypoints_3d, (21, 3)), operator.keypoints_3d)
        assert op.handedness == "right" and op.tracked
        np.testing.assert_allclose(got["/action"].message.values, action)
        assert got["/recorder/stats"].message.streams[0].dropped == 1
        assert list(got["/policy/attention"].message.weights) == [0.25, 0.75]
        assert got["/retarget/diagnostics"].message.iterations == 7
        topics = episode.topics()
        assert topics["/tactile"].schema_name == "adaptac.v1.TactileArray"
        assert topics["/camera/main/color"].schema_name == "foxglove.CompressedImage"


def cv2_smooth(image):
    import cv2

    return cv2.GaussianBlur(image, (7, 7), 3)


def test_joint_messages_map_by_name():
    names = ["1", "0", "2", "3", "12", "13", "14", "15", "5", "4", "6", "7", "9", "8", "10", "11"]  # pinocchio order
    message = codec.joint_message(names, T0, [float(n) for n in names])
    np.testing.assert_array_equal(codec.joints_from_message(message, JOINTS), np.arange(16.0))


def test_action_layout_is_position_rot6d_joints():
    tcp = np.array([0.1, 0.2, 0.3, np.cos(0.25), 0, 0, np.sin(0.25)])  # 0.5 rad about z
    action = codec.action_vector(tcp, np.arange(16))
    np.testing.assert_allclose(action[:3], tcp[:3])
    np.testing.assert_allclose(action[3:9], [np.cos(0.5), np.sin(0.5), 0, -np.sin(0.5), np.cos(0.5), 0], atol=1e-12)
    np.testing.assert_allclose(action[9:], np.arange(16))
    with pytest.raises(ValueError, match="25"):
        codec.action_message(np.zeros(24), T0, "x")


def _write_streams(path, streams: dict[str, list[int]]):
    """One joint message per listed log time, its position = the log time offset in ms (to identify it)."""
    writer = EpisodeWriter(path, make_info())
    events = sorted((t, topic) for topic, times in streams.items() for t in times)
    for t, topic in events:
        if topic == schema.TOPIC_TACTILE:
            message = codec.tactile_message(TactileFrame(np.full((8, 15, 3), t / 1e6, np.float32), np.ones(8, bool),
                                                         T0 + t, T0 + t))
        else:
            message = codec.joint_message(JOINTS, T0 + t, np.full(16, t / 1e6))
        writer.write(topic, message, T0 + t)
    return writer.close()


def test_alignment_at_5hz_with_known_skews(tmp_path):
    ms = 1_000_000
    hand = [k * 10 * ms + 3 * ms for k in range(200)]  # 100 Hz, 3 ms late relative to the grid
    tactile = [k * 33 * ms for k in range(61)]  # ~30 Hz
    path = _write_streams(tmp_path / "a.mcap", {schema.TOPIC_HAND_STATE: hand, schema.TOPIC_TACTILE: tactile})
    with Episode(path) as episode:
        samples = episode.aligned(5.0, [schema.TOPIC_HAND_STATE, schema.TOPIC_TACTILE], mode="previous")
        assert [s.time_ns - T0 for s in samples[:4]] == [0, 200 * ms, 400 * ms, 600 * ms]
        # At t=0 only the tactile message exists (hand starts at 3 ms): the hand is absent, not invented.
        assert schema.TOPIC_HAND_STATE not in samples[0].messages
        for sample in samples[1:]:
            t = sample.time_ns - T0
            expected_hand = max(h for h in hand if h <= t)
            expected_tactile = max(x for x in tactile if x <= t)
            assert sample.skew_ns[schema.TOPIC_HAND_STATE] == t - expected_hand == 7 * ms
            assert sample.skew_ns[schema.TOPIC_TACTILE] == t - expected_tactile
            position = sample.messages[schema.TOPIC_HAND_STATE].message.position[0]
            assert position == pytest.approx(expected_hand / 1e6)
        nearest = episode.aligned(5.0, [schema.TOPIC_HAND_STATE], mode="nearest")
        assert all(s.skew_ns[schema.TOPIC_HAND_STATE] == -3 * ms for s in nearest[:-1])


@settings(max_examples=25, deadline=None)
@example(times=[0, 400], rate=5.0, mode="nearest")  # a tie at 200 ms: the older message, skew +200 ms
@example(times=[150, 1000], rate=5.0, mode="nearest")  # at 0 the nearest is newer: negative skew
@given(times=st.lists(st.integers(0, 3_000), min_size=1, max_size=40, unique=True),
       rate=st.sampled_from([2.0, 5.0, 7.0, 30.0]), mode=st.sampled_from(["previous", "nearest"]))
def test_alignment_matches_brute_force(tmp_path_factory, times, rate, mode):
    ms = 1_000_000
    path = _write_streams(tmp_path_factory.mktemp("align") / "a.mcap", {schema.TOPIC_HAND_STATE: [t * ms for t in times]})
    stamps = np.array(sorted(times)) * ms
    with Episode(path) as episode:
        for sample in episode.aligned(rate, [schema.TOPIC_HAND_STATE], mode=mode):
            t = sample.time_ns - T0
            if mode == "previous":
                expected = stamps[stamps <= t].max()
            else:
                expected = stamps[np.argmin(np.abs(stamps - t))]
            # Signed: positive = the message is older than the sample time, negative = newer (nearest only).
            assert sample.skew_ns[schema.TOPIC_HAND_STATE] == t - expected
            assert sample.messages[schema.TOPIC_HAND_STATE].log_time_ns - T0 == expected


def test_trim_restricts_every_read(tmp_path):
    ms = 1_000_000
    path = _write_streams(tmp_path / "t.mcap", {schema.TOPIC_HAND_STATE: [k * 100 * ms for k in range(31)]})
    with Episode(path, trim_s=(1.0, 2.0)) as episode:
        times = [s.log_time_ns - T0 for s in episode.messages()]
        assert times[0] == 1000 * ms and times[-1] == 2000 * ms and len(times) == 11
        assert episode.aligned(5.0, [schema.TOPIC_HAND_STATE])[0].time_ns == T0 + 1000 * ms
    with pytest.raises(EpisodeError, match="trim"):
        Episode(path, trim_s=(2.5, 1.0))


def _long_episode(path, seconds=4.0):
    config = WriterConfig(flush_interval_s=0.0)  # one chunk per message batch: many chunks
    writer = EpisodeWriter(path, make_info(), config=config)
    for k in range(int(seconds * 100)):
        t = T0 + k * 10_000_000
        writer.write(schema.TOPIC_HAND_STATE, codec.joint_message(JOINTS, t, np.full(16, k)), t)
    return writer.close()


def _chunk_messages(path, chunk_index) -> list[int]:
    """The log times of the messages in one chunk of an intact file, read from its chunk index."""
    from mcap.records import Chunk, Message
    from mcap.stream_reader import StreamReader, breakup_chunk

    with open(path, "rb") as f:
        f.seek(chunk_index.chunk_start_offset)
        record = next(iter(StreamReader(f, skip_magic=True, emit_chunks=True).records))
    assert isinstance(record, Chunk)
    return [m.log_time for m in breakup_chunk(record) if isinstance(m, Message)]


def _chunk_indexes(path):
    from mcap.reader import make_reader

    with open(path, "rb") as f:
        return make_reader(f).get_summary().chunk_indexes


def test_truncated_file_error_names_file_and_fix(tmp_path):
    path = _long_episode(tmp_path / "full.mcap")
    data = path.read_bytes()
    truncated = tmp_path / "cut.mcap"
    cut = len(data) * 2 // 3
    truncated.write_bytes(data[:cut])
    # What a repair must recover, from the intact file's chunk index: every message of every chunk that lies
    # wholly before the cut, and nothing else.
    complete = [c for c in _chunk_indexes(path) if c.chunk_start_offset + c.chunk_length <= cut]
    expected_times = sorted(t for c in complete for t in _chunk_messages(path, c))
    assert 0 < len(expected_times) < 400
    with pytest.raises(TruncatedEpisodeError) as excinfo:
        Episode(truncated)
    assert str(truncated) in str(excinfo.value) and "repair" in str(excinfo.value)
    report = repair(truncated)
    assert report.output == tmp_path / "cut.repaired.mcap"
    with Episode(report.output) as repaired:
        count = repaired.verify()
        assert count == report.messages == len(expected_times)
        assert [m.log_time_ns for m in repaired.messages()] == expected_times
        assert repaired.info.task == "contract"
    assert truncated.exists()  # the original is never touched


def test_corrupted_chunk_error_and_repair_skips_it(tmp_path):
    path = _long_episode(tmp_path / "full.mcap")
    chunk = _chunk_indexes(path)[150]
    lost = _chunk_messages(path, chunk)  # exactly what the damaged chunk held
    assert len(lost) >= 1
    data = bytearray(path.read_bytes())
    end = chunk.chunk_start_offset + chunk.chunk_length
    data[end - 40 : end - 8] = bytes(32)  # zero a stretch of one chunk's compressed records
    corrupt = tmp_path / "corrupt.mcap"
    corrupt.write_bytes(bytes(data))
    with pytest.raises(EpisodeError) as excinfo:
        with Episode(corrupt) as episode:
            episode.verify()
    assert str(corrupt) in str(excinfo.value)
    assert type(excinfo.value) is CorruptEpisodeError  # the footer is intact: corrupt, not truncated
    assert "repair" in str(excinfo.value)
    report = repair(corrupt)
    assert report.chunks_dropped == 1 and report.chunks_kept == 399
    with Episode(report.output) as repaired:
        assert repaired.verify() == report.messages == 400 - len(lost)
        kept = [m.log_time_ns for m in repaired.messages()]
    assert kept == [T0 + k * 10_000_000 for k in range(400) if T0 + k * 10_000_000 not in lost]


def test_foreign_files_are_named(tmp_path):
    from mcap.writer import Writer

    foreign = tmp_path / "other.mcap"
    with open(foreign, "wb") as f:
        writer = Writer(f)
        writer.start(profile="ros2", library="someone-else")
        writer.finish()
    with pytest.raises(ForeignFileError, match="not an adaptac episode.*someone-else"):
        Episode(foreign)
    text = tmp_path / "notes.mcap"
    text.write_text("hello")
    with pytest.raises(ForeignFileError, match="not an MCAP file"):
        Episode(text)
    empty = tmp_path / "empty.mcap"
    empty.write_bytes(b"")
    with pytest.raises(ForeignFileError, match="empty"):
        Episode(empty)
    with pytest.raises(EpisodeError, match="no such file"):
        Episode(tmp_path / "missing.mcap")


def test_unknown_schema_major_is_refused(tmp_path):
    info = schema.EpisodeInfo(str(uuid.uuid4()), "x", "y", "sim", "right", T0, "test", schema_version="99.0")
    path = EpisodeWriter(tmp_path / "future.mcap", info).close()
    with pytest.raises(EpisodeError, match="99.0"):
        Episode(path)


def test_writer_never_overwrites(tmp_path):
    path = _long_episode(tmp_path / "keep.mcap", seconds=0.1)
    before = path.read_bytes()
    with pytest.raises(EpisodeExistsError):
        EpisodeWriter(path, make_info())
    assert path.read_bytes() == before
    busy = tmp_path / "busy.mcap"
    first = EpisodeWriter(busy, make_info())
    with pytest.raises(EpisodeExistsError, match="repair"):
        EpisodeWriter(busy, make_info())
    first.close()


def test_wrong_message_type_for_topic_is_refused(tmp_path):
    writer = EpisodeWriter(tmp_path / "w.mcap", make_info())
    with pytest.raises(TypeError, match="/tactile"):
        writer.write(schema.TOPIC_TACTILE, codec.joint_message(JOINTS, T0, np.zeros(16)), T0)
    with pytest.raises(KeyError, match="not part of the adaptac episode contract"):
        writer.write("/unknown", codec.joint_message(JOINTS, T0, np.zeros(16)), T0)
    writer.close()
