"""The first-generation PaXini 3x5 wire format: frame layout, taxel reorder, and the streaming frame parser.

Each pad reading is a 50-byte frame:

    [0]   segment tag: 0xCC tip, 0xAA pulp
    [1]   group byte: 0xEE or 0xFF (which of the board's two fingers; see `PaxiniGen1PortConfig`)
    [2]   status, 0x01 when the reading is good
    [3:48] 15 taxels x (fx, fy, fz): fx, fy int8, fz uint8, 0.1 N per count
    [48:50] two trailing bytes (not interpreted; the public reference code ignores them too)

Pulp taxels arrive permuted: taxel k of the pulp pad is raw taxel `PULP_TAXEL_ORDER[k]`. After that both pads list
taxels column by column (x = -4.7, 0, +4.7 mm, each from the proximal row y = 3.3 mm to the distal row 21.3 mm);
`VENDOR_TO_LAYOUT` reorders them into `tactile_layout`'s row-major grid.

The frame carries no checksum and its payload may contain the tag bytes, so the parser (`Gen1StreamParser`) only
trusts a frame whose end is confirmed: the next frame's tag pair must follow it directly, or the stream must pause
(a read that returns nothing for `idle_gap_s`) or close right after it. A frame that runs into other bytes is
rejected and counted as malformed: it may be truncated and padded by whatever followed, and without a checksum it
cannot be told apart. After a rejection the parser rescans from the byte after the rejected tag, so a truncated
frame (or a tag pair that was only payload) costs only itself. Frames whose status byte is not 0x01 are counted as
malformed too.
"""

from __future__ import annotations

import re
from dataclasses import dataclass

import numpy as np

from retarget.tactile_layout import FORCE_AXES, TAXEL_COLS, TAXEL_ROWS, TAXELS_PER_PAD

FRAME_LENGTH = 50
TAG_TIP = 0xCC
TAG_PULP = 0xAA
GROUP_EE = 0xEE
GROUP_FF = 0xFF
STATUS_OK = 0x01
STATUS_OFFSET = 2
PAYLOAD_OFFSET = 3
PAYLOAD_LENGTH = TAXELS_PER_PAD * FORCE_AXES  # 45
FORCE_NEWTONS_PER_COUNT = 0.1
SEGMENT_BY_TAG = {TAG_TIP: "tip", TAG_PULP: "pulp"}
PULP_TAXEL_ORDER = (4, 13, 1, 2, 3, 12, 14, 7, 8, 0, 11, 6, 5, 9, 10)
# vendor taxel index = column * rows + row; layout index = row * columns + column
VENDOR_TO_LAYOUT = tuple(col * TAXEL_ROWS + row for row in range(TAXEL_ROWS) for col in range(TAXEL_COLS))
_TAG_PAIR = re.compile(rb"[\xcc\xaa][\xee\xff]")


def decode_gen1_payload(payload: bytes, segment: str) -> np.ndarray:
    """(15, 3) float32 newtons in `tactile_layout` taxel order from the 45 force bytes of one frame."""
    if len(payload) != PAYLOAD_LENGTH:
        raise ValueError(f"a PaXini GEN1 payload has {PAYLOAD_LENGTH} bytes, got {len(payload)}")
    if segment not in ("tip", "pulp"):
        raise ValueError(f"a PaXini GEN1 segment is 'tip' or 'pulp', got {segment!r}")
    raw = np.frombuffer(payload, dtype=np.uint8).reshape(TAXELS_PER_PAD, FORCE_AXES)
    counts = raw.astype(np.int16)
    counts[:, :2] = raw[:, :2].view(np.int8)  # shear is signed, the normal force is unsigned
    vendor = counts if segment == "tip" else counts[list(PULP_TAXEL_ORDER)]
    return (vendor[list(VENDOR_TO_LAYOUT)] * FORCE_NEWTONS_PER_COUNT).astype(np.float32)


def encode_gen1_frame(segment: str, group: int, forces_n: np.ndarray, status: int = STATUS_OK, trailer=b"\x00\x00"):
    """Inverse of the parser: a 50-byte frame for (15, 3) newtons in layout order (e.g. to replay a reading)."""
    forces_n = np.asarray(forces_n, dtype=np.float64)
    counts = np.rint(forces_n / FORCE_NEWTONS_PER_COUNT).astype(np.int64)
    vendor = np.empty_like(counts)
    vendor[list(VENDOR_TO_LAYOUT)] = counts
    if segment == "pulp":
        raw = np.empty_like(vendor)
        raw[list(PULP_TAXEL_ORDER)] = vendor
    else:
        raw = vendor
    if np.any(raw[:, :2] < -128) or np.any(raw[:, :2] > 127) or np.any(raw[:, 2] < 0) or np.any(raw[:, 2] > 255):
        raise ValueError("forces out of the GEN1 range: shear -12.8..12.7 N, normal 0..25.5 N")
    payload = bytes((raw % 256).astype(np.uint8).reshape(-1))
    tag = TAG_TIP if segment == "tip" else TAG_PULP
    return bytes([tag, group, status]) + payload + bytes(trailer)


