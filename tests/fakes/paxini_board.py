"""Fake PaXini boards on pseudo-terminals, speaking the real wire formats.

`FakePaxiniGen1Board` streams first-generation 50-byte frames in board cycles (pulp/tip of group 0xEE, then of
0xFF). Its encoder is written here from the protocol facts (docs: TELEOP.md section 5, REAL-ROBO's PaXini stream),
not taken from the driver, so a test compares two independent readings of the same facts:

    [0] tag 0xCC tip / 0xAA pulp, [1] group 0xEE / 0xFF, [2] status 0x01 when good,
    [3:48] 15 x (fx int8, fy int8, fz uint8) at 0.1 N per count, [48:50] two bytes nobody interprets;
    raw taxels list the pad column by column (x = -4.7, 0, +4.7 mm; each column from y = 3.3 to 21.3 mm);
    the pulp pad's taxel k travels in raw slot PULP_REORDER[k].

Payload bytes, garbage and the trailer are drawn with a bias towards the tag and group bytes (0xCC, 0xAA, 0xEE,
0xFF), so a stream is full of false tag pairs. `plan_gen1_stream` lays out the whole stream beforehand: optional
leading garbage (a board plugged in mid-frame), mid-stream truncations followed by garbage, frames with a bad
status byte, and a final frame cut by the unplug. It redraws any cycle that would make the stream ambiguous to
every possible parser (no checksum: a false tag pair 50 bytes before a tag pair, or before a pause, is a
well-formed frame as far as the bytes go), so the ledger knows exactly which frames a correct host delivers and
rejects, whatever the read timing:

- delivered: the intact frames with status 0x01, bit-exact;
- malformed: every frame with a bad status byte, and every tag pair followed by status 0x01 in the bytes that are
  not an intact frame (each truncated frame's own tag; false ones only when `false_tags_with_good_status`);
- garbage: every other byte that is not part of an intact or bad-status frame.
"""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass, field

import numpy as np

from .pty_link import PtyLink

# ---- GEN1 wire facts, written out here rather than imported from the driver (see the module docstring) ------------
FRAME_BYTES = 50
TIP_TAG = 0xCC
PULP_TAG = 0xAA
GROUP_A = 0xEE
GROUP_B = 0xFF
STATUS_GOOD = 0x01
STATUS_BYTE_INDEX = 2
FIRST_FORCE_BYTE = 3
TAXELS = 15
TAXEL_ROWS_ALONG_FINGER = 5
TAXEL_COLUMNS_ACROSS_FINGER = 3
NEWTONS_PER_COUNT = 0.1
PULP_REORDER = (4, 13, 1, 2, 3, 12, 14, 7, 8, 0, 11, 6, 5, 9, 10)
TAG_BYTES = (TIP_TAG, PULP_TAG)
GROUP_BYTES = (GROUP_A, GROUP_B)
TAG_LIKE_BYTES = TAG_BYTES + GROUP_BYTES

CYCLE_ORDER = (("pulp", GROUP_A), ("tip", GROUP_A), ("pulp", GROUP_B), ("tip", GROUP_B))
ID_TAXEL_CYCLE = 0  # layout taxel whose normal force encodes the cycle number (counts, below 0xAA)
ID_TAXEL_PAD = 1  # layout taxel whose normal force encodes the pad (counts: 10 + 10 * pad slot)
CYCLE_ID_MODULUS = 161  # cycle ids 0..160 stay below 0xAA
TAG_LIKE_PROBABILITY = 0.3  # share of random bytes drawn from TAG_LIKE_BYTES: about one false tag pair per frame
MAX_REDRAWS = 10_000


def layout_taxel_of_raw_slot(segment: str) -> tuple[int, ...]:
    """For each of the 15 raw slots of a frame, the tactile_layout taxel (row-major, row along the finger) it carries.

    Built from the physical grid, one taxel at a time: raw (vendor) taxel v sits in column v // 5, row v % 5; the
    layout numbers taxels row * 3 + column; pulp frames carry vendor taxel v in slot PULP_REORDER[v].
    """
    table = [-1] * TAXELS
    for vendor in range(TAXELS):
        column, row = divmod(vendor, TAXEL_ROWS_ALONG_FINGER)
        layout = row * TAXEL_COLUMNS_ACROSS_FINGER + column
        slot = vendor if segment == "tip" else PULP_REORDER[vendor]
        table[slot] = layout
    assert sorted(table) == list(range(TAXELS)), table  # a permutation, or the fake itself is wrong
    return tuple(table)


