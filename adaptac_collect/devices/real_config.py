"""Configuration of the real rig: RealSense cameras, PaXini tactile pads, the LEAP hand, the Flexiv arm, safety.

Every field is documented where it is declared; `examples/RIG.yaml` shows all of them with their defaults. Load a
file with `load_rig_config(path, overrides)`; unknown keys and wrong types are errors that name the key.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from pathlib import Path

from adaptac_collect import config_io
from retarget.tactile_layout import FINGERS, PAD_NAMES

IDENTITY_4X4_ROW_MAJOR = (1.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0)
LEAP_NUM_MOTORS = 16


def _require(condition: bool, message: str) -> None:
    if not condition:
        raise config_io.ConfigError(message)


@dataclass(frozen=True)
class RealSenseConfig:
    name: str = "front"  # camera name; its topics are /camera/<name>/...
    serial: str = ""  # device serial number (see `adaptac-collect devices`); "" = the only connected camera
    width: int = 640  # colour (and aligned depth) width, pixels
    height: int = 480  # colour (and aligned depth) height, pixels
    fps: int = 30  # frames per second of both streams
    enable_depth: bool = True  # stream depth, aligned to the colour image
    depth_units_m: float = 0.001  # metres per depth unit requested from the camera (1 mm keeps depth in mm)
    playback_file: str = ""  # play a recorded .db3/.bag file instead of a live camera (tests, offline checks)
    playback_real_time: bool = True  # replay at the recorded rate; false replays as fast as frames are read
    frame_timeout_s: float = 1.0  # no frame for this long counts as a stall and triggers a reconnect
    reconnect_attempts: int = 3  # restarts tried after a stall or unplug before the reader gets DeviceDisconnected
    reconnect_interval_s: float = 1.0  # pause between reconnect attempts (USB re-enumeration takes ~1 s)
    queue_size: int = 4  # frames buffered between the capture thread and read(); the oldest is dropped when full
    # 4x4 camera pose in the robot base frame, row-major (16 numbers); the identity when not calibrated.
    base_from_camera: tuple[float, ...] = IDENTITY_4X4_ROW_MAJOR

    def __post_init__(self):
        where = f"cameras[{self.name}]"
        _require(self.width > 0 and self.height > 0, f"{where}: width and height must be positive")
        _require(self.fps > 0, f"{where}: fps must be positive, got {self.fps}")
        _require(self.depth_units_m > 0, f"{where}: depth_units_m must be positive")
        _require(self.frame_timeout_s > 0, f"{where}: frame_timeout_s must be positive")
        _require(self.reconnect_attempts >= 0, f"{where}: reconnect_attempts must be >= 0")
        _require(self.queue_size >= 1, f"{where}: queue_size must be >= 1")
        _require(
            len(self.base_from_camera) == 16,
            f"{where}: base_from_camera needs 16 numbers (a row-major 4x4), got {len(self.base_from_camera)}",
        )


@dataclass(frozen=True)
class PaxiniGen1PortConfig:
    path: str = "/dev/ttyACM0"  # serial device of one PaXini board
    finger_group_ee: str = "thumb"  # finger whose two pads report with group byte 0xEE on this port
    finger_group_ff: str = "index"  # finger whose two pads report with group byte 0xFF on this port

    def __post_init__(self):
        for finger in (self.finger_group_ee, self.finger_group_ff):
            _require(finger in FINGERS, f"tactile port {self.path}: finger {finger!r} is not one of {FINGERS}")


def _default_gen1_ports() -> tuple[PaxiniGen1PortConfig, ...]:
    return (
        PaxiniGen1PortConfig("/dev/ttyACM0", "thumb", "index"),
        PaxiniGen1PortConfig("/dev/ttyACM1", "middle", "ring"),
    )


@dataclass(frozen=True)
class PaxiniGen1Config:
    """First-generation PaXini 3x5 pads: two boards, each streaming the tip and pulp pads of two fingers."""

    ports: tuple[PaxiniGen1PortConfig, ...] = field(default_factory=_default_gen1_ports)  # one entry per board
    baudrate: int = 460800  # the boards' fixed rate
    idle_gap_s: float = 0.003  # a read this long with no bytes ends a burst: the last complete frame is accepted
    stale_after_s: float = 0.1  # a pad whose newest reading is older than this is marked invalid in TactileFrame
    queue_size: int = 256  # TactileFrames buffered for read(); the oldest is dropped (and counted) when full
    zero_offset_file: str = ""  # .npz written by `adaptac-collect tactile-zero`; subtracted from every reading

    def __post_init__(self):
        _require(len(self.ports) >= 1, "tactile.gen1.ports: name at least one serial port")
        fingers = [f for p in self.ports for f in (p.finger_group_ee, p.finger_group_ff)]
        duplicates = sorted({f for f in fingers if fingers.count(f) > 1})
        _require(not duplicates, f"tactile.gen1.ports: finger(s) {duplicates} are assigned to more than one group")
        _require(self.idle_gap_s > 0 and self.stale_after_s > 0, "tactile.gen1: idle_gap_s and stale_after_s > 0")
        _require(self.queue_size >= 1, "tactile.gen1.queue_size must be >= 1")


def _default_gen3_modules() -> dict[str, str]:
    names = {"thumb": "Thumb", "index": "Index", "middle": "Middle", "ring": "Ring"}
    modules = {}
    for finger, vendor in names.items():
        modules[f"{finger}_tip"] = f"{vendor}-Tip"
        modules[f"{finger}_pulp"] = f"{vendor}-Middle"
    return modules


@dataclass(frozen=True)
class PaxiniGen3Config:
    """PaXini GEN3 (PX-6AX) sensors behind the High-Speed Communication Board, read through `paxini-sdk`."""

    port: str = "/dev/ttyUSB0"  # serial device of the High-Speed board
    baudrate: int = 921600  # the board's default rate
    # pad name (tactile_layout.PAD_NAMES) -> GEN3 module name (paxini_sdk.registers.MODULE_NAMES); pads left out
    # of the mapping stay invalid.
    pad_modules: dict[str, str] = field(default_factory=_default_gen3_modules)
    along_finger_axis: str = "y"  # sensor coordinate axis ("x" or "y") that runs along the finger towards the tip
    calibrate_on_start: bool = False  # let the board zero its own baseline at start (hand must be unloaded)
    stale_after_s: float = 0.1  # as for gen1
    queue_size: int = 256  # as for gen1
    zero_offset_file: str = ""  # as for gen1

    def __post_init__(self):
        unknown = sorted(set(self.pad_modules) - set(PAD_NAMES))
        _require(not unknown, f"tactile.gen3.pad_modules: unknown pad(s) {unknown}; pads are {PAD_NAMES}")
        _require(self.along_finger_axis in ("x", "y"), "tactile.gen3.along_finger_axis must be 'x' or 'y'")


TACTILE_BACKENDS = ("paxini_gen1", "paxini_gen3")


@dataclass(frozen=True)
class TactileConfig:
    backend: str = "paxini_gen1"  # "paxini_gen1" (3x5 pads over serial) or "paxini_gen3" (paxini-sdk)
    gen1: PaxiniGen1Config = field(default_factory=PaxiniGen1Config)  # used when backend is paxini_gen1
    gen3: PaxiniGen3Config = field(default_factory=PaxiniGen3Config)  # used when backend is paxini_gen3

    def __post_init__(self):
        _require(self.backend in TACTILE_BACKENDS, f"tactile.backend {self.backend!r} is not one of {TACTILE_BACKENDS}")


@dataclass(frozen=True)
class LeapHandConfig:
    """LEAP hand: 16 Dynamixel XC330 servos on one U2D2 (Protocol 2.0), motor k driving hand-model joint "k"."""

    port: str = "/dev/ttyUSB0"  # serial device of the U2D2
    baudrate: int = 4_000_000  # bus rate set in the servos
    side: str = "right"  # "right" or "left": which hand model gives the joint limits
    motor_ids: tuple[int, ...] = tuple(range(LEAP_NUM_MOTORS))  # Dynamixel id of the motor for joint "0".."15"
    kp: int = 600  # position P gain (register 84)
    ki: int = 0  # position I gain (register 82)
    kd: int = 200  # position D gain (register 80)
    side_joint_kp_scale: float = 0.75  # the MCP side joints get a softer P gain: kp * this
    side_joints: tuple[int, ...] = (0, 4, 8)  # joints that use the scaled P gain
    current_limit: int = 350  # register 102, units of the servo (mA on the XC330): 350 Lite, 550 Full
    comm_retries: int = 3  # a corrupt or missing reply is retried this many times before the read fails
    max_joint_velocity_rad_s: float = 8.0  # command rate limit; the URDF's velocity limit is 8.48 rad/s

    def __post_init__(self):
        _require(self.side in ("right", "left"), f"hand.side must be 'right' or 'left', got {self.side!r}")
        _require(len(self.motor_ids) == LEAP_NUM_MOTORS, f"hand.motor_ids needs {LEAP_NUM_MOTORS} ids")
        _require(len(set(self.motor_ids)) == LEAP_NUM_MOTORS, "hand.motor_ids must be distinct")
        _require(all(0 <= i < 253 for i in self.motor_ids), "hand.motor_ids must be Dynamixel ids 0..252")
        _require(all(0 <= j < LEAP_NUM_MOTORS for j in self.side_joints), "hand.side_joints must be joints 0..15")
        _require(0 < self.side_joint_kp_scale <= 1, "hand.side_joint_kp_scale must be in (0, 1]")
        _require(min(self.kp, self.ki, self.kd, self.current_limit) >= 0, "hand gains and current_limit must be >= 0")
        _require(self.comm_retries >= 0, "hand.comm_retries must be >= 0")
        _require(self.max_joint_velocity_rad_s > 0, "hand.max_joint_velocity_rad_s must be positive")


@dataclass(frozen=True)
class FlexivConfig:
    """Flexiv Rizon 4 through flexivrdk 1.x (non-real-time Cartesian motion-force mode)."""

    robot_sn: str = "Rizon4-000000"  # robot serial number, e.g. Rizon4-123456 (no spaces)
    network_interfaces: tuple[str, ...] = ()  # restrict RDK discovery to these host interfaces; () = all
    home_on_start: bool = True  # run the home plan after enabling
    home_plan: str = "PLAN-Home"  # plan name executed to home the arm
    zero_ft_sensor_on_start: bool = True  # run the ZeroFTSensor primitive (nothing may touch the arm)
    operational_timeout_s: float = 30.0  # how long Enable() may take to make the robot operational
    motion_timeout_s: float = 120.0  # how long homing / sensor zeroing may take
    command_rate_hz: float = 20.0  # TCP targets are streamed at this rate (5..30 Hz)
    state_rate_hz: float = 100.0  # read_state() delivers states at this rate (the RDK only caches the newest)
    max_linear_vel: float = 0.2  # m/s, passed to SendCartesianMotionForce (robot-side limit)
    max_angular_vel: float = 1.0  # rad/s, robot-side limit
    max_linear_acc: float = 0.2  # m/s^2, robot-side limit
    max_angular_acc: float = 0.2  # rad/s^2, robot-side limit
    workspace_lower_m: tuple[float, ...] = (0.2, -0.6, 0.02)  # TCP box (x, y, z) in the base frame, clamped
    workspace_upper_m: tuple[float, ...] = (0.9, 0.6, 0.8)

    def __post_init__(self):
        _require(" " not in self.robot_sn and self.robot_sn, "arm.robot_sn must be the serial without spaces")
        _require(5.0 <= self.command_rate_hz <= 30.0, f"arm.command_rate_hz must be 5..30, got {self.command_rate_hz}")
        _require(1.0 <= self.state_rate_hz <= 1000.0, f"arm.state_rate_hz must be 1..1000, got {self.state_rate_hz}")
        for name in ("max_linear_vel", "max_angular_vel", "max_linear_acc", "max_angular_acc"):
            _require(getattr(self, name) > 0, f"arm.{name} must be positive")
        _require(
            len(self.workspace_lower_m) == 3 and len(self.workspace_upper_m) == 3,
            "arm.workspace_lower_m and arm.workspace_upper_m need 3 numbers (x, y, z)",
        )
        _require(
            all(lo < hi for lo, hi in zip(self.workspace_lower_m, self.workspace_upper_m)),
            "arm.workspace_lower_m must be below arm.workspace_upper_m on every axis",
        )


@dataclass(frozen=True)
class SafetyConfig:
    command_timeout_s: float = 0.5  # no command for this long: the hand holds its position, the arm stops
    arm_max_linear_speed_m_s: float = 0.25  # host-side rate limit on streamed TCP targets
    arm_max_angular_speed_rad_s: float = 1.0  # host-side rate limit on streamed TCP orientation
    max_step_dt_s: float = 0.2  # a command after a pause moves at most this much time's worth of speed

    def __post_init__(self):
        _require(self.command_timeout_s > 0, "safety.command_timeout_s must be positive")
        _require(self.arm_max_linear_speed_m_s > 0 and self.arm_max_angular_speed_rad_s > 0, "safety speeds > 0")
        _require(self.max_step_dt_s > 0 and math.isfinite(self.max_step_dt_s), "safety.max_step_dt_s must be > 0")


@dataclass(frozen=True)
class RigConfig:
    name: str = "rig"  # recorded as the episode's rig name
    cameras: tuple[RealSenseConfig, ...] = ()  # RealSense cameras, each with a distinct name and serial
    tactile: TactileConfig | None = None  # tactile pads; omit for a rig without them
    hand: LeapHandConfig | None = None  # LEAP hand; omit for a rig without it
    arm: FlexivConfig | None = None  # Flexiv arm; omit for a rig without it
    safety: SafetyConfig = field(default_factory=SafetyConfig)

    def __post_init__(self):
        names = [c.name for c in self.cameras]
        _require(len(set(names)) == len(names), f"cameras: names must be distinct, got {names}")
        serials = [c.serial for c in self.cameras if c.serial]
        _require(len(set(serials)) == len(serials), f"cameras: serials must be distinct, got {serials}")


OPTIONAL_SECTIONS = (("tactile", TactileConfig), ("hand", LeapHandConfig), ("arm", FlexivConfig))


def load_rig_config(path: str | Path | None, overrides: list[str] | None = None) -> RigConfig:
    """Load a RigConfig from YAML/TOML (None = all defaults) with `key.sub=value` overrides."""
    data = config_io.apply_overrides(config_io.load_file(path) if path is not None else {}, overrides or [])
    # The optional sections are built on their own so that a bad value inside one is reported by its key.
    sections = {}
    for key, cls in OPTIONAL_SECTIONS:
        value = data.pop(key, None)
        if value is not None:
            if not isinstance(value, dict):
                raise config_io.ConfigError(f"{key}: expected a mapping of {cls.__name__} fields, got {value!r}")
            sections[key] = config_io.from_dict(cls, value, key)
    return dataclasses.replace(config_io.from_dict(RigConfig, data), **sections)


def build_real_devices(rig_yaml: str | Path, overrides: list[str] | None = None):
    """The real rig's drivers from a RIG.yaml, as an `adaptac_collect.session.rigs.Rig` (used by `--rig real`).

    Cameras are started here, because the rig's calibration record needs their intrinsics; the other devices are
    started by whoever uses the rig (the recorder starts every device; start() is idempotent).
    """
    from adaptac_collect.devices.flexiv import FlexivArm
    from adaptac_collect.devices.leap_dynamixel import LeapDynamixelHand
    from adaptac_collect.devices.paxini import make_tactile_sensor
    from adaptac_collect.devices.realsense import open_realsense_cameras
    from adaptac_collect.devices.rig import Rig, RigDevices

    config = load_rig_config(rig_yaml, overrides)
    hand = LeapDynamixelHand(config.hand, config.safety) if config.hand is not None else None
    arm = FlexivArm(config.arm, config.safety) if config.arm is not None else None
    tactile = make_tactile_sensor(config.tactile) if config.tactile is not None else None
    cameras = open_realsense_cameras(config.cameras) if config.cameras else []
    side = config.hand.side if config.hand is not None else "right"
    robot = {"rig_file": str(rig_yaml)}
    urdf = None
    if hand is not None:
        robot.update({"hand": f"leap_hand_{side}", "hand_model_sha256": hand.model.model_hash()})
        urdf = hand.model.urdf_xml()
    if arm is not None:
        robot["arm"] = f"Flexiv Rizon 4 {config.arm.robot_sn}"
    if tactile is not None:
        robot["tactile"] = config.tactile.backend
    devices = RigDevices(cameras={c.name: c for c in cameras}, tactile=tactile, hand=hand, arm=arm)
    return Rig(name=config.name, devices=devices, hand_side=side, hand_model_urdf=urdf, robot=robot)
