"""PaXini tactile pads on the LEAP hand: the first-generation 3x5 serial boards, and GEN3 sensors via `paxini-sdk`.

First generation (extra `paxini`, needs pyserial)
-------------------------------------------------
Two boards at 460800 baud, each streaming the tip and pulp pads of two fingers. Each pad reading is a 50-byte frame:

    [0]   segment tag: 0xCC tip, 0xAA pulp
    [1]   group byte: 0xEE or 0xFF (which of the board's two fingers; see `PaxiniGen1PortConfig`)
    [2]   status, 0x01 when the reading is good
    [3:48] 15 taxels x (fx, fy, fz): fx, fy int8, fz uint8, 0.1 N per count
    [48:50] two trailing bytes (not interpreted; the public reference code ignores them too)

Pulp taxels arrive permuted: taxel k of the pulp pad is raw taxel `PULP_TAXEL_ORDER[k]`. After that both pads list
taxels column by column (x = -4.7, 0, +4.7 mm, each from the proximal row y = 3.3 mm to the distal row 21.3 mm);
`VENDOR_TO_LAYOUT` reorders them into `tactile_layout`'s row-major grid.

The frame carries no checksum, so the parser (`Gen1StreamParser`) only trusts a frame whose end is confirmed: the
next frame's tag pair must follow it directly, or the stream must pause (a read that returns nothing for
`idle_gap_s`) or close right after it. A frame that runs into other bytes is rejected and counted as malformed: it
may be truncated and padded by whatever followed, and without a checksum it cannot be told apart. After a
rejection the parser rescans from the byte after the rejected tag, so a truncated frame costs only itself. Frames
whose status byte is not 0x01 are counted as malformed too.

Each port has a reader thread that keeps the port open. Readings are stamped on arrival (the boards have no clock,
so `device_time_ns == host_time_ns`). A `TactileFrame` carries the newest reading of all eight pads; one is emitted
per board cycle (each of the port's pads updated once, or the burst ended), `valid[p]` is true when pad p's newest
reading is at most `stale_after_s` old. When a port goes away, every reading already parsed is still delivered,
then `read()` raises `DeviceDisconnected`.

GEN3 (extra `paxini-gen3`, the community `paxini-sdk`)
------------------------------------------------------
`PaxiniGen3Tactile` drives the High-Speed Communication Board in auto-push mode (~91 Hz). GEN3 modules report a
resultant force and a distributed-force grid of 9-239 points depending on the variant; there is no 15-point
variant. Each configured module's points are binned onto the 3x5 pad grid by their published coordinates (uniform
cells over the point cloud's x/y extent; forces in a cell are summed), so the TactileFrame keeps its shape and
units. Supported: modules that stream distributed force and whose point count identifies a variant bundled with
paxini-sdk. Modules that stream only the resultant force, inactive modules and pads left out of `pad_modules` are
reported invalid (zeros); the binning is an approximation of the denser GEN3 grid.

Zero offset (both generations)
------------------------------
`measure_zero_offset` averages N frames at rest; `save_zero_offset` writes them to an .npz that the drivers
subtract when `zero_offset_file` is set (normal force is kept >= 0 afterwards). `tactile_zero()` is the function
behind `adaptac-collect tactile-zero`.
"""

from __future__ import annotations

import collections
import re
import threading
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from adaptac_collect import clock
from adaptac_collect.devices.base import DeviceDisconnected, DeviceError, DeviceTimeout, TactileFrame, TactileSensor
from adaptac_collect.devices.real_config import (
    PaxiniGen1Config,
    PaxiniGen1PortConfig,
    PaxiniGen3Config,
    TactileConfig,
    load_rig_config,
)
from retarget.tactile_layout import FORCE_AXES, NUM_PADS, PAD_NAMES, TAXEL_COLS, TAXEL_ROWS, TAXELS_PER_PAD

# ---- first-generation wire format --------------------------------------------------------------------------------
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

PAXINI_EXTRA_HINT = "pip install 'adaptac[paxini]'"
PAXINI_GEN3_EXTRA_HINT = "pip install 'adaptac[paxini-gen3]'"


def _import_pyserial():
    try:
        import serial
    except ImportError as exc:
        raise ImportError(f"the PaXini GEN1 driver needs pyserial: {PAXINI_EXTRA_HINT}") from exc
    return serial


