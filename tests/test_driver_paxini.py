"""PaXini drivers against fake boards on pseudo-terminals, and the GEN1 parser against random garbage."""

from __future__ import annotations

import time

import numpy as np
import pytest
from fakes.paxini_board import (
    CYCLE_ORDER,
    ID_TAXEL_CYCLE,
    ID_TAXEL_PAD,
    FakePaxiniGen1Board,
    FakePaxiniGen3Board,
    Gen1StreamPlan,
    encode_reading,
    plan_gen1_stream,
)
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from adaptac_collect.devices.base import DeviceDisconnected, DeviceError, DeviceTimeout
from adaptac_collect.devices.paxini import (
    FRAME_LENGTH,
    GROUP_EE,
    GROUP_FF,
    TAG_PULP,
    TAG_TIP,
    Gen1StreamParser,
    PaxiniGen1Tactile,
    decode_gen1_payload,
    encode_gen1_frame,
    load_zero_offset,
    measure_zero_offset,
    save_zero_offset,
)
from adaptac_collect.cli.devices import tactile_zero
from adaptac_collect.devices.real_config import PaxiniGen1Config, PaxiniGen1PortConfig, PaxiniGen3Config
from retarget.tactile_layout import PAD_NAMES

pytest.importorskip("serial", reason="pyserial is needed for the PaXini drivers (pip install 'adaptac[paxini]')")


# ---- frame layout --------------------------------------------------------------------------------------------------
# Which raw slot of a frame carries each tactile_layout taxel (layout k = row k // 3 along the finger, column k % 3),
# worked out by hand from the reference: raw taxels go column by column (vendor v = column * 5 + row), and the pulp
# pad's vendor taxel v arrives in raw slot [4, 13, 1, 2, 3, 12, 14, 7, 8, 0, 11, 6, 5, 9, 10][v].
#   layout:        0  1   2   3  4   5  6  7   8  9  10  11 12 13  14
#   vendor:        0  5  10   1  6  11  2  7  12  3   8  13  4  9  14
#   pulp raw slot: 4 12  11  13 14   6  1  7   5  2   8   9  3  0  10
TIP_RAW_SLOT_OF_LAYOUT = (0, 5, 10, 1, 6, 11, 2, 7, 12, 3, 8, 13, 4, 9, 14)
PULP_RAW_SLOT_OF_LAYOUT = (4, 12, 11, 13, 14, 6, 1, 7, 5, 2, 8, 9, 3, 0, 10)


def _distinct_payload():
    """Raw slot j: fx = j - 8 (negative for j < 8), fy = 100 + j (0x64...), fz = 0xC0 + j (0xCC at j = 12)."""
    payload = bytearray()
    for j in range(15):
        payload += bytes([(j - 8) & 0xFF, 100 + j, 0xC0 + j])
    return bytes(payload)


RAW_SLOT_TABLES = [("tip", TIP_RAW_SLOT_OF_LAYOUT), ("pulp", PULP_RAW_SLOT_OF_LAYOUT)]


@pytest.mark.parametrize("segment, raw_slot_of_layout", RAW_SLOT_TABLES)
def test_every_taxel_lands_where_the_reference_puts_it(segment, raw_slot_of_layout):
    forces = decode_gen1_payload(_distinct_payload(), segment)
    for layout, slot in enumerate(raw_slot_of_layout):
        expected = [(slot - 8) * 0.1, (100 + slot) * 0.1, (0xC0 + slot) * 0.1]
        np.testing.assert_allclose(forces[layout], expected, atol=1e-5, err_msg=f"{segment} layout taxel {layout}")


@pytest.mark.parametrize("segment, raw_slot_of_layout", RAW_SLOT_TABLES)
def test_fake_encoder_follows_the_same_table(segment, raw_slot_of_layout):
    """The fake board is checked against the hand-made table too, so fake and driver cannot agree on a wrong order."""
    counts = np.zeros((15, 3), dtype=np.int64)
    counts[:, 0] = np.arange(15) - 7
    counts[:, 1] = -np.arange(15)
    counts[:, 2] = 200 + np.arange(15)
    frame = encode_reading(segment, GROUP_FF, counts)
    assert frame[:3] == bytes([TAG_TIP if segment == "tip" else TAG_PULP, GROUP_FF, 0x01])
    for layout, slot in enumerate(raw_slot_of_layout):
        fx, fy, fz = frame[3 + 3 * slot : 6 + 3 * slot]
        assert (fx, fy, fz) == ((layout - 7) & 0xFF, (-layout) & 0xFF, 200 + layout), (segment, layout)