def encode_reading(segment: str, group: int, counts: np.ndarray, status: int = STATUS_GOOD,
                   trailer: bytes = b"\x00\x00") -> bytes:
    """A 50-byte frame for integer force counts (15, 3) in layout order: shear -128..127, normal 0..255."""
    counts = np.asarray(counts, dtype=np.int64)
    if counts.shape != (TAXELS, 3):
        raise ValueError(f"a GEN1 reading has (15, 3) counts, got {counts.shape}")
    if counts[:, :2].min() < -128 or counts[:, :2].max() > 127 or counts[:, 2].min() < 0 or counts[:, 2].max() > 255:
        raise ValueError("GEN1 counts out of range: shear -128..127 (int8), normal 0..255 (uint8)")
    if len(trailer) != FRAME_BYTES - FIRST_FORCE_BYTE - 3 * TAXELS:
        raise ValueError(f"the GEN1 trailer has 2 bytes, got {len(trailer)}")
    frame = bytearray([TIP_TAG if segment == "tip" else PULP_TAG, group, status])
    for layout in layout_taxel_of_raw_slot(segment):
        fx, fy, fz = (int(v) for v in counts[layout])
        frame += bytes([fx & 0xFF, fy & 0xFF, fz])  # two's complement for the signed shear bytes
    return bytes(frame + trailer)


def biased_bytes(rng: np.random.Generator, count: int) -> bytes:
    """Random bytes, about 30 % of them tag or group bytes, so false tag pairs are common."""
    data = rng.integers(0, 256, size=count)
    tag_like = rng.random(count) < TAG_LIKE_PROBABILITY
    data[tag_like] = rng.choice(TAG_LIKE_BYTES, size=int(tag_like.sum()))
    return bytes(data.astype(np.uint8))


def tag_pair_positions(data: bytes | bytearray, start: int, end: int) -> list[int]:
    return [q for q in range(start, min(end, len(data) - 1)) if data[q] in TAG_BYTES and data[q + 1] in GROUP_BYTES]


@dataclass
class SentFrame:
    cycle: int
    segment: str
    group: int
    forces: np.ndarray  # (15, 3) newtons in layout order, exactly representable
    intact: bool  # complete with status 0x01: a correct host delivers it
    fault: str = ""  # "", "truncated", "truncated_final" or "bad_status"


@dataclass
class Gen1StreamPlan:
    cycles: int = 60
    rate_hz: float = 100.0
    leading_garbage: int = 37  # garbage bytes before the first frame (a board plugged in mid-frame)
    truncate_probability: float = 0.08
    garbage_after_truncation_max: int = 9
    bad_status_probability: float = 0.0  # complete frames whose status byte is not 0x01
    false_tags_with_good_status: bool = False  # false tag pairs outside intact frames may be followed by 0x01
    constant_readings: bool = False  # every cycle repeats the same reading per pad (a hand at rest); no cycle id
    unplug_after: bool = True  # unplug after the last cycle ...
    truncate_final_frame: bool = True  # ... in the middle of one more frame
    seed: int = 0


@dataclass
class Gen1Ledger:
    frames: list[SentFrame] = field(default_factory=list)
    truncated_midstream: int = 0
    truncated_final: int = 0
    bad_status: int = 0
    expected_malformed: int = 0
    expected_garbage_bytes: int = 0
    false_tags_outside_frames: int = 0  # false tag pairs the host had to scan past
    redraws: int = 0  # cycles redrawn because they would have been ambiguous


@dataclass
class _Layout:
    """The stream so far: bytes, the ranges outside complete frames, and where the board pauses."""

    data: bytearray = field(default_factory=bytearray)
    outside: list[tuple[int, int]] = field(default_factory=list)  # [start, end) not in an intact/bad-status frame
    pauses: list[int] = field(default_factory=list)  # stream offsets after which the board goes quiet


