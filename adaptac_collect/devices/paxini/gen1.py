"""First-generation PaXini 3x5 pads on serial boards (extra `paxini`, needs pyserial).

Two boards at 460800 baud, each streaming the tip and pulp pads of two fingers (wire format: `gen1_wire`). Each
port has a reader thread that keeps the port open. Readings are stamped on arrival (the boards have no clock, so
`device_time_ns == host_time_ns`). A `TactileFrame` carries the newest reading of all eight pads; one is emitted per
board cycle (each of the port's pads updated once, or the burst ended), `valid[p]` is true when pad p's newest
reading is at most `stale_after_s` old. When a port goes away, every reading already parsed is still delivered,
then `read()` raises `DeviceDisconnected` naming the port.
"""

from __future__ import annotations

import threading
from collections.abc import Callable
from dataclasses import dataclass

from adaptac_collect import clock
from adaptac_collect.devices.base import DeviceError, TactileFrame, TactileSensor
from adaptac_collect.devices.paxini.frame_assembler import TactileFrameAssembler
from adaptac_collect.devices.paxini.gen1_wire import GROUP_EE, GROUP_FF, Gen1Frame, Gen1StreamParser
from adaptac_collect.devices.paxini.zero_offset import load_zero_offset
from adaptac_collect.devices.real_config import PaxiniGen1Config, PaxiniGen1PortConfig
from retarget.tactile_layout import PAD_NAMES

PAXINI_EXTRA_HINT = "pip install 'adaptac[paxini]'"


def _import_pyserial():
    try:
        import serial
    except ImportError as exc:
        raise ImportError(f"the PaXini GEN1 driver needs pyserial: {PAXINI_EXTRA_HINT}") from exc
    return serial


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
        self._assembler = TactileFrameAssembler(self.name, config.stale_after_s, config.queue_size, zero)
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

    def connected_pads(self) -> list[int]:
        """Pads (indices into PAD_NAMES) that the configured ports carry."""
        return sorted({pad for port in self._ports for pad in port.pad_by_tag.values()})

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
                self._assembler.end(f"PaXini port {port.config.path} disconnected ({exc}); replug and restart")
                return
        deliver(port.parser.finish())
        finish_cycle()
        self._assembler.end(f"PaXini sensor closed ({port.config.path})")

    def read(self, timeout_s: float) -> TactileFrame:
        if not self._started and not self._closed:
            raise DeviceError("PaXini sensor read before start(); call start() or use it as a context manager")
        return self._assembler.read(timeout_s)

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
        self._assembler.end("PaXini sensor closed")
        self._started = False
        self._closed = True
