"""A Dynamixel Protocol 2.0 bus of X-series servos on a pseudo-terminal, for driving dynamixel-sdk unchanged.

It decodes instruction packets (header FF FF FD 00, id, length, instruction, parameters, CRC-16 with byte stuffing),
answers PING, READ, WRITE and SYNC READ with status packets, applies WRITE and SYNC WRITE to a register file per
motor, and simulates motion. The register facts are the X-series control table (TELEOP.md section 5 for the LEAP
ones): operating mode 11, current limit 38, torque enable 64, hardware error status 70, position D/I/P gains
80/82/84, goal current 102, goal position 116, present current/velocity/position 126/128/132.

Motion: with torque on, a servo pulls towards its goal with a current of kP/128 mA per tick of position error,
clipped to the Goal Current in current-based position mode (5) or to the Current Limit in position mode (3); any
other mode, a zero kP or a zero current limit exerts no torque and the servo stays put. A servo with torque moves
at a bounded speed and reports that current; a blocked finger (`hold_fingers_at`) does not move and reports the
clipped current, the way a finger pressing on an object saturates at its current limit. kI and kD are stored and
read back but do not shape the motion.

EEPROM registers (address < 64) refuse writes while torque is on, as the real servos do. Faults can be injected:
dropped replies (no status packet), corrupted replies (a flipped CRC byte), and a hardware error
(`inject_hardware_error`): the servo sets Hardware Error Status, switches its torque off and refuses to switch it on
again, and every status packet it sends carries the Alert bit (0x80) of the error byte until it is rebooted.
"""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass, field

from .pty_link import PtyLink

HEADER = bytes([0xFF, 0xFF, 0xFD, 0x00])
BROADCAST_ID = 0xFE
INST_PING = 0x01
INST_READ = 0x02
INST_WRITE = 0x03
INST_STATUS = 0x55
INST_SYNC_READ = 0x82
INST_SYNC_WRITE = 0x83
ERR_INSTRUCTION = 0x02
ERR_CRC = 0x03
ERR_ACCESS = 0x07
ERR_ALERT = 0x80  # status error byte bit 7: look at Hardware Error Status

CONTROL_TABLE_SIZE = 256
ADDR_MODEL_NUMBER = 0
ADDR_FIRMWARE = 6
ADDR_ID = 7
ADDR_OPERATING_MODE = 11
ADDR_CURRENT_LIMIT = 38
EEPROM_END = 64
ADDR_TORQUE_ENABLE = 64
ADDR_HARDWARE_ERROR_STATUS = 70
ADDR_POSITION_D_GAIN = 80
ADDR_POSITION_I_GAIN = 82
ADDR_POSITION_P_GAIN = 84
ADDR_GOAL_CURRENT = 102
ADDR_GOAL_POSITION = 116
ADDR_PRESENT_CURRENT = 126
ADDR_PRESENT_VELOCITY = 128
ADDR_PRESENT_POSITION = 132
XC330_M288_MODEL = 1240
FIRMWARE_VERSION = 52
TICKS_CENTER = 2048  # pi rad: the LEAP "flat" pose
SPEED_TICKS_PER_S = 3000.0
VELOCITY_UNIT_RPM = 0.229
TICKS_PER_REV = 4096
POSITION_MODE = 3
CURRENT_BASED_POSITION_MODE = 5
FACTORY_P_GAIN = 800
FACTORY_CURRENT_LIMIT_MA = 1750
KP_SCALE = 128  # kP / 128 mA of current per tick of position error
HW_ERROR_INPUT_VOLTAGE = 0x01
HW_ERROR_OVERHEATING = 0x04
HW_ERROR_ENCODER = 0x08
HW_ERROR_ELECTRICAL_SHOCK = 0x10
HW_ERROR_OVERLOAD = 0x20


def crc16(data: bytes) -> int:
    """Dynamixel Protocol 2.0 CRC: CRC-16 with polynomial 0x8005, initial 0, no reflection."""
    crc = 0
    for byte in data:
        crc ^= byte << 8
        for _ in range(8):
            crc = ((crc << 1) ^ 0x8005) if crc & 0x8000 else (crc << 1)
            crc &= 0xFFFF
    return crc