def test_signedness_and_scale():
    big = decode_gen1_payload(bytes([0x80, 0x7F, 0xFF] * 15), "tip")
    assert big[0].tolist() == pytest.approx([-12.8, 12.7, 25.5])  # int8, int8, uint8
    with pytest.raises(ValueError, match="45 bytes"):
        decode_gen1_payload(bytes(44), "tip")


def test_driver_and_fake_encoders_agree_byte_for_byte():
    """Two encoders written apart from the same facts; the driver's one replays readings."""
    rng = np.random.default_rng(3)
    counts = np.stack([rng.integers(-128, 128, 15), rng.integers(-128, 128, 15), rng.integers(0, 256, 15)], axis=1)
    for segment in ("tip", "pulp"):
        frame = encode_gen1_frame(segment, GROUP_FF, counts * 0.1)
        assert frame == encode_reading(segment, GROUP_FF, counts)
        parser = Gen1StreamParser()
        (parsed,) = parser.feed(frame, 7) + parser.flush()
        assert parsed.segment == segment and parsed.group == GROUP_FF and parsed.host_time_ns == 7
        np.testing.assert_array_equal(parsed.forces(), (counts * 0.1).astype(np.float32))


def test_parser_rejects_bad_status_and_truncation():
    counts = np.zeros((15, 3), dtype=np.int64)
    good = encode_reading("tip", GROUP_EE, counts)
    bad_status = encode_reading("pulp", GROUP_EE, counts, status=0x00)
    truncated = good[:30]
    parser = Gen1StreamParser()
    frames = parser.feed(good + bad_status + truncated + good + b"\x11\x22" + good, 1) + parser.finish()
    # good, [bad status], [truncated], good (then garbage follows it: unconfirmed), good (confirmed by the end)
    assert [f.raw for f in frames] == [good, good]
    assert parser.stats.frames == 2
    assert parser.stats.malformed == 3  # bad status, truncated, the good frame that ran into garbage


# ---- the parser against the fake board's planned streams (false tags everywhere) ----------------------------------
@pytest.mark.parametrize("false_tags_with_good_status", [False, True])
def test_parser_delivers_exactly_what_the_fake_board_ledger_says(false_tags_with_good_status):
    """Many streams full of false tag pairs, cut into random reads, with a pause after every board cycle."""
    false_tags = 0
    for seed in range(60):
        plan = Gen1StreamPlan(cycles=25, seed=seed, truncate_probability=0.15, bad_status_probability=0.05,
                              false_tags_with_good_status=false_tags_with_good_status,
                              truncate_final_frame=seed % 2 == 0)
        chunks, ledger = plan_gen1_stream(plan)
        rng = np.random.default_rng(1000 + seed)
        parser = Gen1StreamParser()
        got = []
        for chunk in chunks:
            offset = 0
            while offset < len(chunk):
                size = int(rng.integers(1, 90))
                got += parser.feed(chunk[offset : offset + size], 0)
                offset += size
            got += parser.flush()  # the board pauses between cycles
        got += parser.finish()
        expected = [(f.segment, f.group, f.forces.astype(np.float32).tobytes()) for f in ledger.frames if f.intact]
        assert [(f.segment, f.group, f.forces().tobytes()) for f in got] == expected, seed
        assert parser.stats.malformed == ledger.expected_malformed, seed
        assert parser.stats.garbage_bytes == ledger.expected_garbage_bytes, seed
        assert ledger.truncated_midstream > 0 and ledger.bad_status > 0
        false_tags += ledger.false_tags_outside_frames
    assert false_tags > 100  # resync past false tags was exercised, not just possible


# ---- hypothesis: random interleavings ----------------------------------------------------------------------------
TAG_BYTES = {TAG_TIP, TAG_PULP}
tag_free_byte = st.integers(0, 255).filter(lambda b: b not in TAG_BYTES)