def _import_paxini_sdk():
    try:
        import paxini_sdk
        import paxini_sdk.protocol
        import paxini_sdk.registers
        import paxini_sdk.sensor_registry
    except ImportError as exc:
        raise ImportError(f"the PaXini GEN3 driver needs paxini-sdk: {PAXINI_GEN3_EXTRA_HINT}") from exc
    return paxini_sdk


def decode_gen1_payload(payload: bytes, segment: str) -> np.ndarray:
    """(15, 3) float32 newtons in `tactile_layout` taxel order from the 45 force bytes of one frame."""
    if len(payload) != PAYLOAD_LENGTH:
        raise ValueError(f"a PaXini GEN1 payload has {PAYLOAD_LENGTH} bytes, got {len(payload)}")
    raw = np.frombuffer(payload, dtype=np.uint8).reshape(TAXELS_PER_PAD, FORCE_AXES)
    counts = raw.astype(np.int16)
    counts[:, :2] = raw[:, :2].view(np.int8)  # shear is signed, the normal force is unsigned
    vendor = counts if segment == "tip" else counts[list(PULP_TAXEL_ORDER)]
    return (vendor[list(VENDOR_TO_LAYOUT)] * FORCE_NEWTONS_PER_COUNT).astype(np.float32)


def encode_gen1_frame(segment: str, group: int, forces_n: np.ndarray, status: int = STATUS_OK, trailer=b"\x00\x00"):
    """Inverse of the parser: a 50-byte frame for (15, 3) newtons in layout order (used by the fake sensor)."""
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
        """The stream ended: accept a complete last frame, count an incomplete one as malformed."""
        frames = self._parse(stream_paused=True)
        buffer = self._buffer
        match = _TAG_PAIR.search(buffer)
        if (
            match is not None
            and len(buffer) > match.start() + STATUS_OFFSET
            and buffer[match.start() + STATUS_OFFSET] == STATUS_OK
        ):
            self.stats.malformed += 1  # truncated by the end of the stream
            self.stats.garbage_bytes += match.start()
        else:
            self.stats.garbage_bytes += len(buffer)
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


# ---- zero offset -------------------------------------------------------------------------------------------------
ZERO_OFFSET_SHAPE = (NUM_PADS, TAXELS_PER_PAD, FORCE_AXES)


def save_zero_offset(path: str | Path, offset: np.ndarray, frames: int) -> Path:
    path = Path(path)
    offset = np.asarray(offset, dtype=np.float32)
    if offset.shape != ZERO_OFFSET_SHAPE:
        raise ValueError(f"zero offset must have shape {ZERO_OFFSET_SHAPE}, got {offset.shape}")
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "wb") as f:  # an open file keeps numpy from appending ".npz" to other suffixes
        np.savez(f, offset=offset, frames=np.int64(frames), pad_names=np.array(PAD_NAMES), created_ns=clock.now_ns())
    return path


def load_zero_offset(path: str | Path) -> np.ndarray:
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(
            f"tactile zero-offset file {path} does not exist; create it with adaptac-collect tactile-zero"
        )
    with np.load(path) as data:
        if "offset" not in data:
            raise ValueError(f"{path} is not a tactile zero-offset file (no 'offset' array)")
        offset = data["offset"].astype(np.float32)
        pads = tuple(str(p) for p in data["pad_names"]) if "pad_names" in data else PAD_NAMES
    if offset.shape != ZERO_OFFSET_SHAPE or pads != PAD_NAMES:
        raise ValueError(f"{path}: zero offset has shape {offset.shape} for pads {pads}; re-run tactile-zero")
    return offset


def apply_zero_offset(forces: np.ndarray, offset: np.ndarray | None) -> np.ndarray:
    """Subtract the rest offset; the normal force stays >= 0 as tactile_layout requires."""
    if offset is None:
        return forces
    corrected = forces - offset
    corrected[..., 2] = np.maximum(corrected[..., 2], 0.0)
    return corrected.astype(np.float32)