def stuff(body: bytes) -> bytes:
    """Insert 0xFD after every FF FF FD in instruction+parameters (the header is not part of `body`)."""
    out = bytearray()
    for byte in body:
        out.append(byte)
        if len(out) >= 3 and out[-3:] == b"\xff\xff\xfd":
            out.append(0xFD)
    return bytes(out)


def unstuff(body: bytes) -> bytes:
    out = bytearray()
    i = 0
    while i < len(body):
        out.append(body[i])
        if len(out) >= 3 and out[-3:] == b"\xff\xff\xfd" and i + 1 < len(body) and body[i + 1] == 0xFD:
            i += 1  # drop the stuffing byte
        i += 1
    return bytes(out)


def status_packet(motor_id: int, error: int, params: bytes = b"") -> bytes:
    body = stuff(bytes([INST_STATUS, error]) + params)
    length = len(body) + 2
    packet = HEADER + bytes([motor_id, length & 0xFF, length >> 8]) + body
    crc = crc16(packet)
    return packet + bytes([crc & 0xFF, crc >> 8])


def instruction_packet(motor_id: int, instruction: int, params: bytes = b"") -> bytes:
    body = stuff(bytes([instruction]) + params)
    length = len(body) + 2
    packet = HEADER + bytes([motor_id, length & 0xFF, length >> 8]) + body
    crc = crc16(packet)
    return packet + bytes([crc & 0xFF, crc >> 8])


@dataclass
class Motor:
    motor_id: int
    registers: bytearray = field(default_factory=lambda: bytearray(CONTROL_TABLE_SIZE))
    last_update_s: float = field(default_factory=time.monotonic)

    def __post_init__(self):
        self.set(ADDR_MODEL_NUMBER, 2, XC330_M288_MODEL)
        self.set(ADDR_FIRMWARE, 1, FIRMWARE_VERSION)
        self.set(ADDR_ID, 1, self.motor_id)
        self.set(ADDR_OPERATING_MODE, 1, POSITION_MODE)  # factory default: position control
        self.set(ADDR_CURRENT_LIMIT, 2, FACTORY_CURRENT_LIMIT_MA)
        self.set(ADDR_POSITION_P_GAIN, 2, FACTORY_P_GAIN)
        self.set(ADDR_GOAL_CURRENT, 2, FACTORY_CURRENT_LIMIT_MA)
        self.set(ADDR_PRESENT_POSITION, 4, TICKS_CENTER)
        self.set(ADDR_GOAL_POSITION, 4, TICKS_CENTER)
        self.blocked = False  # an obstacle holds the finger: it cannot move, whatever the current

    @property
    def alert(self) -> int:
        """The Alert bit every status packet carries while a hardware error is latched."""
        return ERR_ALERT if self.get(ADDR_HARDWARE_ERROR_STATUS, 1) else 0

    def current_limit_ma(self) -> int:
        mode = self.get(ADDR_OPERATING_MODE, 1)
        if mode == CURRENT_BASED_POSITION_MODE:
            return min(self.get(ADDR_GOAL_CURRENT, 2), self.get(ADDR_CURRENT_LIMIT, 2))
        if mode == POSITION_MODE:
            return self.get(ADDR_CURRENT_LIMIT, 2)
        return 0  # current, velocity, PWM... modes: not modelled, no torque towards a goal position

    def get(self, address: int, size: int, signed: bool = False) -> int:
        return int.from_bytes(self.registers[address : address + size], "little", signed=signed)

    def set(self, address: int, size: int, value: int) -> None:
        self.registers[address : address + size] = (value % (1 << (8 * size))).to_bytes(size, "little")

    def simulate(self, now_s: float) -> None:
        dt = max(0.0, now_s - self.last_update_s)
        self.last_update_s = now_s
        present = self.get(ADDR_PRESENT_POSITION, 4, signed=True)
        velocity_units, current = 0, 0
        if self.get(ADDR_TORQUE_ENABLE, 1):
            goal = self.get(ADDR_GOAL_POSITION, 4, signed=True)
            limit = self.current_limit_ma()
            demand = self.get(ADDR_POSITION_P_GAIN, 2) * (goal - present) / KP_SCALE
            current = int(round(max(-limit, min(limit, demand))))
            if current != 0 and not self.blocked:
                max_step = int(SPEED_TICKS_PER_S * dt) + 1
                step = max(-max_step, min(max_step, goal - present))
                present += step
                ticks_per_s = step / dt if dt > 0 else 0.0
                velocity_units = round(ticks_per_s / TICKS_PER_REV * 60.0 / VELOCITY_UNIT_RPM)
                if present == goal:
                    current = 0
        self.set(ADDR_PRESENT_POSITION, 4, present)
        self.set(ADDR_PRESENT_VELOCITY, 4, velocity_units)
        self.set(ADDR_PRESENT_CURRENT, 2, max(-32768, min(32767, current)))

    def write(self, address: int, data: bytes) -> int:
        """Returns the status error byte."""
        if address + len(data) > CONTROL_TABLE_SIZE:
            return ERR_ACCESS | self.alert
        if address < EEPROM_END and self.get(ADDR_TORQUE_ENABLE, 1):
            return ERR_ACCESS | self.alert  # EEPROM is locked while torque is on
        if self.alert and address <= ADDR_TORQUE_ENABLE < address + len(data) and data[ADDR_TORQUE_ENABLE - address]:
            return ERR_ACCESS | self.alert  # a latched hardware error keeps the torque off until a reboot
        self.registers[address : address + len(data)] = data
        return self.alert

    def latch_hardware_error(self, bits: int) -> None:
        self.set(ADDR_HARDWARE_ERROR_STATUS, 1, bits)
        self.set(ADDR_TORQUE_ENABLE, 1, 0)  # shutdown: the servo lets go


