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
)
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from adaptac_collect.devices.base import DeviceDisconnected, DeviceError, DeviceTimeout
from adaptac_collect.devices.paxini import (
    FRAME_LENGTH,
    GROUP_EE,
    GROUP_FF,
    PULP_TAXEL_ORDER,
    TAG_PULP,
    TAG_TIP,
    Gen1StreamParser,
    PaxiniGen1Tactile,
    decode_gen1_payload,
    encode_gen1_frame,
    load_zero_offset,
    measure_zero_offset,
    save_zero_offset,
    tactile_zero,
)
from adaptac_collect.devices.real_config import PaxiniGen1Config, PaxiniGen1PortConfig, PaxiniGen3Config
from retarget.tactile_layout import PAD_NAMES

pytest.importorskip("serial", reason="pyserial is needed for the PaXini drivers (pip install 'adaptac[paxini]')")


# ---- frame layout --------------------------------------------------------------------------------------------------
def test_pulp_frame_decodes_per_reference_layout():
    """Raw taxel j carries fz = j counts, fx = -1 count: check reorder, signedness and scale by hand."""
    payload = bytearray()
    for j in range(15):
        payload += bytes([0xFF, j, j])  # fx = -1 (int8), fy = j, fz = j
    forces = decode_gen1_payload(bytes(payload), "pulp")
    # layout taxel 0 = row 0, col 0 = vendor taxel 0 (x -4.7, y 3.3) = raw pulp taxel PULP_TAXEL_ORDER[0] = 4
    assert forces[0].tolist() == pytest.approx([-0.1, 0.4, 0.4])
    # layout taxel 1 = row 0, col 1 = vendor taxel 5 (x 0, y 3.3) = raw taxel PULP_TAXEL_ORDER[5] = 12
    assert forces[1, 2] == pytest.approx(1.2)
    # layout taxel 14 = row 4, col 2 = vendor taxel 14 (x 4.7, y 21.3) = raw taxel 10
    assert forces[14, 2] == pytest.approx(1.0)
    assert PULP_TAXEL_ORDER[14] == 10
    tip = decode_gen1_payload(bytes(payload), "tip")  # tips are not permuted: layout 1 = vendor 5 = raw 5
    assert tip[1, 2] == pytest.approx(0.5) and tip[3, 2] == pytest.approx(0.1)
    big = decode_gen1_payload(bytes([0x80, 0x7F, 0xFF] * 15), "tip")
    assert big[0].tolist() == pytest.approx([-12.8, 12.7, 25.5])  # int8, int8, uint8


def test_encode_decode_round_trip():
    rng = np.random.default_rng(3)
    forces = np.round(rng.uniform(-5, 5, size=(15, 3)), 1)
    forces[:, 2] = np.abs(forces[:, 2])
    for segment in ("tip", "pulp"):
        frame = encode_gen1_frame(segment, GROUP_FF, forces)
        assert len(frame) == FRAME_LENGTH and frame[0] == (TAG_TIP if segment == "tip" else TAG_PULP)
        parser = Gen1StreamParser()
        (parsed,) = parser.feed(frame, 7) + parser.flush()
        assert parsed.segment == segment and parsed.group == GROUP_FF and parsed.host_time_ns == 7
        np.testing.assert_allclose(parsed.forces(), forces, atol=1e-6)


def test_parser_rejects_bad_status_and_truncation():
    forces = np.zeros((15, 3))
    good = encode_gen1_frame("tip", GROUP_EE, forces)
    bad_status = encode_gen1_frame("pulp", GROUP_EE, forces, status=0x00)
    truncated = good[:30]
    parser = Gen1StreamParser()
    frames = parser.feed(good + bad_status + truncated + good + b"\x11\x22" + good, 1) + parser.finish()
    # good, [bad status], [truncated], good (then garbage follows it: unconfirmed), good (confirmed by the end)
    assert len(frames) == 2
    assert parser.stats.frames == 2
    assert parser.stats.malformed == 3  # bad status, truncated, the good frame that ran into garbage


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


