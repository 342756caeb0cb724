"""A Dynamixel Protocol 2.0 bus of X-series servos on a pseudo-terminal, for driving dynamixel-sdk unchanged.

It decodes instruction packets (header FF FF FD 00, id, length, instruction, parameters, CRC-16 with byte stuffing),
answers PING, READ, WRITE and SYNC READ with status packets, applies WRITE and SYNC WRITE to a register file per
motor, and simulates motion: with torque on, the present position moves towards the goal at a bounded speed.
EEPROM registers (address < 64) refuse writes while torque is on, as the real servos do. Faults can be injected:
dropped replies (no status packet) and corrupted replies (a flipped CRC byte).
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

CONTROL_TABLE_SIZE = 256
ADDR_MODEL_NUMBER = 0
ADDR_FIRMWARE = 6
ADDR_ID = 7
ADDR_OPERATING_MODE = 11
EEPROM_END = 64
ADDR_TORQUE_ENABLE = 64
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
HOLDING_CURRENT_PER_TICK_ERROR = 2  # mA per tick of position error, a crude proportional load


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
        self.set(ADDR_OPERATING_MODE, 1, 3)  # factory default: position control
        self.set(ADDR_PRESENT_POSITION, 4, TICKS_CENTER)
        self.set(ADDR_GOAL_POSITION, 4, TICKS_CENTER)

    def get(self, address: int, size: int, signed: bool = False) -> int:
        return int.from_bytes(self.registers[address : address + size], "little", signed=signed)

    def set(self, address: int, size: int, value: int) -> None:
        self.registers[address : address + size] = (value % (1 << (8 * size))).to_bytes(size, "little")

    def simulate(self, now_s: float) -> None:
        dt = max(0.0, now_s - self.last_update_s)
        self.last_update_s = now_s
        present = self.get(ADDR_PRESENT_POSITION, 4, signed=True)
        if self.get(ADDR_TORQUE_ENABLE, 1):
            goal = self.get(ADDR_GOAL_POSITION, 4, signed=True)
            max_step = int(SPEED_TICKS_PER_S * dt) + 1
            step = max(-max_step, min(max_step, goal - present))
            present += step
            ticks_per_s = step / dt if dt > 0 else 0.0
            velocity_units = round(ticks_per_s / TICKS_PER_REV * 60.0 / VELOCITY_UNIT_RPM)
            current = (goal - present) * HOLDING_CURRENT_PER_TICK_ERROR
        else:
            velocity_units, current = 0, 0
        self.set(ADDR_PRESENT_POSITION, 4, present)
        self.set(ADDR_PRESENT_VELOCITY, 4, velocity_units)
        self.set(ADDR_PRESENT_CURRENT, 2, max(-32768, min(32767, current)))

    def write(self, address: int, data: bytes) -> int:
        """Returns the status error byte."""
        if address + len(data) > CONTROL_TABLE_SIZE:
            return ERR_ACCESS
        if address < EEPROM_END and self.get(ADDR_TORQUE_ENABLE, 1):
            return ERR_ACCESS  # EEPROM is locked while torque is on
        self.registers[address : address + len(data)] = data
        return 0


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
                    0,
                    motor.get(ADDR_MODEL_NUMBER, 2).to_bytes(2, "little") + bytes([motor.get(ADDR_FIRMWARE, 1)]),
                )
            )
        elif instruction == INST_READ and motor_id in self.motors:
            address, size = int.from_bytes(params[0:2], "little"), int.from_bytes(params[2:4], "little")
            with self._lock:
                data = bytes(self.motors[motor_id].registers[address : address + size])
            self._send(status_packet(motor_id, 0, data))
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
                    packet = status_packet(target, 0, data)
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
            self._send(status_packet(motor_id, ERR_INSTRUCTION))

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=2.0)
        self.link.close()
