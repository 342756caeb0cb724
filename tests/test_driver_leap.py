"""LEAP hand driver through dynamixel-sdk, unchanged, against a fake Protocol 2.0 bus on a pseudo-terminal."""

from __future__ import annotations

import math
import time

import numpy as np
import pytest

pytest.importorskip("dynamixel_sdk", reason="dynamixel-sdk not installed (pip install 'adaptac[leap]')")

from fakes.dynamixel_bus import (  # noqa: E402
    ADDR_PRESENT_POSITION,
    INST_SYNC_READ,
    INST_SYNC_WRITE,
    FakeDynamixelBus,
    crc16,
    stuff,
    unstuff,
)

from adaptac_collect.devices.base import DeviceDisconnected, DeviceError, DeviceTimeout  # noqa: E402
from adaptac_collect.devices.leap_dynamixel import (  # noqa: E402
    ADDR_GOAL_CURRENT,
    ADDR_GOAL_POSITION,
    ADDR_OPERATING_MODE,
    ADDR_POSITION_D_GAIN,
    ADDR_POSITION_I_GAIN,
    ADDR_POSITION_P_GAIN,
    ADDR_TORQUE_ENABLE,
    LeapDynamixelHand,
)
from adaptac_collect.devices.real_config import LeapHandConfig, SafetyConfig  # noqa: E402
from retarget.hand_model import LeapHandModel  # noqa: E402

TICKS = 4096 / (2 * math.pi)


@pytest.fixture
def bus():
    fake = FakeDynamixelBus()
    yield fake
    fake.close()


def _hand(bus, **safety):
    config = LeapHandConfig(port=bus.path, comm_retries=3)
    return LeapDynamixelHand(config, SafetyConfig(**({"command_timeout_s": 5.0} | safety)))


def test_crc_and_stuffing_match_the_sdk():
    from dynamixel_sdk import PacketHandler

    handler = PacketHandler(2.0)
    data = bytes(range(256)) * 2
    assert crc16(data) == handler.updateCRC(0, list(data), len(data))
    body = bytes([0x55, 0x00, 0xFF, 0xFF, 0xFD, 0x01, 0xFF, 0xFF, 0xFD])
    assert stuff(body) == bytes([0x55, 0x00, 0xFF, 0xFF, 0xFD, 0xFD, 0x01, 0xFF, 0xFF, 0xFD, 0xFD])
    assert unstuff(stuff(body)) == body


def test_start_configures_every_servo(bus):
    hand = _hand(bus)
    hand.start()
    try:
        for joint in range(16):
            assert bus.register(joint, ADDR_OPERATING_MODE, 1) == 5
            kp = 450 if joint in (0, 4, 8) else 600
            assert bus.register(joint, ADDR_POSITION_P_GAIN, 2) == kp
            assert bus.register(joint, ADDR_POSITION_I_GAIN, 2) == 0
            assert bus.register(joint, ADDR_POSITION_D_GAIN, 2) == 200
            assert bus.register(joint, ADDR_GOAL_CURRENT, 2) == 350
            assert bus.register(joint, ADDR_TORQUE_ENABLE, 1) == 1
        state = hand.read_state(timeout_s=1.0)
        np.testing.assert_allclose(state.position, 0.0, atol=1e-9)  # fake servos start at 2048 ticks = pi
        assert state.host_time_ns == state.device_time_ns
        assert hand.joint_names == tuple(str(k) for k in range(16))
    finally:
        hand.close()
    assert all(bus.register(j, ADDR_TORQUE_ENABLE, 1) == 0 for j in range(16))


def test_commands_become_goal_ticks_and_are_clamped(bus):
    model = LeapHandModel("right")
    hand = _hand(bus)
    with hand:
        q = np.clip(np.linspace(-0.3, 1.2, 16), model.lower, model.upper)
        q[1] = 5.0  # beyond the MCP flex limit
        q[12] = -3.0  # below the thumb limit
        for _ in range(40):  # the rate limiter walks there in steps of at most 8 rad/s * dt
            hand.command(q)
            time.sleep(0.01)
        expected = model.clamp(q)
        goals = np.array([bus.register(j, ADDR_GOAL_POSITION, 4, signed=True) for j in range(16)])
        np.testing.assert_array_equal(goals, np.rint((expected + math.pi) * TICKS).astype(int))
        assert expected[1] == pytest.approx(model.upper[1]) and expected[12] == pytest.approx(model.lower[12])
        time.sleep(0.3)  # the fake servos move towards the goal
        state = hand.read_state(timeout_s=1.0)
        np.testing.assert_allclose(state.position, expected, atol=2 / TICKS)
        with pytest.raises(ValueError, match="NaN"):
            hand.command(np.full(16, np.nan))
        with pytest.raises(ValueError, match="shape"):
            hand.command(np.zeros(15))