def measure_zero_offset(
    sensor: TactileSensor, frames: int, pads: Sequence[int] | None = None, max_wait_s: float | None = None
) -> np.ndarray:
    """Mean reading of each pad over `frames` frames in which it is valid (hand at rest, nothing touching)."""
    if frames < 1:
        raise ValueError(f"zero-offset calibration needs at least one frame, got {frames}")
    pads = list(range(NUM_PADS)) if pads is None else list(pads)
    max_wait_s = frames * 0.1 + 5.0 if max_wait_s is None else max_wait_s
    deadline = clock.now_ns() + int(max_wait_s * 1e9)
    sums = np.zeros(ZERO_OFFSET_SHAPE, dtype=np.float64)
    counts = np.zeros(NUM_PADS, dtype=np.int64)
    while clock.now_ns() < deadline and np.any(counts[pads] < frames):
        try:
            frame = sensor.read(timeout_s=0.5)
        except DeviceTimeout:
            continue
        take = frame.valid & (counts < frames)
        sums[take] += frame.forces[take]
        counts[take] += 1
    missing = [PAD_NAMES[p] for p in pads if counts[p] < frames]
    if missing:
        raise DeviceError(
            f"tactile zero: pads {missing} delivered fewer than {frames} valid readings in {max_wait_s:.0f} s; "
            "check their cables and the port/finger mapping in the rig config"
        )
    offset = np.zeros(ZERO_OFFSET_SHAPE, dtype=np.float32)
    offset[pads] = (sums[pads] / counts[pads, None, None]).astype(np.float32)
    return offset


# ---- frame assembly shared by both generations ---------------------------------------------------------------------
class _FrameAssembler:
    """Newest reading per pad, validity by age, a bounded queue of TactileFrames and end-of-stream handling."""

    def __init__(self, stale_after_s: float, queue_size: int, zero_offset: np.ndarray | None):
        self._stale_ns = int(stale_after_s * 1e9)
        self._zero_offset = zero_offset
        self._forces = np.zeros(ZERO_OFFSET_SHAPE, dtype=np.float32)
        self._times = np.full(NUM_PADS, -1, dtype=np.int64)
        self._queue: collections.deque[TactileFrame] = collections.deque()
        self._queue_size = queue_size
        self._cond = threading.Condition()
        self._end: DeviceError | None = None
        self.emitted = 0
        self.dropped = 0

    def update(self, pad: int, forces: np.ndarray, host_time_ns: int) -> None:
        if self._zero_offset is not None:
            forces = apply_zero_offset(forces, self._zero_offset[pad])
        with self._cond:
            self._forces[pad] = forces
            self._times[pad] = host_time_ns

    def emit(self, host_time_ns: int, only_pads: Sequence[int] | None = None) -> None:
        with self._cond:
            fresh = (self._times >= 0) & (host_time_ns - self._times <= self._stale_ns)
            if only_pads is not None:
                mask = np.zeros(NUM_PADS, dtype=bool)
                mask[list(only_pads)] = True
                fresh &= mask
            frame = TactileFrame(self._forces.copy(), fresh, host_time_ns, host_time_ns)
            if len(self._queue) >= self._queue_size:
                self._queue.popleft()
                self.dropped += 1
            self._queue.append(frame)
            self.emitted += 1
            self._cond.notify_all()

    def end(self, error: DeviceError) -> None:
        with self._cond:
            if self._end is None:
                self._end = error
            self._cond.notify_all()

    def read(self, timeout_s: float, name: str) -> TactileFrame:
        with self._cond:
            if not self._cond.wait_for(lambda: self._queue or self._end is not None, timeout=timeout_s):
                raise DeviceTimeout(f"{name}: no tactile frame within {timeout_s:.3f} s")
            if self._queue:
                return self._queue.popleft()
            raise self._end


# ---- first-generation driver -----------------------------------------------------------------------------------------
@dataclass
class _Gen1Port:
    config: PaxiniGen1PortConfig
    pad_by_tag: dict[tuple[str, int], int]
    parser: Gen1StreamParser
    serial: object | None = None
    thread: threading.Thread | None = None


