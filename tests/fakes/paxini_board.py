"""Fake PaXini boards on pseudo-terminals, speaking the real wire formats.

`FakePaxiniGen1Board` streams first-generation 50-byte frames in board cycles (pulp/tip of group 0xEE, then of
0xFF), optionally with leading garbage, truncated frames followed by garbage, and an unplug after the last cycle.
It records what it sent so a test can tell exactly which frames a correct parser must deliver and reject:
payload bytes and garbage never contain a frame tag byte (0xCC/0xAA), and a truncated frame plus its garbage is
always shorter than a frame, so every truncation is detectable from the byte stream alone, whatever the timing.

`FakePaxiniGen3Board` answers the High-Speed Communication Board's register protocol the way paxini-sdk expects
(version, active-module bitmap, data type, point counts, auto-push on/off, calibration) and auto-pushes frames.
"""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass, field

import numpy as np

from adaptac_collect.devices.paxini import (
    FRAME_LENGTH,
    GROUP_EE,
    GROUP_FF,
    STATUS_OFFSET,
    TAG_PULP,
    TAG_TIP,
    encode_gen1_frame,
)
from retarget.tactile_layout import FORCE_AXES, TAXELS_PER_PAD

from .pty_link import PtyLink

CYCLE_ORDER = (("pulp", GROUP_EE), ("tip", GROUP_EE), ("pulp", GROUP_FF), ("tip", GROUP_FF))
SHEAR_COUNT_LIMIT = 50  # counts -50..50 encode to bytes 0..50 and 206..255: never a tag byte
NORMAL_COUNT_LIMIT = 160  # 0..160 stays below 0xAA
FORBIDDEN_BYTES = (TAG_TIP, TAG_PULP)
ID_TAXEL_CYCLE = 0  # taxel whose normal force encodes the cycle number (counts)
ID_TAXEL_PAD = 1  # taxel whose normal force encodes the pad (counts: 10 + 10 * pad slot)


def tag_free_bytes(rng: np.random.Generator, count: int) -> bytes:
    data = rng.integers(0, 256, size=count, dtype=np.int64)
    data[np.isin(data, FORBIDDEN_BYTES)] = 0x55
    return bytes(data.astype(np.uint8))


@dataclass
class SentFrame:
    cycle: int
    segment: str
    group: int
    forces: np.ndarray  # (15, 3) newtons in layout order, exactly representable
    intact: bool


@dataclass
class Gen1StreamPlan:
    cycles: int = 60
    rate_hz: float = 100.0
    leading_garbage: int = 37  # garbage bytes before the first frame (a board plugged in mid-frame)
    truncate_probability: float = 0.08
    garbage_after_truncation_max: int = 9
    unplug_after: bool = True  # unplug after the last cycle ...
    truncate_final_frame: bool = True  # ... in the middle of one more frame
    seed: int = 0


@dataclass
class Gen1Ledger:
    frames: list[SentFrame] = field(default_factory=list)
    truncated_midstream: int = 0
    truncated_final: int = 0
    expected_garbage_bytes: int = 0