def _ambiguities(layout: _Layout, check_from: int, allow_good_status: bool, real_tags: set[int]) -> list[int]:
    """Tag pairs outside frames (at or after `check_from`) that some reading of the bytes would take as a frame."""
    data, pauses = layout.data, set(layout.pauses)
    bad = []
    for start, end in layout.outside:
        if end <= check_from:
            continue
        for q in tag_pair_positions(data, max(start, check_from), end):
            after = q + FRAME_BYTES
            looks_confirmed = (
                (after + 2 <= len(data) and data[after] in TAG_BYTES and data[after + 1] in GROUP_BYTES)
                or after in pauses  # the board goes quiet right after 50 bytes
                or (after + 1 in pauses and data[after] in TAG_BYTES)  # ... or after a lone tag byte
            )
            status_is_good = q + STATUS_BYTE_INDEX < len(data) and data[q + STATUS_BYTE_INDEX] == STATUS_GOOD
            if looks_confirmed or (status_is_good and not allow_good_status and q not in real_tags):
                bad.append(q)
    return bad


class _StreamBuilder:
    def __init__(self, plan: Gen1StreamPlan, pad_slot_base: int):
        self.plan = plan
        self.pad_slot_base = pad_slot_base
        self.rng = np.random.default_rng(plan.seed)
        self.layout = _Layout()
        self.ledger = Gen1Ledger()
        self.real_tags: set[int] = set()  # offsets of truncated frames' own tags
        self.chunks: list[bytes] = []
        self.rest_counts: dict[int, np.ndarray] = {}

    def counts_for(self, cycle: int, slot: int) -> np.ndarray:
        if self.plan.constant_readings:
            if slot not in self.rest_counts:
                self.rest_counts[slot] = self._random_counts(0, slot)
            return self.rest_counts[slot].copy()
        return self._random_counts(cycle, slot)

    def _random_counts(self, cycle: int, slot: int) -> np.ndarray:
        raw = np.frombuffer(biased_bytes(self.rng, 3 * TAXELS), dtype=np.uint8).reshape(TAXELS, 3)
        counts = raw.astype(np.int64)
        counts[:, :2] = np.where(counts[:, :2] >= 128, counts[:, :2] - 256, counts[:, :2])  # any byte is an int8
        counts[ID_TAXEL_CYCLE, 2] = cycle % CYCLE_ID_MODULUS
        counts[ID_TAXEL_PAD, 2] = 10 + 10 * (self.pad_slot_base + slot)
        return counts

    def _draw_chunk(self, cycle: int, lead: int, final_fragment: bool):
        """One chunk's bytes, its outside-frame ranges (relative), sent frames and truncated tag offsets."""
        plan, rng = self.plan, self.rng
        chunk = bytearray(biased_bytes(rng, lead))
        outside = [(0, lead)] if lead else []
        sent, tags, faults = [], [], {"truncated": 0, "bad_status": 0}
        slots = [CYCLE_ORDER[0]] if final_fragment else CYCLE_ORDER
        for slot, (segment, group) in enumerate(slots):
            counts = self.counts_for(cycle, slot)
            forces = counts * NEWTONS_PER_COUNT
            if final_fragment:  # the cable is pulled mid-frame
                frame = encode_reading(segment, group, counts, trailer=biased_bytes(rng, 2))
                length = int(rng.integers(STATUS_BYTE_INDEX + 1, FRAME_BYTES - 2))
                tags.append(len(chunk))
                outside.append((len(chunk), len(chunk) + length))
                chunk += frame[:length]
                sent.append(SentFrame(cycle, segment, group, forces, intact=False, fault="truncated_final"))
            elif rng.random() < plan.truncate_probability:
                frame = encode_reading(segment, group, counts, trailer=biased_bytes(rng, 2))
                length = int(rng.integers(STATUS_BYTE_INDEX + 1, FRAME_BYTES - plan.garbage_after_truncation_max))
                garbage = int(rng.integers(0, plan.garbage_after_truncation_max + 1))
                tags.append(len(chunk))
                outside.append((len(chunk), len(chunk) + length + garbage))
                chunk += frame[:length] + biased_bytes(rng, garbage)
                faults["truncated"] += 1
                sent.append(SentFrame(cycle, segment, group, forces, intact=False, fault="truncated"))
            elif rng.random() < plan.bad_status_probability:
                status = int(rng.choice([0x00, 0x02, 0x80, 0xFF]))
                chunk += encode_reading(segment, group, counts, status=status, trailer=biased_bytes(rng, 2))
                faults["bad_status"] += 1
                sent.append(SentFrame(cycle, segment, group, forces, intact=False, fault="bad_status"))
            else:
                chunk += encode_reading(segment, group, counts, trailer=biased_bytes(rng, 2))
                sent.append(SentFrame(cycle, segment, group, forces, intact=True))
        return bytes(chunk), outside, sent, tags, faults

    def add_chunk(self, cycle: int, lead: int = 0, final_fragment: bool = False) -> None:
        layout, base = self.layout, len(self.layout.data)
        for attempt in range(MAX_REDRAWS):
            chunk, outside, sent, tags, faults = self._draw_chunk(cycle, lead, final_fragment)
            trial = _Layout(layout.data + chunk, layout.outside + [(base + a, base + b) for a, b in outside],
                            layout.pauses + [base + len(chunk)])
            real_tags = self.real_tags | {base + t for t in tags}
            # Tag pairs within 52 bytes before the old end were waiting for these bytes; check them again.
            if not _ambiguities(trial, max(0, base - FRAME_BYTES - 2), self.plan.false_tags_with_good_status,
                                real_tags):
                break
            self.ledger.redraws += 1
        else:
            raise RuntimeError(f"fake PaXini board: no unambiguous draw for cycle {cycle} in {MAX_REDRAWS} tries")
        self.layout, self.real_tags = trial, real_tags
        self.chunks.append(chunk)
        ledger = self.ledger
        ledger.frames += sent
        ledger.truncated_midstream += faults["truncated"]
        ledger.bad_status += faults["bad_status"]
        ledger.truncated_final += int(final_fragment)

    def finish(self) -> tuple[list[bytes], Gen1Ledger]:
        data, ledger = self.layout.data, self.ledger
        good_status_tags = 0
        outside_bytes = 0
        for start, end in self.layout.outside:
            outside_bytes += end - start
            for q in tag_pair_positions(data, start, end):
                if q + STATUS_BYTE_INDEX < len(data) and data[q + STATUS_BYTE_INDEX] == STATUS_GOOD:
                    good_status_tags += 1
                if q not in self.real_tags:
                    ledger.false_tags_outside_frames += 1
        ledger.expected_malformed = ledger.bad_status + good_status_tags
        ledger.expected_garbage_bytes = outside_bytes - good_status_tags  # a rejected frame's tag byte is the frame
        return self.chunks, ledger


