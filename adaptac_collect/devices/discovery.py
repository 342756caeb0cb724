"""What is plugged in: the functions behind `adaptac-collect devices`.

- RealSense cameras: serial, name, firmware, USB type (pyrealsense2's context; nothing is opened).
- Serial ports that answer as a PaXini GEN1 board (listened to, nothing is sent), as a Dynamixel bus (Protocol 2.0
  pings of ids 0..15) or as a PaXini GEN3 High-Speed board (its version register), probed in that order so a
  streaming PaXini board never receives Dynamixel packets.
- A Flexiv arm reachable under a given serial number.

Each probe catches its own errors: a missing optional package or a port that cannot be opened becomes a line in
`DiscoveryReport.notes`, never an exception, so one broken device does not hide the others.
"""

from __future__ import annotations

import time
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field

from adaptac_collect.devices.real_config import RigConfig

# A GEN1 board streams at ~30-100 Hz: several frames arrive in the first 0.3 s. Listening stops once enough have
# arrived, so the longer limit costs time only on ports that are not a GEN1 board, and a loaded host that reads the
# port late still hears the board.
PAXINI_LISTEN_S = 1.0
PAXINI_FRAMES_ENOUGH = 5
PAXINI_GEN1_BAUDRATE = 460800
PAXINI_GEN3_BAUDRATE = 921600
PAXINI_GEN3_TIMEOUT_S = 0.3
DYNAMIXEL_BAUDRATE = 4_000_000
DYNAMIXEL_PROBE_IDS = tuple(range(16))
# A servo answers a ping within microseconds, but the SDK's reply window is a few tens of milliseconds of host time:
# on a loaded host the reply can be read after the window closed. An id that did not answer is pinged again.
DYNAMIXEL_PING_ATTEMPTS = 3


@dataclass
class FoundDevice:
    kind: str  # "realsense" | "paxini_gen1" | "paxini_gen3" | "dynamixel" | "flexiv"
    address: str  # serial number, port path or robot serial
    details: dict = field(default_factory=dict)

    def describe(self) -> str:
        extra = ", ".join(f"{k}={v}" for k, v in self.details.items())
        return f"{self.kind:12s} {self.address}" + (f"  ({extra})" if extra else "")


@dataclass
class DiscoveryReport:
    devices: list[FoundDevice] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)  # probes that could not run, and why

    def of_kind(self, kind: str) -> list[FoundDevice]:
        return [d for d in self.devices if d.kind == kind]

    def format(self) -> str:
        lines = [d.describe() for d in self.devices] or ["no devices found"]
        lines += [f"note: {n}" for n in self.notes]
        return "\n".join(lines)


# ---- RealSense -------------------------------------------------------------------------------------------------------
def list_realsense(report: DiscoveryReport) -> None:
    try:
        from adaptac_collect.devices.realsense import import_pyrealsense2

        rs = import_pyrealsense2()
        for device in rs.context().query_devices():

            def info(key, device=device):
                return device.get_info(key) if device.supports(key) else ""

            report.devices.append(
                FoundDevice(
                    "realsense",
                    info(rs.camera_info.serial_number),
                    {
                        "name": info(rs.camera_info.name),
                        "firmware": info(rs.camera_info.firmware_version),
                        "usb": info(rs.camera_info.usb_type_descriptor),
                    },
                )
            )
    except Exception as exc:  # noqa: BLE001 - each probe reports its own failure
        report.notes.append(f"RealSense probe skipped: {exc}")


# ---- serial ports ----------------------------------------------------------------------------------------------------
def usb_serial_ports() -> list[str]:
    """Serial ports backed by real hardware (USB adapters), as pyserial enumerates them."""
    from serial.tools import list_ports

    return sorted(p.device for p in list_ports.comports() if p.hwid and p.hwid != "n/a")


def probe_paxini_gen1(port: str, listen_s: float = PAXINI_LISTEN_S) -> FoundDevice | None:
    """Listen (send nothing) and parse; a board is found when at least one well-formed frame arrives."""
    import serial

    from adaptac_collect.devices.paxini import Gen1StreamParser

    parser = Gen1StreamParser()
    frames = []
    with serial.Serial(port, PAXINI_GEN1_BAUDRATE, timeout=0.02) as link:
        link.reset_input_buffer()
        deadline = time.monotonic() + listen_s
        while time.monotonic() < deadline and len(frames) < PAXINI_FRAMES_ENOUGH:
            data = link.read(max(1, link.in_waiting))
            frames += parser.feed(data, 0) if data else parser.flush()
    frames += parser.flush()
    if not frames:
        return None
    pads = sorted({f"{f.segment}/0x{f.group:02X}" for f in frames})
    return FoundDevice("paxini_gen1", port, {"frames": len(frames), "pads": " ".join(pads)})