class FakePaxiniGen1Board:
    def __init__(self, pad_slot_base: int = 0):
        self.link = PtyLink()
        self.path = self.link.path
        self.pad_slot_base = pad_slot_base
        self.ledger = Gen1Ledger()
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()

    def forces_for(self, rng: np.random.Generator, cycle: int, slot: int) -> np.ndarray:
        counts = np.empty((TAXELS_PER_PAD, FORCE_AXES), dtype=np.int64)
        counts[:, :2] = rng.integers(-SHEAR_COUNT_LIMIT, SHEAR_COUNT_LIMIT + 1, size=(TAXELS_PER_PAD, 2))
        counts[:, 2] = rng.integers(0, NORMAL_COUNT_LIMIT + 1, size=TAXELS_PER_PAD)
        counts[ID_TAXEL_CYCLE, 2] = cycle % (NORMAL_COUNT_LIMIT + 1)
        counts[ID_TAXEL_PAD, 2] = 10 + 10 * (self.pad_slot_base + slot)
        return counts * 0.1

    def stream(self, plan: Gen1StreamPlan) -> None:
        try:
            self._stream(plan)
        except (TimeoutError, OSError):
            pass  # the driver went away; a real board would keep sending into the void

    def _stream(self, plan: Gen1StreamPlan) -> None:
        rng = np.random.default_rng(plan.seed)
        ledger = self.ledger
        period = 1.0 / plan.rate_hz
        self.link.write(tag_free_bytes(rng, plan.leading_garbage))
        ledger.expected_garbage_bytes += plan.leading_garbage
        next_time = time.monotonic()
        for cycle in range(plan.cycles):
            if self._stop.is_set():
                return
            chunk = bytearray()
            for slot, (segment, group) in enumerate(CYCLE_ORDER):
                forces = self.forces_for(rng, cycle, slot)
                frame = encode_gen1_frame(segment, group, forces)
                if rng.random() < plan.truncate_probability:
                    length = int(rng.integers(STATUS_OFFSET + 1, FRAME_LENGTH - plan.garbage_after_truncation_max))
                    garbage = int(rng.integers(0, plan.garbage_after_truncation_max + 1))
                    chunk += frame[:length] + tag_free_bytes(rng, garbage)
                    ledger.truncated_midstream += 1
                    ledger.expected_garbage_bytes += (length - 1) + garbage  # the tag byte counts as the frame
                    ledger.frames.append(SentFrame(cycle, segment, group, forces, intact=False))
                else:
                    chunk += frame
                    ledger.frames.append(SentFrame(cycle, segment, group, forces, intact=True))
            self.link.write(bytes(chunk))
            next_time += period
            time.sleep(max(0.0, next_time - time.monotonic()))
        if plan.truncate_final_frame:
            segment, group = CYCLE_ORDER[0]
            forces = self.forces_for(rng, plan.cycles, 0)
            self.link.write(encode_gen1_frame(segment, group, forces)[: FRAME_LENGTH // 2])
            ledger.truncated_final += 1
            ledger.frames.append(SentFrame(plan.cycles, segment, group, forces, intact=False))
        if plan.unplug_after:
            self.link.wait_drained()  # the bytes reached the host before the cable was pulled
            time.sleep(0.05)
            self.link.close()

    def start(self, plan: Gen1StreamPlan) -> None:
        self._thread = threading.Thread(target=self.stream, args=(plan,), daemon=True)
        self._thread.start()

    def join(self, timeout_s: float = 30.0) -> None:
        if self._thread is not None:
            self._thread.join(timeout_s)

    def stop(self) -> None:
        self._stop.set()
        self.join()

    def close(self) -> None:
        self.stop()
        self.link.close()


# ---- GEN3 High-Speed Communication Board -----------------------------------------------------------------------------
def _lrc(data: bytes) -> int:
    return (-sum(data)) & 0xFF


REQUEST_HEAD = b"\x55\xaa"
RESPONSE_HEAD = b"\xaa\x55"
AUTO_PUSH_HEAD = b"\xaa\x56"
FUNC_READ = 0x03
FUNC_WRITE = 0x10
FUNC_CALIBRATE = 0x17
REG_VERSION = 0x0000
REG_ACTIVE_BITMAP = 0x0010
REG_DATA_TYPE = 0x0016
REG_AUTO_PUSH = 0x0017
REG_POINT_COUNTS = 0x0030
MODULE_SLOTS = 28


class FakePaxiniGen3Board:
    """`modules`: module index -> number of distributed points (0 = resultant only)."""

    VERSION = b"FAKE-HS-02.22\x00\x00"

    def __init__(self, modules: dict[int, int], point_forces: dict[int, np.ndarray], rate_hz: float = 90.0):
        self.link = PtyLink()
        self.path = self.link.path
        self.modules = dict(sorted(modules.items()))
        self.point_forces = point_forces  # module -> (n, 3) int counts (fx, fy signed, fz unsigned)
        self.period = 1.0 / rate_hz
        self.streaming = threading.Event()
        self.calibrations = 0
        self.frames_pushed = 0
        self.corrupt_every = 0  # every n-th pushed frame gets a wrong LRC
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._serve, daemon=True)
        self._thread.start()

    def _registers(self, addr: int, length: int) -> bytes:
        if addr == REG_VERSION:
            data = self.VERSION
        elif addr == REG_ACTIVE_BITMAP:
            bits = 0
            for module in self.modules:
                bits |= 1 << module
            data = bits.to_bytes(4, "little")
        elif addr == REG_DATA_TYPE:
            data = b"\x03"  # resultant + distributed
        elif addr == REG_POINT_COUNTS:
            data = b"".join(self.modules.get(m, 0).to_bytes(2, "little") for m in range(MODULE_SLOTS))
        else:
            data = bytes(length)
        return data[:length].ljust(length, b"\x00")

    def _respond(self, func: int, addr: int, data: bytes) -> None:
        body = RESPONSE_HEAD + bytes([0, func]) + addr.to_bytes(2, "little") + len(data).to_bytes(2, "little") + data
        self.link.write(body + bytes([_lrc(body)]))

    def _auto_push_frame(self, valid: bytes, error_code: int = 0) -> bytes:
        body = AUTO_PUSH_HEAD + b"\x00" + (len(valid) + 1).to_bytes(2, "little") + bytes([error_code]) + valid
        return body + bytes([_lrc(body)])

    def payload(self) -> bytes:
        out = bytearray()
        for module, count in self.modules.items():
            forces = self.point_forces.get(module, np.zeros((count, 3), dtype=np.int64))
            resultant = forces.sum(axis=0) if count else np.zeros(3, dtype=np.int64)
            for value in resultant:
                out += int(np.clip(value, -128, 255) % 256).to_bytes(1, "little") + b"\x00"
            for fx, fy, fz in forces:
                out += bytes([int(fx) % 256, int(fy) % 256, int(fz) % 256])
        return bytes(out)

    def _handle(self, request: bytes) -> None:
        func = request[3]
        addr = int.from_bytes(request[4:6], "little")
        length = int.from_bytes(request[6:8], "little")
        data = request[8 : 8 + (length if func != FUNC_READ else 0)]
        if func == FUNC_READ:
            self._respond(FUNC_READ, addr, self._registers(addr, length))
        elif func == FUNC_WRITE and addr == REG_AUTO_PUSH:
            if data[:1] == b"\x01":
                self.link.write(self._auto_push_frame(b""))  # acknowledgement in auto-push framing
                self.streaming.set()
            else:
                self.streaming.clear()
        elif func == FUNC_WRITE:
            self._respond(FUNC_WRITE, addr, b"\x00")
        elif func == FUNC_CALIBRATE:
            self.calibrations += 1
            self._respond(FUNC_CALIBRATE, addr, b"\x00")

    def _serve(self) -> None:
        buffer = bytearray()
        next_push = time.monotonic()
        while not self._stop.is_set() and not self.link.closed:
            buffer += self.link.read(timeout_s=0.002)
            while True:
                start = buffer.find(REQUEST_HEAD)
                if start < 0 or len(buffer) - start < 9:
                    break
                func = buffer[start + 3]
                length = int.from_bytes(buffer[start + 6 : start + 8], "little")
                total = 9 + (0 if func == FUNC_READ else length)
                if len(buffer) - start < total:
                    break
                request = bytes(buffer[start : start + total])
                del buffer[: start + total]
                if _lrc(request[:-1]) == request[-1]:
                    self._handle(request)
            if self.streaming.is_set() and time.monotonic() >= next_push:
                frame = bytearray(self._auto_push_frame(self.payload()))
                self.frames_pushed += 1
                if self.corrupt_every and self.frames_pushed % self.corrupt_every == 0:
                    frame[-1] ^= 0xFF
                try:
                    self.link.write(bytes(frame))
                except OSError:
                    return
                next_push = time.monotonic() + self.period

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=2.0)
        self.link.close()