class FakeDynamixelBus:
    """`motors` answer on the pty at `path`; `log` keeps every decoded instruction (id, instruction, params)."""

    def __init__(self, motor_ids=range(16)):
        self.link = PtyLink()
        self.path = self.link.path
        self.motors = {i: Motor(i) for i in motor_ids}
        self.log: list[tuple[int, int, bytes]] = []
        self.bad_crc_received = 0
        self._drop = 0
        self._corrupt = 0
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._serve, name="fake-dynamixel-bus", daemon=True)
        self._thread.start()

    # -- fault injection -----------------------------------------------------------------------------------------------
    def drop_replies(self, count: int) -> None:
        """The next `count` status packets are never sent (a servo that did not answer)."""
        with self._lock:
            self._drop += count

    def corrupt_replies(self, count: int) -> None:
        """The next `count` status packets go out with a wrong CRC."""
        with self._lock:
            self._corrupt += count

    def clear_faults(self) -> None:
        with self._lock:
            self._drop = 0
            self._corrupt = 0

    def inject_hardware_error(self, motor_id: int, bits: int = HW_ERROR_OVERLOAD) -> None:
        """The servo latches a hardware error (e.g. overload): torque off, Alert bit on every reply from now on."""
        with self._lock:
            self.motors[motor_id].latch_hardware_error(bits)

    def hold_fingers_at(self, ticks_by_motor: dict[int, int]) -> None:
        """Someone holds these fingers at these positions: they stay there, pulling at their current limit."""
        with self._lock:
            now = time.monotonic()
            for motor_id, ticks in ticks_by_motor.items():
                motor = self.motors[motor_id]
                motor.simulate(now)
                motor.set(ADDR_PRESENT_POSITION, 4, ticks)
                motor.blocked = True

    def release_fingers(self) -> None:
        with self._lock:
            for motor in self.motors.values():
                motor.blocked = False

    def register(self, motor_id: int, address: int, size: int, signed: bool = False) -> int:
        with self._lock:
            return self.motors[motor_id].get(address, size, signed)

    def set_register(self, motor_id: int, address: int, size: int, value: int) -> None:
        with self._lock:
            self.motors[motor_id].set(address, size, value)

    def instructions(self, instruction: int) -> list[tuple[int, bytes]]:
        with self._lock:
            return [(i, p) for i, inst, p in self.log if inst == instruction]

    # -- serving -------------------------------------------------------------------------------------------------------
    def _send(self, packet: bytes) -> None:
        with self._lock:
            if self._drop:
                self._drop -= 1
                return
            if self._corrupt:
                self._corrupt -= 1
                packet = packet[:-1] + bytes([packet[-1] ^ 0x5A])
        self.link.write(packet)

    def _serve(self) -> None:
        buffer = bytearray()
        while not self._stop.is_set() and not self.link.closed:
            buffer += self.link.read(timeout_s=0.005)
            while True:
                start = buffer.find(HEADER)
                if start < 0:
                    del buffer[: max(0, len(buffer) - 3)]
                    break
                if len(buffer) - start < 7:
                    del buffer[:start]
                    break
                length = buffer[start + 5] | (buffer[start + 6] << 8)
                total = 7 + length
                if len(buffer) - start < total:
                    del buffer[:start]
                    break
                packet = bytes(buffer[start : start + total])
                del buffer[: start + total]
                self._handle(packet)

    def _handle(self, packet: bytes) -> None:
        if crc16(packet[:-2]) != (packet[-2] | (packet[-1] << 8)):
            self.bad_crc_received += 1
            return
        motor_id = packet[4]
        body = unstuff(packet[7:-2])
        instruction, params = body[0], body[1:]
        now = time.monotonic()
        with self._lock:
            self.log.append((motor_id, instruction, params))
            for motor in self.motors.values():
                motor.simulate(now)
        if instruction == INST_PING and motor_id in self.motors:
            motor = self.motors[motor_id]
            self._send(
                status_packet(
                    motor_id,
                    motor.alert,
                    motor.get(ADDR_MODEL_NUMBER, 2).to_bytes(2, "little") + bytes([motor.get(ADDR_FIRMWARE, 1)]),
                )
            )
        elif instruction == INST_READ and motor_id in self.motors:
            address, size = int.from_bytes(params[0:2], "little"), int.from_bytes(params[2:4], "little")
            with self._lock:
                motor = self.motors[motor_id]
                data = bytes(motor.registers[address : address + size])
            self._send(status_packet(motor_id, motor.alert, data))
        elif instruction == INST_WRITE and motor_id in self.motors:
            address = int.from_bytes(params[0:2], "little")
            with self._lock:
                error = self.motors[motor_id].write(address, params[2:])
            self._send(status_packet(motor_id, error))
        elif instruction == INST_SYNC_READ and motor_id == BROADCAST_ID:
            address, size = int.from_bytes(params[0:2], "little"), int.from_bytes(params[2:4], "little")
            replies = bytearray()
            for target in params[4:]:
                if target not in self.motors:
                    continue
                with self._lock:
                    data = bytes(self.motors[target].registers[address : address + size])
                    dropped = self._drop > 0
                    if dropped:
                        self._drop -= 1
                        continue
                    packet = status_packet(target, self.motors[target].alert, data)
                    if self._corrupt:
                        self._corrupt -= 1
                        packet = packet[:-1] + bytes([packet[-1] ^ 0x5A])
                replies += packet
            self.link.write(bytes(replies))
        elif instruction == INST_SYNC_WRITE and motor_id == BROADCAST_ID:
            address, size = int.from_bytes(params[0:2], "little"), int.from_bytes(params[2:4], "little")
            entries = params[4:]
            with self._lock:
                for offset in range(0, len(entries) - size, size + 1):
                    target = entries[offset]
                    if target in self.motors:
                        self.motors[target].write(address, entries[offset + 1 : offset + 1 + size])
        elif motor_id != BROADCAST_ID and motor_id in self.motors:
            self._send(status_packet(motor_id, ERR_INSTRUCTION | self.motors[motor_id].alert))

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=2.0)
        self.link.close()