@st.composite
def clean_stream(draw):
    """Frames (tag-free payloads) separated by optional tag-free garbage, fed in random chunks."""
    items = draw(
        st.lists(
            st.tuples(
                st.sampled_from(["tip", "pulp"]),
                st.sampled_from([GROUP_EE, GROUP_FF]),
                st.lists(tag_free_byte, min_size=45, max_size=45),
                st.lists(tag_free_byte, max_size=12),
            ),
            min_size=1,
            max_size=8,
        )
    )
    lead = draw(st.lists(tag_free_byte, max_size=60))
    return bytes(lead), items


def _frame_from(segment, group, payload):
    tag = TAG_TIP if segment == "tip" else TAG_PULP
    return bytes([tag, group, 0x01]) + bytes(payload) + b"\x00\x00"


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(clean_stream(), st.lists(st.integers(1, 80), min_size=1, max_size=30))
def test_parser_recovers_every_confirmed_frame(stream, cuts):
    lead, items = stream
    data = bytearray(lead)
    expected, rejected = [], 0
    for segment, group, payload, garbage in items:
        frame = _frame_from(segment, group, payload)
        data += frame + bytes(garbage)
        if garbage:
            rejected += 1  # a frame that runs into garbage cannot be confirmed
        else:
            expected.append(frame)
    parser = Gen1StreamParser()
    got, position = [], 0
    for cut in cuts * 20:
        if position >= len(data):
            break
        got += parser.feed(bytes(data[position : position + cut]), position)
        position += cut
    got += parser.feed(bytes(data[position:]), position) + parser.finish()
    assert [f.raw for f in got] == expected
    assert parser.stats.malformed == rejected
    assert parser.stats.frames == len(expected)


def _reference_parse(data: bytes, pauses: set[int]):
    """The module's framing rules applied to the whole stream at once, written apart from the streaming parser.

    A tag pair at i starts a candidate; it is decided by the first of: the board pausing with the candidate's 50
    bytes in (a pause right after them, or after one more byte that could start a tag: accepted; after one byte that
    cannot: rejected), two more bytes arriving (accepted only if they are a tag pair), or the end of the stream.
    An accepted candidate is a frame if its status is 0x01 (else malformed) and the scan jumps 50 bytes; a rejected
    one is malformed if its status is 0x01 (else garbage) and the scan moves on one byte.
    """

    def tag_pair_at(k):
        return k + 1 < len(data) and data[k] in TAG_BYTES and data[k + 1] in (GROUP_EE, GROUP_FF)

    pauses = pauses | {len(data)}
    frames, malformed, garbage, i = [], 0, 0, 0
    while i < len(data):
        if not tag_pair_at(i):
            garbage, i = garbage + 1, i + 1
            continue
        end = i + FRAME_LENGTH
        status_ok = i + 2 < len(data) and data[i + 2] == 0x01
        if end > len(data):
            accepted = False  # cut short by the end of the stream
        elif end in pauses:
            accepted = True
        elif end + 1 in pauses:
            accepted = data[end] in TAG_BYTES
        else:
            accepted = tag_pair_at(end)
        if accepted:
            if status_ok:
                frames.append(bytes(data[i:end]))
            else:
                malformed += 1
            i = end
        else:
            malformed, garbage = (malformed + 1, garbage) if status_ok else (malformed, garbage + 1)
            i += 1
    return frames, malformed, garbage


@settings(max_examples=200, deadline=None)
@given(
    st.lists(
        st.one_of(
            st.binary(max_size=70),
            st.sampled_from([b"\xcc\xee", b"\xaa\xff\x01", b"\xcc", b"\xaa\xee\x00"]),  # false frame starts
            st.builds(
                lambda s: _frame_from(*s),
                st.tuples(
                    st.sampled_from(["tip", "pulp"]),
                    st.sampled_from([GROUP_EE, GROUP_FF]),
                    st.binary(min_size=45, max_size=45),
                ),
            ),
        ),
        max_size=12,
    ),
    st.integers(1, 64),
    st.integers(1, 4),
)
def test_parser_survives_arbitrary_bytes(pieces, chunk, flush_every):
    data = b"".join(pieces)
    parser = Gen1StreamParser()
    frames, pauses = [], set()
    for number, i in enumerate(range(0, len(data), chunk)):
        frames += parser.feed(data[i : i + chunk], i)
        if number % flush_every == 0:
            frames += parser.flush()
            pauses.add(min(i + chunk, len(data)))
    frames += parser.finish()
    expected_frames, expected_malformed, expected_garbage = _reference_parse(data, pauses)
    assert [f.raw for f in frames] == expected_frames
    assert (parser.stats.frames, parser.stats.malformed, parser.stats.garbage_bytes) == (
        len(expected_frames), expected_malformed, expected_garbage)
    for frame in frames:
        assert frame.forces().shape == (15, 3)


