"""LEAP hand driver through dynamixel-sdk, unchanged, against a fake Protocol 2.0 bus on a pseudo-terminal."""

from __future__ import annotations

import math
import time

import numpy as np
import pytest

pytest.importorskip("dynamixel_sdk", reason="dynamixel-sdk not installed (pip install 'adaptac[leap]')")

from fakes.dynamixel_bus import (  # noqa: E402
    ADDR_HARDWARE_ERROR_STATUS,
    ADDR_PRESENT_POSITION,
    HW_ERROR_OVERHEATING,
    HW_ERROR_OVERLOAD,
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


def _hand(bus, limiter_clock=time.monotonic, **safety):
    config = LeapHandConfig(port=bus.path, comm_retries=3)
    return LeapDynamixelHand(config, SafetyConfig(**({"command_timeout_s": 5.0} | safety)), limiter_clock=limiter_clock)


class SteppedClock:
    """A clock for the rate limiter that only moves when the test says so."""

    def __init__(self, start_s: float = 100.0):
        self.now_s = start_s

    def __call__(self) -> float:
        return self.now_s

    def advance(self, seconds: float) -> None:
        self.now_s += seconds


def _ticks(joint_rad):
    """Goal ticks for hand-model joint angles: motor = q + pi, 4096 ticks per turn (TELEOP.md section 5)."""
    return np.rint((np.asarray(joint_rad) + math.pi) * TICKS).astype(int)


def _goal_writes(bus):
    """Goal ticks of every sync write on the wire, oldest first: {motor id: ticks} each."""
    writes = []
    for _, params in bus.instructions(INST_SYNC_WRITE):
        size = int.from_bytes(params[2:4], "little")
        entries = params[4:]
        writes.append({entries[i]: int.from_bytes(entries[i + 1 : i + 1 + size], "little", signed=True)
                       for i in range(0, len(entries), size + 1)})
    return writes


def _wait_for_goal_writes(bus, count, timeout_s=2.0):
    """Sync writes get no reply; wait until the fake bus has taken in `count` of them."""
    deadline = time.monotonic() + timeout_s
    while len(_goal_writes(bus)) < count and time.monotonic() < deadline:
        time.sleep(0.005)
    writes = _goal_writes(bus)
    assert len(writes) >= count, f"only {len(writes)} goal sync writes reached the bus"
    return writes


def _bus_goals(bus):
    return np.array([bus.register(j, ADDR_GOAL_POSITION, 4, signed=True) for j in range(16)])


def _bus_present(bus):
    return np.array([bus.register(j, ADDR_PRESENT_POSITION, 4, signed=True) for j in range(16)])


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


def test_rate_limit_is_max_velocity_times_dt(bus):
    model = LeapHandModel("right")
    clock = SteppedClock()
    hand = _hand(bus, limiter_clock=clock)
    with hand:  # start-up holds the present position (0 rad: the fake servos sit at 2048 ticks) at t = 100 s
        writes = len(_goal_writes(bus))
        clock.advance(0.05)
        hand.command(model.upper)  # a big jump: 8 rad/s x 0.05 s = 0.4 rad per joint at most
        first = np.minimum(model.upper, 8.0 * 0.05)
        clock.advance(0.03)
        hand.command(model.upper)  # 0.24 rad more
        second = np.minimum(model.upper, first + 8.0 * 0.03)
        clock.advance(5.0)  # a long pause counts as max_step_dt_s = 0.2 s: 1.6 rad, not a jump to the target
        hand.command(model.lower)
        third = np.maximum(model.lower, second - 8.0 * 0.2)
        sent = _wait_for_goal_writes(bus, writes + 3)[writes:]
    for got, expected in zip(sent, (first, second, third)):
        np.testing.assert_array_equal([got[j] for j in range(16)], _ticks(expected))
    far = model.upper > 0.4 + 0.24 + 0.05  # e.g. MCP flex (2.23 rad): still on its way after two steps
    assert far.sum() >= 4 and np.all(second[far] < model.upper[far])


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


def test_watchdog_holds_where_the_fingers_are_not_at_the_stale_target(bus):
    clock = SteppedClock()
    hand = _hand(bus, limiter_clock=clock, command_timeout_s=0.15)
    held_at = int(_ticks(0.15)[()])  # neither the start-up pose (0 rad) nor the target (0.4 rad)
    with hand:
        bus.hold_fingers_at({j: held_at for j in range(16)})  # something stops the fingers: they cannot follow
        writes = len(_goal_writes(bus))
        clock.advance(0.2)  # one full step: the command reaches its 0.4 rad target at once
        hand.command(np.full(16, 0.4))
        deadline = time.monotonic() + 2.0
        while hand.holds == 0 and time.monotonic() < deadline:
            time.sleep(0.02)
        assert hand.holds == 1
        sent = _wait_for_goal_writes(bus, writes + 2)
        assert len(sent) == writes + 2  # the command, then one hold write
        command, hold = sent[writes], sent[writes + 1]
        present, goals = _bus_present(bus), _bus_goals(bus)
        np.testing.assert_array_equal(present, held_at)  # the fingers did not move
        np.testing.assert_array_equal([command[j] for j in range(16)], _ticks(np.full(16, 0.4)))
        np.testing.assert_array_equal([hold[j] for j in range(16)], present)  # the hold is the present position
        np.testing.assert_array_equal(goals, present)
        assert np.all(goals != _ticks(np.full(16, 0.4)))  # ... not the stale target
        time.sleep(0.3)
        assert hand.holds == 1  # fires once per silence


def test_blocked_fingers_pull_at_the_current_limit(bus):
    """Current-based position mode: a finger that cannot reach its goal saturates at hand.current_limit (350 mA)."""
    clock = SteppedClock()
    hand = _hand(bus, limiter_clock=clock)
    with hand:
        bus.hold_fingers_at({j: int(_ticks(0.3)[()]) for j in range(16)})
        clock.advance(0.2)
        target = np.where(np.arange(16) % 2 == 0, 0.6, 0.0)  # even joints pushed open, odd ones pulled back
        hand.command(target)
        deadline = time.monotonic() + 2.0
        state = hand.read_state(timeout_s=1.0)
        while np.any(np.abs(state.effort) < 0.3) and time.monotonic() < deadline:
            state = hand.read_state(timeout_s=1.0)
        np.testing.assert_allclose(state.effort, np.where(target > 0.3, 0.350, -0.350), atol=1e-9)
        np.testing.assert_allclose(state.position, _ticks(0.3) / TICKS - math.pi, atol=1e-9)
        bus.release_fingers()
        deadline = time.monotonic() + 2.0
        while np.any(np.abs(state.position - target) > 2 / TICKS) and time.monotonic() < deadline:
            state = hand.read_state(timeout_s=1.0)
        np.testing.assert_allclose(state.position, target, atol=2 / TICKS)  # released: they reach their goals


def test_gains_read_back_over_the_wire(bus):
    hand = _hand(bus)
    with hand:
        pass
    from dynamixel_sdk import COMM_SUCCESS, PacketHandler, PortHandler

    port = PortHandler(bus.path)
    assert port.setBaudRate(4_000_000)
    packet = PacketHandler(2.0)
    try:
        for motor in range(16):
            read = {}
            for name, address in (("kp", ADDR_POSITION_P_GAIN), ("ki", ADDR_POSITION_I_GAIN),
                                  ("kd", ADDR_POSITION_D_GAIN), ("current", ADDR_GOAL_CURRENT)):
                value, result, error = packet.read2ByteTxRx(port, motor, address)
                assert result == COMM_SUCCESS and error == 0, (motor, name)
                read[name] = value
            mode, result, _ = packet.read1ByteTxRx(port, motor, ADDR_OPERATING_MODE)
            assert result == COMM_SUCCESS
            assert read == {"kp": 450 if motor in (0, 4, 8) else 600, "ki": 0, "kd": 200, "current": 350}
            assert mode == 5
    finally:
        port.closePort()


def test_hardware_error_is_named_and_torque_goes_off(bus):
    hand = _hand(bus)
    with hand:
        hand.read_state(timeout_s=1.0)
        bus.inject_hardware_error(5, HW_ERROR_OVERLOAD)
        bus.inject_hardware_error(12, HW_ERROR_OVERHEATING)
        with pytest.raises(DeviceError, match=r"motor 5: overload; motor 12: overheating.*power-cycle"):
            hand.read_state(timeout_s=1.0)
        assert all(bus.register(j, ADDR_TORQUE_ENABLE, 1) == 0 for j in range(16))
    assert bus.register(5, ADDR_HARDWARE_ERROR_STATUS, 1) == HW_ERROR_OVERLOAD  # latched until a reboot


def test_hardware_error_at_start_refuses_to_start(bus):
    bus.inject_hardware_error(3, HW_ERROR_OVERLOAD)
    hand = _hand(bus)
    with pytest.raises(DeviceError, match=r"motor 3: overload"):
        hand.start()
    assert all(bus.register(j, ADDR_TORQUE_ENABLE, 1) == 0 for j in range(16))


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