@dataclass(frozen=True)
class Gen1Frame:
    segment: str  # "tip" | "pulp"
    group: int  # 0xEE | 0xFF
    raw: bytes  # the 50 bytes as received
    host_time_ns: int  # arrival of the chunk that completed the frame

    def forces(self) -> np.ndarray:
        return decode_gen1_payload(self.raw[PAYLOAD_OFFSET : PAYLOAD_OFFSET + PAYLOAD_LENGTH], self.segment)


@dataclass
class ParserStats:
    frames: int = 0  # well-formed frames delivered
    malformed: int = 0  # frames rejected: unconfirmed end (truncated / overrun) or a bad status byte
    garbage_bytes: int = 0  # bytes skipped while searching for a frame


class Gen1StreamParser:
    """Streaming parser for one port: feed bytes as they arrive, get well-formed frames back (see module doc)."""

    def __init__(self):
        self._buffer = bytearray()
        self._arrival_ns = 0
        self.stats = ParserStats()

    def feed(self, data: bytes, arrival_ns: int) -> list[Gen1Frame]:
        self._buffer += data
        self._arrival_ns = arrival_ns
        return self._parse(stream_paused=False)

    def flush(self) -> list[Gen1Frame]:
        """The stream paused: a complete frame at the end of the buffer is accepted."""
        return self._parse(stream_paused=True)

    def finish(self) -> list[Gen1Frame]:
        """The stream ended: accept a complete last frame; every frame start left over is a truncated frame."""
        frames = self._parse(stream_paused=True)
        # What is left cannot complete any more: a paused parse stops only at a tag pair with < 50 bytes after it.
        # Each left-over tag pair with a good status byte is a frame cut short (a truncated frame just before the
        # final one included), the rest is garbage, the same accounting as a rejection mid-stream.
        buffer = self._buffer
        start = 0
        while (match := _TAG_PAIR.search(buffer, start)) is not None:
            candidate = match.start()
            self.stats.garbage_bytes += candidate - start
            if len(buffer) > candidate + STATUS_OFFSET and buffer[candidate + STATUS_OFFSET] == STATUS_OK:
                self.stats.malformed += 1
            else:
                self.stats.garbage_bytes += 1
            start = candidate + 1
        self.stats.garbage_bytes += len(buffer) - start
        self._buffer = bytearray()
        return frames

    def _parse(self, stream_paused: bool) -> list[Gen1Frame]:
        frames: list[Gen1Frame] = []
        buffer = self._buffer
        start = 0
        while True:
            match = _TAG_PAIR.search(buffer, start)
            if match is None:
                end = len(buffer)
                keep_from = end - 1 if end > start and buffer[end - 1] in SEGMENT_BY_TAG else end  # a tag's 1st byte
                self.stats.garbage_bytes += keep_from - start
                start = keep_from
                break
            candidate = match.start()
            self.stats.garbage_bytes += candidate - start
            start = candidate
            available = len(buffer) - candidate
            if available < FRAME_LENGTH:
                break  # wait for the rest of the frame
            if available >= FRAME_LENGTH + 2:
                confirmed = _TAG_PAIR.match(buffer, candidate + FRAME_LENGTH) is not None
                overrun = not confirmed
            else:
                confirmed = False
                overrun = available == FRAME_LENGTH + 1 and buffer[candidate + FRAME_LENGTH] not in SEGMENT_BY_TAG
            if not confirmed and not overrun:
                if not stream_paused:
                    break  # complete, but what follows decides; wait
                confirmed = True  # the stream paused right after the frame
            status_ok = buffer[candidate + STATUS_OFFSET] == STATUS_OK
            if confirmed:
                if status_ok:
                    raw = bytes(buffer[candidate : candidate + FRAME_LENGTH])
                    frames.append(Gen1Frame(SEGMENT_BY_TAG[raw[0]], raw[1], raw, self._arrival_ns))
                    self.stats.frames += 1
                else:
                    self.stats.malformed += 1
                start = candidate + FRAME_LENGTH
                continue
            # The frame ran into bytes that are not a frame start: truncated or overrun. Reject it and rescan from
            # the next byte, so the frame that cut it short is still found.
            if status_ok:
                self.stats.malformed += 1
            else:
                self.stats.garbage_bytes += 1
            start = candidate + 1
        del buffer[:start]
        return frames