# ---- the driver against streaming fake boards ------------------------------------------------------------------------
def _two_boards():
    return FakePaxiniGen1Board(pad_slot_base=0), FakePaxiniGen1Board(pad_slot_base=4)


def _pad_of(port_index, segment, group):
    fingers = (("thumb", "index"), ("middle", "ring"))[port_index]
    finger = fingers[0] if group == GROUP_EE else fingers[1]
    return PAD_NAMES.index(f"{finger}_{segment}")


def test_gen1_stream_with_garbage_truncation_and_unplug():
    boards = _two_boards()
    config = PaxiniGen1Config(
        ports=(
            PaxiniGen1PortConfig(boards[0].path, "thumb", "index"),
            PaxiniGen1PortConfig(boards[1].path, "middle", "ring"),
        ),
        idle_gap_s=0.004,
        queue_size=1000,
    )
    sensor = PaxiniGen1Tactile(config)
    sensor.start()
    try:
        plans = [
            Gen1StreamPlan(cycles=50, rate_hz=100.0, seed=11, unplug_after=True, bad_status_probability=0.05,
                           false_tags_with_good_status=True),
            Gen1StreamPlan(cycles=40, rate_hz=60.0, seed=12, unplug_after=False, truncate_final_frame=False),
        ]
        # The second board streams to its end before the first is unplugged: frames that arrive after a port is
        # gone are not delivered (the sensor has ended), so this order makes every board-1 frame deliverable.
        boards[1].start(plans[1])
        boards[1].join()
        assert boards[1].link.wait_drained()
        boards[0].start(plans[0])
        boards[0].join()
        time.sleep(0.2)  # nothing is read until the first port is gone: parsed frames must wait in the queue
        frames = []
        with pytest.raises(DeviceDisconnected, match=boards[0].path):
            while True:
                frames.append(sensor.read(timeout_s=2.0))
        stats = sensor.stats()
    finally:
        sensor.close()
        for board in boards:
            board.close()

    seen = {pad: set() for pad in range(8)}
    for frame in frames:
        assert frame.forces.shape == (8, 15, 3) and frame.valid.dtype == bool
        assert frame.device_time_ns == frame.host_time_ns
        for pad in np.flatnonzero(frame.valid):
            seen[pad].add((int(round(frame.forces[pad, ID_TAXEL_CYCLE, 2] * 10)), frame.forces[pad].tobytes()))
    slot = {(seg, grp): i for i, (seg, grp) in enumerate(CYCLE_ORDER)}
    for port_index, board in enumerate(boards):
        ledger = board.ledger
        port_stats = stats["ports"][board.path]
        intact = [f for f in ledger.frames if f.intact]
        assert port_stats["frames"] == len(intact)
        assert port_stats["malformed"] == ledger.expected_malformed
        assert port_stats["garbage_bytes"] == ledger.expected_garbage_bytes
        assert ledger.truncated_midstream > 0 and ledger.false_tags_outside_frames > 0
        for sent in ledger.frames:
            pad = _pad_of(port_index, sent.segment, sent.group)
            assert sent.forces[ID_TAXEL_PAD, 2] == pytest.approx(0.1 * (10 + 10 * (board.pad_slot_base + slot[
                (sent.segment, sent.group)])))
            # every intact frame reached the consumer on its own pad, bit-exact; no faulty one ever appears
            delivered = (sent.cycle, sent.forces.astype(np.float32).tobytes()) in seen[pad]
            assert delivered == sent.intact, (port_index, sent.cycle, sent.segment, sent.fault)
    assert boards[0].ledger.bad_status > 0
    assert stats["queue_dropped"] == 0


