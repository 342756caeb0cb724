"""GEN3 PaXini sensors through the community `paxini-sdk` (extra `paxini-gen3`).

`PaxiniGen3Tactile` drives the High-Speed Communication Board in auto-push mode (~91 Hz). GEN3 modules report a
resultant force and a distributed-force grid of 9-239 points depending on the variant; there is no 15-point
variant. Each configured module's points are binned onto the 3x5 pad grid by their published coordinates (uniform
cells over the point cloud's x/y extent; forces in a cell are summed), so the TactileFrame keeps its shape and
units. Supported: modules that stream distributed force and whose point count identifies a variant bundled with
paxini-sdk. Modules that stream only the resultant force, inactive modules and pads left out of `pad_modules` are
reported invalid (zeros); the binning is an approximation of the denser GEN3 grid.
"""

from __future__ import annotations

import threading

import numpy as np

from adaptac_collect import clock
from adaptac_collect.devices.base import DeviceError, TactileFrame, TactileSensor
from adaptac_collect.devices.paxini.frame_assembler import TactileFrameAssembler
from adaptac_collect.devices.paxini.gen1_wire import FORCE_NEWTONS_PER_COUNT
from adaptac_collect.devices.paxini.zero_offset import load_zero_offset
from adaptac_collect.devices.real_config import PaxiniGen3Config
from retarget.tactile_layout import FORCE_AXES, PAD_NAMES, TAXEL_COLS, TAXEL_ROWS, TAXELS_PER_PAD

PAXINI_GEN3_EXTRA_HINT = "pip install 'adaptac[paxini-gen3]'"


def _import_paxini_sdk():
    try:
        import paxini_sdk
        import paxini_sdk.protocol
        import paxini_sdk.registers
        import paxini_sdk.sensor_registry
    except ImportError as exc:
        raise ImportError(f"the PaXini GEN3 driver needs paxini-sdk: {PAXINI_GEN3_EXTRA_HINT}") from exc
    return paxini_sdk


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
        self._assembler = TactileFrameAssembler(self.name, config.stale_after_s, config.queue_size, zero)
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

    def connected_pads(self) -> list[int]:
        """Pads (indices into PAD_NAMES) that stream distributed force; known once start() has read the board."""
        return sorted(self._cells)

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
                self._assembler.end(f"PaXini GEN3 board {self.config.port} disconnected ({exc}); replug and restart")
                return
        self._assembler.end("PaXini GEN3 sensor closed")

    def read(self, timeout_s: float) -> TactileFrame:
        if self._thread is None:
            raise DeviceError("PaXini GEN3 sensor read before start(); call start() first")
        return self._assembler.read(timeout_s)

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
        self._assembler.end("PaXini GEN3 sensor closed")
