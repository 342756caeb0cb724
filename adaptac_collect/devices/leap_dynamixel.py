"""LEAP hand over Dynamixel Protocol 2.0 (extra `leap`: dynamixel-sdk, which keeps the classic PortHandler /
PacketHandler / GroupSyncRead / GroupSyncWrite API in 4.1.0).

Start-up, per servo: torque off, current-based position control (value 5 at register 11), position gains kP / kI /
kD (84 / 82 / 80; the MCP side joints 0/4/8 at 0.75 kP), the current limit (goal current, register 102), the goal
set to the present position, torque on. Then one sync read of the 10 bytes at 126 (present current 126, velocity
128, position 132) per `read_state`, and one sync write of the goal position (116) per `command`.

Joint space is the hand model's (`retarget.hand_model.LeapHandModel`, joints "0".."15" in motor-id order):
motor k = q["k"] + pi, 4096 ticks per turn. Commands are checked (finite, 16 values), clamped to the model's joint
limits and rate-limited by `max_joint_velocity_rad_s`. A watchdog holds the hand at its present position when no
command has arrived for `SafetyConfig.command_timeout_s`.

Errors: a corrupt or missing reply is retried `comm_retries` times; if it still fails the read raises
`DeviceTimeout` (the bus may recover). If the port fails (unplugged), torque is switched off where the bus still
answers and `DeviceDisconnected` is raised. A servo that latched a hardware error (overload, overheating, ...) sets
the Alert bit in the error byte of every status packet; the state read looks at each servo's error byte (the
sdk's GroupSyncRead drops it, so the driver sends the sync read and collects the replies itself), reads that
servo's Hardware Error Status (register 70), switches torque off and raises `DeviceError` naming the motor and the
error. `close()` always switches torque off.
"""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Callable

import numpy as np

from adaptac_collect import clock
from adaptac_collect.devices.base import DeviceDisconnected, DeviceError, DeviceTimeout, Hand, HandState
from adaptac_collect.devices.real_config import LeapHandConfig, SafetyConfig
from adaptac_collect.devices.safety import JointRateLimiter, Watchdog, require_finite

LEAP_EXTRA_HINT = "pip install 'adaptac[leap]'"
PROTOCOL_VERSION = 2.0

ADDR_OPERATING_MODE = 11
ADDR_TORQUE_ENABLE = 64
ADDR_HARDWARE_ERROR_STATUS = 70
ADDR_POSITION_D_GAIN = 80
ADDR_POSITION_I_GAIN = 82
ADDR_POSITION_P_GAIN = 84
ADDR_GOAL_CURRENT = 102  # acts as the current limit in current-based position mode
ADDR_GOAL_POSITION = 116
ADDR_PRESENT_CURRENT = 126
ADDR_PRESENT_VELOCITY = 128
ADDR_PRESENT_POSITION = 132
STATE_BLOCK_START = ADDR_PRESENT_CURRENT
STATE_BLOCK_LENGTH = 10  # current (2) + velocity (4) + position (4)
GOAL_POSITION_BYTES = 4

CURRENT_BASED_POSITION_MODE = 5
TORQUE_ON = 1
TORQUE_OFF = 0
TICKS_PER_TURN = 4096
RAD_PER_TICK = 2.0 * math.pi / TICKS_PER_TURN
VELOCITY_RAD_S_PER_UNIT = 0.229 * 2.0 * math.pi / 60.0  # X-series: 0.229 rpm per unit
CURRENT_A_PER_UNIT = 0.001  # XC330: 1 mA per unit
HARDWARE_ALERT_BIT = 0x80  # status error byte bit 7: overload, overheating, voltage...
HARDWARE_ERROR_NAMES = {  # Hardware Error Status (register 70) bits
    0x01: "input voltage out of range",
    0x04: "overheating",
    0x08: "motor encoder failure",
    0x10: "electrical shock",
    0x20: "overload",
}
RETRY_PAUSE_S = 0.003  # lets a late reply arrive before the retry flushes the input


def _import_dynamixel_sdk():
    try:
        import dynamixel_sdk
    except ImportError as exc:
        raise ImportError(f"the LEAP hand driver needs dynamixel-sdk: {LEAP_EXTRA_HINT}") from exc
    return dynamixel_sdk