def plan_gen1_stream(plan: Gen1StreamPlan, pad_slot_base: int = 0) -> tuple[list[bytes], Gen1Ledger]:
    """The chunks a board writes (one per cycle; the board pauses after each) and what a correct host makes of them.

    The leading garbage rides with the first cycle; the final fragment, if any, is the last chunk.
    """
    builder = _StreamBuilder(plan, pad_slot_base)
    for cycle in range(plan.cycles):
        builder.add_chunk(cycle, lead=plan.leading_garbage if cycle == 0 else 0)
    if plan.truncate_final_frame:
        builder.add_chunk(plan.cycles, final_fragment=True)
    return builder.finish()


class FakePaxiniGen1Board:
    def __init__(self, pad_slot_base: int = 0):
        self.link = PtyLink()
        self.path = self.link.path
        self.pad_slot_base = pad_slot_base
        self.ledger = Gen1Ledger()
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()

    def stream(self, plan: Gen1StreamPlan) -> None:
        try:
            self._stream(plan)
        except (TimeoutError, OSError):
            pass  # the driver went away; a real board would keep sending into the void

    def _stream(self, plan: Gen1StreamPlan) -> None:
        chunks, self.ledger = plan_gen1_stream(plan, self.pad_slot_base)
        period = 1.0 / plan.rate_hz
        next_time = time.monotonic()
        for chunk in chunks:
            if self._stop.is_set():
                return
            self.link.write(chunk)
            next_time += period
            time.sleep(max(0.0, next_time - time.monotonic()))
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