def test_gen1_read_times_out_then_disconnects_on_close():
    board = FakePaxiniGen1Board()
    sensor = PaxiniGen1Tactile(PaxiniGen1Config(ports=(PaxiniGen1PortConfig(board.path, "thumb", "index"),)))
    with pytest.raises(DeviceError, match="before start"):
        sensor.read(timeout_s=0.01)
    with sensor:
        with pytest.raises(DeviceTimeout):
            sensor.read(timeout_s=0.05)
    with pytest.raises(DeviceDisconnected):
        sensor.read(timeout_s=0.05)
    board.close()


def test_gen1_open_failure_names_the_port():
    config = PaxiniGen1Config(ports=(PaxiniGen1PortConfig("/dev/does-not-exist-paxini", "thumb", "index"),))
    with pytest.raises(Exception, match="does-not-exist-paxini"):
        PaxiniGen1Tactile(config).start()


def _rest_readings(ledger, fingers=("thumb", "index")):
    """The one reading per pad that a constant_readings board repeats, by pad index."""
    readings = {}
    for sent in ledger.frames:
        pad = PAD_NAMES.index(f"{fingers[0] if sent.group == GROUP_EE else fingers[1]}_{sent.segment}")
        assert pad not in readings or np.array_equal(readings[pad], sent.forces)
        readings[pad] = sent.forces
    return readings


def test_zero_offset_calibration_round_trip(tmp_path):
    board = FakePaxiniGen1Board()
    config = PaxiniGen1Config(ports=(PaxiniGen1PortConfig(board.path, "thumb", "index"),), idle_gap_s=0.004)
    rest = Gen1StreamPlan(cycles=120, rate_hz=100.0, truncate_probability=0.0, unplug_after=False,
                          truncate_final_frame=False, constant_readings=True, seed=5)
    pads = [PAD_NAMES.index(n) for n in ("thumb_tip", "thumb_pulp", "index_tip", "index_pulp")]
    with PaxiniGen1Tactile(config) as sensor:
        board.start(rest)
        offset = measure_zero_offset(sensor, frames=20, pads=pads, max_wait_s=10.0)
    board.close()
    expected_offset = np.zeros((8, 15, 3), dtype=np.float32)
    for pad, reading in _rest_readings(board.ledger).items():
        expected_offset[pad] = reading
    # the mean of 20 identical readings is that reading; pads of no board stay zero
    np.testing.assert_array_equal(offset, expected_offset)
    path = save_zero_offset(tmp_path / "zero.npz", offset, frames=20)
    np.testing.assert_array_equal(load_zero_offset(path), offset)

    # the driver subtracts the saved offset; normal force stays >= 0
    board2 = FakePaxiniGen1Board()
    cfg2 = PaxiniGen1Config(
        ports=(PaxiniGen1PortConfig(board2.path, "thumb", "index"),), idle_gap_s=0.004, zero_offset_file=str(path)
    )
    with PaxiniGen1Tactile(cfg2) as sensor:
        board2.start(
            Gen1StreamPlan(cycles=10, truncate_probability=0.0, unplug_after=True, truncate_final_frame=False, seed=6)
        )
        board2.join()
        frame = sensor.read(timeout_s=2.0)
    board2.close()
    raw_by_cycle = {(f.cycle, f.segment, f.group): f.forces for f in board2.ledger.frames}
    pad = PAD_NAMES.index("thumb_pulp")
    assert frame.valid[pad]
    cycle = 0
    expected = raw_by_cycle[(cycle, "pulp", GROUP_EE)] - offset[pad]
    expected[:, 2] = np.maximum(expected[:, 2], 0)
    assert np.any(expected[:, 2] == 0) and np.any(expected[:, 2] > 0)  # the clamp at zero is exercised
    np.testing.assert_allclose(frame.forces[pad], expected, atol=1e-5)