class PaxiniGen1Tactile(TactileSensor):
    """First-generation PaXini 3x5 pads on serial ports; see the module docstring for framing and assembly."""

    name = "paxini_gen1"

    def __init__(self, config: PaxiniGen1Config, apply_zero: bool = True, serial_factory: Callable | None = None):
        self.config = config
        self._serial_factory = serial_factory
        zero = load_zero_offset(config.zero_offset_file) if (apply_zero and config.zero_offset_file) else None
        self._assembler = _FrameAssembler(config.stale_after_s, config.queue_size, zero)
        self._ports = [
            _Gen1Port(
                port,
                {
                    (segment, group): PAD_NAMES.index(f"{finger}_{segment}")
                    for group, finger in ((GROUP_EE, port.finger_group_ee), (GROUP_FF, port.finger_group_ff))
                    for segment in ("tip", "pulp")
                },
                Gen1StreamParser(),
            )
            for port in config.ports
        ]
        self._stop = threading.Event()
        self._started = False
        self._closed = False

    def start(self) -> None:
        if self._started:
            return
        factory = self._serial_factory
        if factory is None:
            serial = _import_pyserial()

            def factory(path):
                return serial.Serial(path, self.config.baudrate, timeout=self.config.idle_gap_s)

        try:
            for port in self._ports:
                try:
                    port.serial = factory(port.config.path)
                except Exception as exc:
                    raise DeviceError(
                        f"PaXini: cannot open {port.config.path} ({exc}); check the cable and that this user may "
                        "open the port (dialout group); `adaptac-collect devices` lists the ports that answer"
                    ) from exc
                port.serial.reset_input_buffer()
        except DeviceError:
            self.close()
            raise
        self._started = True
        for index, port in enumerate(self._ports):
            port.thread = threading.Thread(target=self._read_port, args=(port,), name=f"paxini-{index}", daemon=True)
            port.thread.start()

    def _read_port(self, port: _Gen1Port) -> None:
        pads = sorted(port.pad_by_tag.values())
        pending: set[int] = set()
        last_time = 0

        def deliver(frames: list[Gen1Frame]) -> None:
            nonlocal last_time
            for frame in frames:
                pad = port.pad_by_tag[(frame.segment, frame.group)]
                if pad in pending:  # the pad repeats: the previous cycle is complete
                    self._assembler.emit(last_time)
                    pending.clear()
                self._assembler.update(pad, frame.forces(), frame.host_time_ns)
                pending.add(pad)
                last_time = frame.host_time_ns
                if len(pending) == len(pads):
                    self._assembler.emit(last_time)
                    pending.clear()

        def finish_cycle() -> None:
            if pending:
                self._assembler.emit(last_time)
                pending.clear()

        serial = port.serial
        try:
            while not self._stop.is_set():
                data = serial.read(max(1, serial.in_waiting))
                if data:
                    deliver(port.parser.feed(data, clock.now_ns()))
                else:
                    deliver(port.parser.flush())
                    finish_cycle()
        except Exception as exc:  # pyserial raises SerialException/OSError when the device goes away
            deliver(port.parser.finish())
            finish_cycle()
            if not self._stop.is_set():
                self._assembler.end(
                    DeviceDisconnected(f"PaXini port {port.config.path} disconnected ({exc}); replug and restart")
                )
                return
        deliver(port.parser.finish())
        finish_cycle()
        self._assembler.end(DeviceDisconnected(f"PaXini sensor closed ({port.config.path})"))

    def read(self, timeout_s: float) -> TactileFrame:
        if not self._started and not self._closed:
            raise DeviceError("PaXini sensor read before start(); call start() or use it as a context manager")
        return self._assembler.read(timeout_s, self.name)

    def dropped_samples(self) -> int:
        return self._assembler.dropped

    def stats(self) -> dict:
        return {
            "ports": {
                p.config.path: {
                    "frames": p.parser.stats.frames,
                    "malformed": p.parser.stats.malformed,
                    "garbage_bytes": p.parser.stats.garbage_bytes,
                }
                for p in self._ports
            },
            "emitted": self._assembler.emitted,
            "queue_dropped": self._assembler.dropped,
        }

    def close(self) -> None:
        self._stop.set()
        for port in self._ports:
            if port.serial is not None:
                try:
                    port.serial.cancel_read()
                except Exception:  # noqa: BLE001 - best effort; the port may already be gone
                    pass
        for port in self._ports:
            if port.thread is not None:
                port.thread.join(timeout=2.0)
                port.thread = None
            if port.serial is not None:
                try:
                    port.serial.close()
                except Exception:  # noqa: BLE001 - an unplugged port may fail to close
                    pass
                port.serial = None
        self._assembler.end(DeviceDisconnected("PaXini sensor closed"))
        self._started = False
        self._closed = True