@settings(max_examples=150, deadline=None)
@given(
    st.lists(
        st.one_of(
            st.binary(max_size=70),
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
)
def test_parser_survives_arbitrary_bytes(pieces, chunk):
    data = b"".join(pieces)
    parser = Gen1StreamParser()
    frames = []
    for i in range(0, len(data), chunk):
        frames += parser.feed(data[i : i + chunk], i)
        if i % (3 * chunk) == 0:
            frames += parser.flush()
    frames += parser.finish()
    for frame in frames:
        assert len(frame.raw) == FRAME_LENGTH and frame.raw[0] in TAG_BYTES and frame.raw[2] == 0x01
        assert frame.forces().shape == (15, 3)
    assert parser.stats.frames == len(frames)
    assert FRAME_LENGTH * len(frames) + parser.stats.garbage_bytes <= len(data)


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
            Gen1StreamPlan(cycles=50, rate_hz=100.0, seed=11, unplug_after=True),
            Gen1StreamPlan(cycles=40, rate_hz=60.0, seed=12, unplug_after=False, truncate_final_frame=False),
        ]
        for board, plan in zip(boards, plans):
            board.start(plan)
        for board in boards:
            board.join()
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
    for port_index, board in enumerate(boards):
        ledger = board.ledger
        port_stats = stats["ports"][board.path]
        intact = [f for f in ledger.frames if f.intact]
        assert port_stats["frames"] == len(intact)
        assert port_stats["malformed"] == ledger.truncated_midstream + ledger.truncated_final
        assert port_stats["garbage_bytes"] == ledger.expected_garbage_bytes
        assert ledger.truncated_midstream > 0
        for sent in intact:  # every intact frame reached the consumer, bit-exact
            pad = _pad_of(port_index, sent.segment, sent.group)
            expected_forces = sent.forces.astype(np.float32)
            assert (sent.cycle, expected_forces.tobytes()) in seen[pad], (port_index, sent.cycle, sent.segment)
        slot = {(seg, grp): i for i, (seg, grp) in enumerate(CYCLE_ORDER)}
        for sent in intact:
            pad = _pad_of(port_index, sent.segment, sent.group)
            code = 10 + 10 * (board.pad_slot_base + slot[(sent.segment, sent.group)])
            assert sent.forces[ID_TAXEL_PAD, 2] == pytest.approx(code * 0.1)
        delivered = {(pad, c) for pad in seen for c, _ in seen[pad]}
        for sent in ledger.frames:
            if not sent.intact:  # a truncated frame's reading never appears
                pad = _pad_of(port_index, sent.segment, sent.group)
                assert not any(sent.forces.astype(np.float32).tobytes() == b for c, b in seen[pad])
        assert delivered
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


def test_zero_offset_calibration_round_trip(tmp_path):
    board = FakePaxiniGen1Board()
    config = PaxiniGen1Config(ports=(PaxiniGen1PortConfig(board.path, "thumb", "index"),), idle_gap_s=0.004)
    rest = Gen1StreamPlan(
        cycles=120, rate_hz=100.0, truncate_probability=0.0, unplug_after=False, truncate_final_frame=False, seed=5
    )
    board.start(rest)
    pads = [PAD_NAMES.index(n) for n in ("thumb_tip", "thumb_pulp", "index_tip", "index_pulp")]
    with PaxiniGen1Tactile(config) as sensor:
        offset = measure_zero_offset(sensor, frames=20, pads=pads, max_wait_s=10.0)
    board.close()
    assert np.all(offset[[p for p in range(8) if p not in pads]] == 0)
    assert np.all(offset[pads][..., 2] >= 0) and np.any(offset[pads] != 0)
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
    np.testing.assert_allclose(frame.forces[pad], expected, atol=1e-5)


def test_tactile_zero_command_writes_file(tmp_path):
    board = FakePaxiniGen1Board()
    rig = tmp_path / "rig.yaml"
    out = tmp_path / "zero.npz"
    rig.write_text(
        "tactile:\n  backend: paxini_gen1\n  gen1:\n    idle_gap_s: 0.004\n    ports:\n"
        f"      - {{path: {board.path}, finger_group_ee: middle, finger_group_ff: ring}}\n"
    )
    board.start(Gen1StreamPlan(cycles=80, truncate_probability=0.0, unplug_after=False, truncate_final_frame=False))
    written = tactile_zero(rig, frames=10, output=out)
    board.close()
    assert written == out and out.exists()
    offset = load_zero_offset(out)
    middle_ring = [PAD_NAMES.index(n) for n in ("middle_tip", "middle_pulp", "ring_tip", "ring_pulp")]
    assert np.any(offset[middle_ring] != 0) and np.all(offset[[0, 1, 2, 3]] == 0)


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