def test_tactile_zero_command_writes_file(tmp_path):
    board = FakePaxiniGen1Board()
    rig = tmp_path / "rig.yaml"
    out = tmp_path / "zero.npz"
    rig.write_text(
        "tactile:\n  backend: paxini_gen1\n  gen1:\n    idle_gap_s: 0.004\n    ports:\n"
        f"      - {{path: {board.path}, finger_group_ee: middle, finger_group_ff: ring}}\n"
    )
    board.start(Gen1StreamPlan(cycles=80, truncate_probability=0.0, unplug_after=False, truncate_final_frame=False,
                               constant_readings=True))
    written = tactile_zero(rig, frames=10, output=out)
    board.close()
    assert written == out and out.exists()
    offset = load_zero_offset(out)
    expected_offset = np.zeros((8, 15, 3), dtype=np.float32)
    for pad, reading in _rest_readings(board.ledger, fingers=("middle", "ring")).items():
        expected_offset[pad] = reading
    np.testing.assert_array_equal(offset, expected_offset)  # middle/ring from the board, thumb/index untouched


# ---- GEN3 via paxini-sdk ---------------------------------------------------------------------------------------------
def test_gen3_bins_distributed_points_onto_pad_grid():
    pytest.importorskip("paxini_sdk", reason="paxini-sdk not installed (pip install 'adaptac[paxini-gen3]')")
    from paxini_sdk import registers, sensor_registry

    from adaptac_collect.devices.paxini import PaxiniGen3Tactile

    index_tip = registers.MODULE_NAMES.index("Index-Tip")
    index_middle = registers.MODULE_NAMES.index("Index-Middle")
    thumb_tip = registers.MODULE_NAMES.index("Thumb-Tip")
    variant = sensor_registry.find_by_part_code("PXSR-STDDP03G")
    points = np.asarray(sensor_registry.load_points(variant))
    forces = np.zeros((len(points), 3), dtype=np.int64)
    distal = np.argsort(points[:, 1])[-5:]  # the five most distal points
    forces[distal] = (3, -2, 40)
    pad_variant = sensor_registry.find_by_part_code("PXSR-STDIP03B")
    pad_points = len(sensor_registry.load_points(pad_variant))
    pad_forces = np.zeros((pad_points, 3), dtype=np.int64)
    pad_forces[:, 2] = 5
    board = FakePaxiniGen3Board(
        {index_tip: len(points), index_middle: pad_points, thumb_tip: 0}, {index_tip: forces, index_middle: pad_forces}
    )
    board.corrupt_every = 7
    sensor = PaxiniGen3Tactile(PaxiniGen3Config(port=board.path, calibrate_on_start=True))
    try:
        sensor.start()
        frame = None
        for _ in range(20):
            frame = sensor.read(timeout_s=2.0)
        time.sleep(0.1)
    finally:
        sensor.close()
        board.close()
    tip, pulp = PAD_NAMES.index("index_tip"), PAD_NAMES.index("index_pulp")
    assert board.calibrations == 1
    assert frame.valid[tip] and frame.valid[pulp]
    assert not frame.valid[PAD_NAMES.index("thumb_tip")]  # resultant-only module
    assert "streams no distributed force" in sensor.unavailable_pads["thumb_tip"]
    assert "not active" in sensor.unavailable_pads["ring_tip"]
    assert "index_tip" not in sensor.unavailable_pads and "index_pulp" not in sensor.unavailable_pads
    tip_forces = frame.forces[tip]
    np.testing.assert_allclose(tip_forces.sum(axis=0), [5 * 0.3, 5 * -0.2, 5 * 4.0], atol=1e-4)  # conserved
    rows = np.flatnonzero(np.abs(tip_forces).sum(axis=1) > 0) // 3
    assert set(rows.tolist()) == {4}  # distal points land on the distal row
    np.testing.assert_allclose(frame.forces[pulp][:, 2].sum(), pad_points * 0.5, atol=1e-4)
    assert sensor.malformed >= 1  # frames with a wrong LRC were rejected
    assert sensor.frames >= 20


def test_gen3_missing_sdk_names_the_extra(monkeypatch):
    import sys

    from adaptac_collect.devices.paxini import PaxiniGen3Tactile

    monkeypatch.setitem(sys.modules, "paxini_sdk", None)
    with pytest.raises(ImportError, match=r"adaptac\[paxini-gen3\]"):
        PaxiniGen3Tactile(PaxiniGen3Config()).start()