def test_rate_limit_bounds_each_step(bus):
    model = LeapHandModel("right")
    hand = _hand(bus)
    with hand:
        before = np.array([bus.register(j, ADDR_GOAL_POSITION, 4, signed=True) for j in range(16)])
        hand.command(model.upper)  # a big jump from 0 rad
        time.sleep(0.05)  # the sync write has no reply: let the fake bus take it in
        after = np.array([bus.register(j, ADDR_GOAL_POSITION, 4, signed=True) for j in range(16)])
    step_rad = np.abs(after - before) / TICKS
    max_step = 8.0 * 0.2  # max velocity x the capped step time
    assert np.all(step_rad <= max_step + 1e-3) and np.all(step_rad > 0)
    far = model.upper > max_step + 0.1  # e.g. MCP flex (2.23 rad): cannot get there in one step
    assert far.any() and np.all(step_rad[far] < model.upper[far] - 0.05)


def test_retries_corrupt_and_missing_replies(bus):
    hand = _hand(bus)
    with hand:
        before = hand.retries
        reads_before = len(bus.instructions(INST_SYNC_READ))
        bus.corrupt_replies(1)
        state = hand.read_state(timeout_s=1.0)
        assert state.position.shape == (16,)
        bus.drop_replies(1)
        hand.read_state(timeout_s=1.0)
        assert hand.retries >= before + 2
        assert len(bus.instructions(INST_SYNC_READ)) >= reads_before + 4
        bus.corrupt_replies(1000)
        with pytest.raises(DeviceTimeout, match="state read failed"):
            hand.read_state(timeout_s=1.0)
        bus.clear_faults()
        hand.read_state(timeout_s=1.0)  # the bus recovers


def test_missing_motor_is_named(bus):
    config = LeapHandConfig(port=bus.path, motor_ids=tuple(range(15)) + (42,), comm_retries=1)
    with pytest.raises(DeviceError, match=r"\[42\]"):
        LeapDynamixelHand(config).start()
    assert all(bus.register(j, ADDR_TORQUE_ENABLE, 1) == 0 for j in range(15))


def test_watchdog_holds_position_when_commands_stop(bus):
    hand = _hand(bus, command_timeout_s=0.15)
    with hand:
        sync_writes = len(bus.instructions(INST_SYNC_WRITE))
        hand.command(np.full(16, 0.4))
        deadline = time.monotonic() + 2.0
        while hand.holds == 0 and time.monotonic() < deadline:
            time.sleep(0.02)
        assert hand.holds == 1
        time.sleep(0.05)  # sync writes have no reply: let the fake bus take them in
        assert len(bus.instructions(INST_SYNC_WRITE)) == sync_writes + 2  # the command, then one hold write
        present = np.array([bus.register(j, ADDR_PRESENT_POSITION, 4, signed=True) for j in range(16)])
        goals = np.array([bus.register(j, ADDR_GOAL_POSITION, 4, signed=True) for j in range(16)])
        assert np.all(np.abs(goals - present) <= 60)  # holds where the fingers were, not at the old target
        time.sleep(0.3)
        assert hand.holds == 1  # fires once per silence


def test_unplug_raises_disconnected(bus):
    hand = _hand(bus)
    hand.start()
    bus.link.close()
    with pytest.raises(DeviceDisconnected):
        hand.read_state(timeout_s=0.5)
    hand.close()


def test_missing_sdk_names_the_extra(monkeypatch):
    import sys

    monkeypatch.setitem(sys.modules, "dynamixel_sdk", None)
    with pytest.raises(ImportError, match=r"adaptac\[leap\]"):
        LeapDynamixelHand(LeapHandConfig(port="/dev/null")).start()