def _signed(value: int, bits: int) -> int:
    value &= (1 << bits) - 1
    return value - (1 << bits) if value >= 1 << (bits - 1) else value


def ticks_from_motor_rad(motor_rad: np.ndarray) -> np.ndarray:
    return np.rint(np.asarray(motor_rad, dtype=np.float64) / RAD_PER_TICK).astype(np.int64)


def describe_hardware_error(bits: int) -> str:
    names = [name for bit, name in HARDWARE_ERROR_NAMES.items() if bits & bit]
    unknown = bits & ~sum(HARDWARE_ERROR_NAMES)
    if unknown:
        names.append(f"unknown bits 0x{unknown:02X}")
    return ", ".join(names) or "no bit set in Hardware Error Status"


def _field(data: list[int], address: int, size: int) -> int:
    """A signed little-endian register from a state-block reply (which starts at STATE_BLOCK_START)."""
    offset = address - STATE_BLOCK_START
    return int.from_bytes(bytes(data[offset : offset + size]), "little", signed=True)


class LeapDynamixelHand(Hand):
    name = "leap_hand"

    def __init__(self, config: LeapHandConfig, safety: SafetyConfig | None = None, hand_model=None,
                 limiter_clock: Callable[[], float] = time.monotonic):
        """`limiter_clock` (seconds) times the rate limiter's steps; a test passes one it controls."""
        self.config = config
        self._limiter_clock = limiter_clock
        self.safety = safety or SafetyConfig()
        if hand_model is None:
            from retarget.hand_model import LeapHandModel

            hand_model = LeapHandModel(config.side)
        self.model = hand_model
        self._sdk = None
        self._port = None
        self._packet = None
        self._sync_read = None
        self._lock = threading.RLock()
        self._limiter = JointRateLimiter(config.max_joint_velocity_rad_s, self.safety.max_step_dt_s)
        self._watchdog = Watchdog(self.safety.command_timeout_s, self._hold_position)
        self._torque_on = False
        self.retries = 0  # communication retries so far (corrupt or missing replies)
        self.holds = 0  # times the watchdog made the hand hold its position
        self.last_command_ticks: np.ndarray | None = None

    @property
    def joint_names(self) -> tuple[str, ...]:
        return tuple(self.model.joint_names)

    # -- lifecycle ----------------------------------------------------------------------------------------------------
    def start(self) -> None:
        if self._port is not None:
            return
        sdk = _import_dynamixel_sdk()
        self._sdk = sdk
        port = sdk.PortHandler(self.config.port)
        try:
            opened = port.setBaudRate(self.config.baudrate)  # opens the port at that rate
        except Exception as exc:  # pyserial raises when the device node is missing or busy
            raise DeviceError(
                f"LEAP hand: cannot open {self.config.port} ({exc}); check the U2D2 cable and the port name "
                "(`adaptac-collect devices` lists ports that answer as Dynamixel)"
            ) from exc
        if not opened:
            raise DeviceError(
                f"LEAP hand: dynamixel-sdk does not support {self.config.baudrate} baud; use e.g. 4000000"
            )
        self._port = port
        self._packet = sdk.PacketHandler(PROTOCOL_VERSION)
        try:
            self._configure()
        except Exception:
            self._torque_off_quietly()
            self._close_port()
            raise
        self._watchdog.start()

    def _configure(self) -> None:
        missing = [motor for motor in self.config.motor_ids if not self._ping(motor)]
        if missing:
            raise DeviceError(
                f"LEAP hand: motor id(s) {missing} do not answer on {self.config.port} at {self.config.baudrate} baud; "
                "check power, the daisy chain and hand.motor_ids / hand.baudrate"
            )
        for joint, motor in enumerate(self.config.motor_ids):
            kp = self.config.kp * (self.config.side_joint_kp_scale if joint in self.config.side_joints else 1.0)
            self._write(motor, ADDR_TORQUE_ENABLE, 1, TORQUE_OFF)
            self._write(motor, ADDR_OPERATING_MODE, 1, CURRENT_BASED_POSITION_MODE)
            self._write(motor, ADDR_POSITION_P_GAIN, 2, int(round(kp)))
            self._write(motor, ADDR_POSITION_I_GAIN, 2, self.config.ki)
            self._write(motor, ADDR_POSITION_D_GAIN, 2, self.config.kd)
            self._write(motor, ADDR_GOAL_CURRENT, 2, self.config.current_limit)
        sync_read = self._sdk.GroupSyncRead(self._port, self._packet, STATE_BLOCK_START, STATE_BLOCK_LENGTH)
        for motor in self.config.motor_ids:
            sync_read.addParam(motor)
        self._sync_read = sync_read
        # Hold where the hand is: the goal register still has whatever the last session left there.
        state = self.read_state(timeout_s=1.0)
        self._send_goal(self.model.clamp(state.position))
        self._limiter.reset(self.model.clamp(state.position), self._limiter_clock())
        for motor in self.config.motor_ids:
            self._write(motor, ADDR_TORQUE_ENABLE, 1, TORQUE_ON)
        self._torque_on = True

    def close(self) -> None:
        self._watchdog.stop()
        with self._lock:
            if self._port is None:
                return
            self._torque_off_quietly()
            self._close_port()

    def _close_port(self) -> None:
        try:
            self._port.closePort()
        except Exception:  # noqa: BLE001 - an unplugged adapter may fail to close
            pass
        self._port = None
        self._sync_read = None

    def _torque_off_quietly(self) -> None:
        if self._port is None or self._packet is None:
            return
        for motor in self.config.motor_ids:
            for _ in range(self.config.comm_retries + 1):
                try:
                    result, _ = self._packet.write1ByteTxRx(self._port, motor, ADDR_TORQUE_ENABLE, TORQUE_OFF)
                except Exception:  # noqa: BLE001 - the port is gone; nothing more can be done
                    self._torque_on = False
                    return
                if result == self._sdk.COMM_SUCCESS:
                    break
                self._pause_before_retry()
        self._torque_on = False

    # -- bus primitives ------------------------------------------------------------------------------------------------
    def _pause_before_retry(self) -> None:
        self.retries += 1
        time.sleep(RETRY_PAUSE_S)

    def _fail_disconnected(self, exc: Exception) -> DeviceDisconnected:
        self._torque_off_quietly()
        return DeviceDisconnected(f"LEAP hand: port {self.config.port} failed ({exc}); replug the U2D2 and restart")

    def _ping(self, motor: int) -> bool:
        for attempt in range(self.config.comm_retries + 1):
            try:
                _, result, _ = self._packet.ping(self._port, motor)
            except Exception as exc:
                raise self._fail_disconnected(exc) from exc
            if result == self._sdk.COMM_SUCCESS:
                return True
            if attempt < self.config.comm_retries:
                self._pause_before_retry()
        return False

    def _write(self, motor: int, address: int, size: int, value: int) -> None:
        writer = {1: self._packet.write1ByteTxRx, 2: self._packet.write2ByteTxRx, 4: self._packet.write4ByteTxRx}[size]
        with self._lock:
            for attempt in range(self.config.comm_retries + 1):
                try:
                    result, error = writer(self._port, motor, address, value)
                except Exception as exc:
                    raise self._fail_disconnected(exc) from exc
                if result == self._sdk.COMM_SUCCESS:
                    if error & HARDWARE_ALERT_BIT:
                        raise self._hardware_error({motor})
                    if error:
                        raise DeviceError(
                            f"LEAP hand: motor {motor} rejected register {address} = {value}: "
                            f"{self._packet.getRxPacketError(error)}"
                        )
                    return
                if attempt < self.config.comm_retries:
                    self._pause_before_retry()
            raise DeviceTimeout(
                f"LEAP hand: motor {motor} did not acknowledge register {address} after "
                f"{self.config.comm_retries + 1} tries ({self._packet.getTxRxResult(result)})"
            )

    def _send_goal(self, joint_positions: np.ndarray) -> None:
        ticks = ticks_from_motor_rad(self.model.motor_from_joint(joint_positions))
        sync_write = self._sdk.GroupSyncWrite(self._port, self._packet, ADDR_GOAL_POSITION, GOAL_POSITION_BYTES)
        for motor, tick in zip(self.config.motor_ids, ticks):
            sync_write.addParam(motor, list(int(tick).to_bytes(GOAL_POSITION_BYTES, "little", signed=True)))
        with self._lock:
            try:
                result = sync_write.txPacket()
            except Exception as exc:
                raise self._fail_disconnected(exc) from exc
        if result != self._sdk.COMM_SUCCESS:
            raise DeviceError(f"LEAP hand: goal sync write failed ({self._packet.getTxRxResult(result)})")
        self.last_command_ticks = ticks

    # -- Hand interface ------------------------------------------------------------------------------------------------
    def read_state(self, timeout_s: float) -> HandState:
        if self._port is None:
            raise DeviceDisconnected("LEAP hand is not started or was closed")
        deadline = time.monotonic() + timeout_s
        with self._lock:
            attempt = 0
            while True:
                try:
                    result, replies = self._sync_read_state()
                except Exception as exc:
                    raise self._fail_disconnected(exc) from exc
                host = clock.now_ns()
                if result == self._sdk.COMM_SUCCESS:
                    break
                attempt += 1
                if attempt > self.config.comm_retries or time.monotonic() >= deadline:
                    raise DeviceTimeout(
                        f"LEAP hand: state read failed after {attempt} tries "
                        f"({self._packet.getTxRxResult(result)}); check the bus wiring"
                    )
                self._pause_before_retry()
            alerting = {motor for motor, (_, error) in replies.items() if error & HARDWARE_ALERT_BIT}
            if alerting:
                raise self._hardware_error(alerting)
            motor_position = np.empty(len(self.config.motor_ids))
            velocity = np.empty_like(motor_position)
            current = np.empty_like(motor_position)
            for joint, motor in enumerate(self.config.motor_ids):
                data, _ = replies[motor]
                current[joint] = _field(data, ADDR_PRESENT_CURRENT, 2) * CURRENT_A_PER_UNIT
                velocity[joint] = _field(data, ADDR_PRESENT_VELOCITY, 4) * VELOCITY_RAD_S_PER_UNIT
                motor_position[joint] = _field(data, ADDR_PRESENT_POSITION, 4) * RAD_PER_TICK
        return HandState(self.model.joint_from_motor(motor_position), velocity, current, host, host)

    def _sync_read_state(self) -> tuple[int, dict[int, tuple[list[int], int]]]:
        """One sync read of the state block: (result, {motor: (data, status error byte)})."""
        result = self._sync_read.txPacket()
        replies: dict[int, tuple[list[int], int]] = {}
        if result != self._sdk.COMM_SUCCESS:
            return result, replies
        for motor in self.config.motor_ids:
            data, result, error = self._packet.readRx(self._port, motor, STATE_BLOCK_LENGTH)
            if result != self._sdk.COMM_SUCCESS:
                return result, replies
            replies[motor] = (data, error)
        return result, replies

    def _hardware_error(self, motors: set[int]) -> DeviceError:
        """Name each servo's latched hardware error, switch torque off, and build the error to raise."""
        details = []
        for motor in sorted(motors):
            try:
                bits, result, _ = self._packet.read1ByteTxRx(self._port, motor, ADDR_HARDWARE_ERROR_STATUS)
            except Exception:  # noqa: BLE001 - the alert itself is the news; the detail is best effort
                bits, result = 0, None
            what = describe_hardware_error(bits) if result == self._sdk.COMM_SUCCESS else "status unreadable"
            details.append(f"motor {motor}: {what}")
        self._torque_off_quietly()
        return DeviceError(
            f"LEAP hand: hardware error ({'; '.join(details)}); torque is off. Remove the load or let the servo "
            "cool, check the supply, then power-cycle the hand (only a reboot clears the error) and restart"
        )

    def command(self, joint_positions: np.ndarray) -> np.ndarray:
        if self._port is None:
            raise DeviceDisconnected("LEAP hand is not started or was closed")
        q = require_finite(joint_positions, "LEAP hand joint target", (len(self.config.motor_ids),))
        target = self._limiter.limit(self.model.clamp(q), self._limiter_clock())
        self._send_goal(target)
        self._watchdog.kick()
        return target

    def _hold_position(self) -> None:
        """Watchdog action: the operator's commands stopped; stay where the fingers are now."""
        with self._lock:
            if self._port is None:
                return
            state = self.read_state(timeout_s=1.0)
            hold = self.model.clamp(state.position)
            self._send_goal(hold)
            self._limiter.reset(hold, self._limiter_clock())
            self.holds += 1