def probe_dynamixel(port: str, baudrate: int = DYNAMIXEL_BAUDRATE, ids: Iterable[int] = DYNAMIXEL_PROBE_IDS):
    """Ping each id with Protocol 2.0 (up to DYNAMIXEL_PING_ATTEMPTS times); found when any servo answers."""
    from adaptac_collect.devices.leap_dynamixel import PROTOCOL_VERSION, _import_dynamixel_sdk

    sdk = _import_dynamixel_sdk()
    handler = sdk.PortHandler(port)
    if not handler.setBaudRate(baudrate):
        raise ValueError(f"baud rate {baudrate} is not supported by dynamixel-sdk")
    try:
        packet = sdk.PacketHandler(PROTOCOL_VERSION)
        models = {}
        for motor in ids:
            for _ in range(DYNAMIXEL_PING_ATTEMPTS):
                model, result, _ = packet.ping(handler, motor)
                if result == sdk.COMM_SUCCESS:
                    models[motor] = model
                    break
    finally:
        handler.closePort()
    if not models:
        return None
    return FoundDevice(
        "dynamixel", port, {"baudrate": baudrate, "ids": sorted(models), "models": sorted(set(models.values()))}
    )


def probe_paxini_gen3(port: str, baudrate: int = PAXINI_GEN3_BAUDRATE) -> FoundDevice | None:
    from adaptac_collect.devices.paxini import _import_paxini_sdk

    sdk = _import_paxini_sdk()
    board = sdk.HighSpeedHandBoard(port, baudrate, response_timeout=PAXINI_GEN3_TIMEOUT_S)
    board.transport.open()  # not board.open()/close(): closing the board would also send an auto-push write
    try:
        version = board.read_version()
        active = board.read_active_modules()
    except sdk.PaxiniError:
        return None
    finally:
        board.transport.close()
    names = [sdk.registers.MODULE_NAMES[m] for m in active]
    return FoundDevice("paxini_gen3", port, {"firmware": version, "modules": " ".join(names)})


def probe_serial_ports(report: DiscoveryReport, ports: Sequence[str] | None = None) -> None:
    try:
        candidates = list(ports) if ports is not None else usb_serial_ports()
    except Exception as exc:  # noqa: BLE001
        report.notes.append(f"serial port enumeration failed: {exc} (pip install 'adaptac[paxini]' for pyserial)")
        return
    probes = (("PaXini GEN1", probe_paxini_gen1), ("Dynamixel", probe_dynamixel), ("PaXini GEN3", probe_paxini_gen3))
    skipped: set[str] = set()
    for port in candidates:
        for label, probe in probes:
            if label in skipped:
                continue
            try:
                found = probe(port)
            except ImportError as exc:
                report.notes.append(f"{label} probe skipped: {exc}")
                skipped.add(label)
                continue
            except Exception as exc:  # noqa: BLE001 - a port that fails one probe may still answer another
                report.notes.append(f"{label} probe of {port} failed: {exc}")
                continue
            if found is not None:
                report.devices.append(found)
                break


# ---- Flexiv --------------------------------------------------------------------------------------------------------
def probe_flexiv(report: DiscoveryReport, serials: Sequence[str], network_interfaces: Sequence[str] = ()) -> None:
    if not serials:
        return
    try:
        from adaptac_collect.devices.flexiv import _import_flexivrdk

        rdk = _import_flexivrdk()
    except ImportError as exc:
        report.notes.append(f"Flexiv probe skipped: {exc}")
        return
    for serial_number in serials:
        try:
            robot = rdk.Robot(serial_number, list(network_interfaces))
            details = {
                "connected": robot.connected(),
                "operational": robot.operational(),
                "fault": robot.fault(),
                "estop_released": robot.estop_released(),
            }
            report.devices.append(FoundDevice("flexiv", serial_number, details))
        except Exception as exc:  # noqa: BLE001
            report.notes.append(f"Flexiv {serial_number} not reachable: {exc}")


def discover(
    rig: RigConfig | None = None,
    ports: Sequence[str] | None = None,
    flexiv_serials: Sequence[str] | None = None,
) -> DiscoveryReport:
    """Everything at once. Ports default to the USB serial ports; Flexiv serials to the rig config's arm."""
    report = DiscoveryReport()
    list_realsense(report)
    probe_serial_ports(report, ports)
    if flexiv_serials is None:
        flexiv_serials = [rig.arm.robot_sn] if rig is not None and rig.arm is not None else []
    interfaces = rig.arm.network_interfaces if rig is not None and rig.arm is not None else ()
    probe_flexiv(report, flexiv_serials, interfaces)
    return report