# ---- GEN3 driver ---------------------------------------------------------------------------------------------------
def bin_points_to_grid(points_xy_mm: np.ndarray, along_finger_axis: str = "y") -> np.ndarray:
    """Layout taxel index (0..14) for each GEN3 point, by uniform 3x5 cells over the points' extent."""
    points = np.asarray(points_xy_mm, dtype=np.float64)
    across, along = (points[:, 0], points[:, 1]) if along_finger_axis == "y" else (points[:, 1], points[:, 0])

    def cell(values: np.ndarray, cells: int) -> np.ndarray:
        low, high = float(values.min()), float(values.max())
        if high - low < 1e-9:
            return np.full(values.shape, cells // 2)
        return np.minimum(((values - low) / (high - low) * cells).astype(int), cells - 1)

    return cell(along, TAXEL_ROWS) * TAXEL_COLS + cell(across, TAXEL_COLS)


class PaxiniGen3Tactile(TactileSensor):
    """GEN3 PaXini sensors through paxini-sdk's HighSpeedHandBoard; see the module docstring for what maps."""

    name = "paxini_gen3"
    READ_TIMEOUT_S = 0.2  # per auto-push frame read, so close() is noticed promptly

    def __init__(self, config: PaxiniGen3Config, apply_zero: bool = True):
        self.config = config
        zero = load_zero_offset(config.zero_offset_file) if (apply_zero and config.zero_offset_file) else None
        self._assembler = _FrameAssembler(config.stale_after_s, config.queue_size, zero)
        self._board = None
        self._sdk = None
        self._push_config = None
        self._cells: dict[int, tuple[str, np.ndarray]] = {}  # pad -> (module name, taxel index per point)
        self.unavailable_pads: dict[str, str] = {}  # pad -> why it stays invalid
        self.malformed = 0
        self.frames = 0
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    def dropped_samples(self) -> int:
        return self._assembler.dropped

    def start(self) -> None:
        if self._thread is not None:
            return
        sdk = _import_paxini_sdk()
        self._sdk = sdk
        board = sdk.HighSpeedHandBoard(self.config.port, self.config.baudrate)
        try:
            board.open()
        except Exception as exc:
            raise DeviceError(f"PaXini GEN3: cannot open {self.config.port} ({exc}); check the port name") from exc
        self._board = board
        try:
            if self.config.calibrate_on_start:
                board.calibrate()
            self._push_config = board.read_auto_push_config()
            self._plan_mapping()
            board.enable_auto_push()
        except Exception as exc:
            self.close()
            raise DeviceError(
                f"PaXini GEN3 board on {self.config.port} did not answer its configuration ({exc})"
            ) from exc
        self._thread = threading.Thread(target=self._run, name="paxini-gen3", daemon=True)
        self._thread.start()

    def _plan_mapping(self) -> None:
        registers = self._sdk.registers
        sensors = self._sdk.sensor_registry
        push = self._push_config
        for pad_name in PAD_NAMES:
            module = self.config.pad_modules.get(pad_name)
            if module is None:
                self.unavailable_pads[pad_name] = "not in pad_modules"
                continue
            if module not in registers.MODULE_NAMES:
                raise DeviceError(
                    f"tactile.gen3.pad_modules[{pad_name}] = {module!r} is not one of {registers.MODULE_NAMES}"
                )
            index = registers.MODULE_NAMES.index(module)
            if index not in push.active_modules:
                self.unavailable_pads[pad_name] = f"module {module} is not active on the board"
                continue
            count = push.point_counts.get(index, 0)
            if not push.has_distributed or count == 0:
                self.unavailable_pads[pad_name] = f"module {module} streams no distributed force"
                continue
            variant = sensors.find_by_point_count(count)
            if variant is None:
                self.unavailable_pads[pad_name] = f"module {module}: no bundled sensor variant has {count} points"
                continue
            points = np.asarray(sensors.load_points(variant))
            self._cells[PAD_NAMES.index(pad_name)] = (
                module,
                bin_points_to_grid(points[:, :2], self.config.along_finger_axis),
            )

    def _run(self) -> None:
        sdk = self._sdk
        board = self._board
        try:
            while not self._stop.is_set():
                try:
                    raw = board.transport.read_auto_push_frame(timeout=self.READ_TIMEOUT_S)
                except sdk.PaxiniTimeoutError:
                    continue
                now = clock.now_ns()
                try:
                    parsed = sdk.protocol.parse_auto_push(raw)
                except sdk.PaxiniError:
                    self.malformed += 1
                    continue
                frame = sdk.AutoPushFrame(
                    config=self._push_config, error_code=parsed.error_code, valid_data=parsed.valid_data, raw=parsed.raw
                )
                if parsed.error_code != 0 or len(parsed.valid_data) != self._push_config.expected_payload_size():
                    self.malformed += 1
                    continue
                self.frames += 1
                distributed = frame.distributed_forces
                updated = []
                for pad, (module, cells) in self._cells.items():
                    points = np.asarray(distributed.get(module, ()), dtype=np.float64).reshape(-1, FORCE_AXES)
                    if len(points) != len(cells):
                        continue
                    forces = np.zeros((TAXELS_PER_PAD, FORCE_AXES))
                    np.add.at(forces, cells, points * FORCE_NEWTONS_PER_COUNT)
                    if self.config.along_finger_axis == "x":  # pad x/y swapped; negate one to stay right-handed
                        forces[:, [0, 1]] = forces[:, [1, 0]]
                        forces[:, 0] = -forces[:, 0]
                    self._assembler.update(pad, forces.astype(np.float32), now)
                    updated.append(pad)
                self._assembler.emit(now, only_pads=updated)
        except Exception as exc:  # noqa: BLE001 - serial errors mean the board is gone
            if not self._stop.is_set():
                self._assembler.end(DeviceDisconnected(f"PaXini GEN3 board {self.config.port} disconnected ({exc})"))
                return
        self._assembler.end(DeviceDisconnected("PaXini GEN3 sensor closed"))

    def read(self, timeout_s: float) -> TactileFrame:
        if self._thread is None:
            raise DeviceError("PaXini GEN3 sensor read before start(); call start() first")
        return self._assembler.read(timeout_s, self.name)

    def close(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
            self._thread = None
        if self._board is not None:
            try:
                self._board.close()  # disables auto-push, then closes the port
            except Exception:  # noqa: BLE001 - an unplugged board may fail to close
                pass
            self._board = None
        self._assembler.end(DeviceDisconnected("PaXini GEN3 sensor closed"))


# ---- construction and the tactile-zero command ---------------------------------------------------------------------
def make_tactile_sensor(config: TactileConfig, apply_zero: bool = True) -> TactileSensor:
    if config.backend == "paxini_gen1":
        return PaxiniGen1Tactile(config.gen1, apply_zero=apply_zero)
    return PaxiniGen3Tactile(config.gen3, apply_zero=apply_zero)


DEFAULT_ZERO_FRAMES = 100
DEFAULT_ZERO_FILE = "tactile_zero.npz"


def tactile_zero(
    rig_config_path: str | Path | None,
    frames: int = DEFAULT_ZERO_FRAMES,
    output: str | Path | None = None,
    overrides: list[str] | None = None,
) -> Path:
    """Measure the rest offset of every pad and save it; returns the file written.

    The output defaults to the backend's `zero_offset_file`, or tactile_zero.npz when that is empty. Point the rig
    config's `zero_offset_file` at the result to have the drivers subtract it.
    """
    rig = load_rig_config(rig_config_path, overrides)
    if rig.tactile is None:
        raise DeviceError("tactile-zero: the rig config has no `tactile` section")
    backend = rig.tactile.gen1 if rig.tactile.backend == "paxini_gen1" else rig.tactile.gen3
    target = Path(output or backend.zero_offset_file or DEFAULT_ZERO_FILE)
    sensor = make_tactile_sensor(rig.tactile, apply_zero=False)
    pads = None
    if isinstance(sensor, PaxiniGen1Tactile):
        pads = sorted({p for port in sensor._ports for p in port.pad_by_tag.values()})
    with sensor:
        if isinstance(sensor, PaxiniGen3Tactile):
            pads = sorted(sensor._cells)
        offset = measure_zero_offset(sensor, frames, pads=pads)
    return save_zero_offset(target, offset, frames)
