"""A behavioural stand-in for the flexivrdk 1.x Python module (the API of flexivrdk 1.6-1.9 on PyPI).

This is a small robot simulator, not a mock that returns what a test wants: `Robot` keeps the controller's state
machine (connected -> enabled -> operational; modes and which calls each mode allows; faults that block motion
until cleared; the E-stop), runs plans and primitives for a while (`busy()`), and moves the simulated TCP towards
the streamed Cartesian target under the limits passed with each `SendCartesianMotionForce`: position and orientation
each accelerate at most at `max_linear_acc` / `max_angular_acc` up to `max_linear_vel` / `max_angular_vel`, and brake
in time to stop on the target (integrated in MOTION_SUBSTEP_S steps; `Stop()` halts at once, without the real
controller's braking ramp). The peak speeds and accelerations it reached are kept for tests
(`peak_linear_speed`, ...), as is the TCP's path while streaming (`tcp_trace`). Calls that the real
RDK rejects raise the same exception types (RuntimeError for wrong mode / not operational, ValueError for bad
input). Everything a test needs to inspect is in the `FakeRobotWorld` (command log, stops, mode history).

Use: `world = FakeRobotWorld.create("Rizon4-123456")`, then `install(monkeypatch)` makes `import flexivrdk` load
this module.
"""

from __future__ import annotations

import enum
import math
import sys
import threading
import time
from dataclasses import dataclass, field

import numpy as np

__version__ = "1.9.4"  # the API generation this fake follows


class Mode(enum.Enum):
    UNKNOWN = 0
    IDLE = 1
    NRT_JOINT_IMPEDANCE = 2
    NRT_JOINT_POSITION = 3
    NRT_PLAN_EXECUTION = 4
    NRT_PRIMITIVE_EXECUTION = 5
    NRT_CARTESIAN_MOTION_FORCE = 6
    NRT_SUPER_PRIMITIVE = 7


class OperationalStatus(enum.Enum):
    UNKNOWN = 0
    READY = 1
    BOOTING = 2
    ESTOP_NOT_RELEASED = 3
    NOT_ENABLED = 4
    RELEASING_BRAKE = 5
    MINOR_FAULT = 6
    CRITICAL_FAULT = 7


HOME_TCP_POSE = (0.55, 0.0, 0.35, 0.0, 0.0, 1.0, 0.0)
HOME_Q = (0.0, -0.698, 0.0, 1.571, 0.0, 0.698, 0.0)
DOF = 7
MOTION_SUBSTEP_S = 0.002  # integration step of the simulated Cartesian motion
ARRIVAL_TOLERANCE = 1e-12  # m or rad: closer than this is "on the target"
RDK_DEFAULT_LIMITS = {"max_linear_vel": 0.5, "max_angular_vel": 1.0, "max_linear_acc": 2.0, "max_angular_acc": 5.0}


# -- quaternions (w, x, y, z) ------------------------------------------------------------------------------------------
def quaternion_multiply(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    aw, ax, ay, az = a
    bw, bx, by, bz = b
    return np.array(
        [
            aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
        ]
    )


def quaternion_conjugate(q: np.ndarray) -> np.ndarray:
    return np.array([q[0], -q[1], -q[2], -q[3]])


def rotation_vector(q: np.ndarray) -> np.ndarray:
    """Axis * angle (rad, <= pi) of a unit quaternion, along the shorter way round."""
    if q[0] < 0:
        q = -q
    sine = float(np.linalg.norm(q[1:]))
    if sine < 1e-15:
        return 2.0 * q[1:]
    return q[1:] / sine * (2.0 * math.atan2(sine, q[0]))


def quaternion_from_rotation_vector(r: np.ndarray) -> np.ndarray:
    angle = float(np.linalg.norm(r))
    if angle < 1e-15:
        return np.array([1.0, *(0.5 * r)])
    return np.array([math.cos(angle / 2), *(r / angle * math.sin(angle / 2))])


def accelerate_towards(error: np.ndarray, velocity: np.ndarray, max_speed: float, max_acc: float, dt: float):
    """One step of bang-bang motion with a speed cap and braking: returns (new velocity, displacement)."""
    distance = float(np.linalg.norm(error))
    speed = float(np.linalg.norm(velocity))
    if distance <= max(speed * dt, ARRIVAL_TOLERANCE) and speed <= max_acc * dt:
        return np.zeros(3), error.copy()  # stops on the target within this step
    # The fastest speed from which braking by max_acc * dt a step still stops within `distance`
    # (v = n * max_acc * dt covers max_acc * dt**2 * n * (n + 1) / 2 while braking), so it never overshoots.
    braking_steps = (math.sqrt(1.0 + 8.0 * distance / (max_acc * dt * dt)) - 1.0) / 2.0
    wanted_speed = min(max_speed, braking_steps * max_acc * dt)
    wanted = error / distance * wanted_speed if distance > 0 else np.zeros(3)
    change = wanted - velocity
    size = float(np.linalg.norm(change))
    if size > max_acc * dt:
        change *= max_acc * dt / size
    velocity = velocity + change
    return velocity, velocity * dt


@dataclass
class RobotStates:
    tcp_pose: list
    q: list
    dq: list
    tcp_vel: list
    ext_wrench_in_world: list
    ext_wrench_in_tcp: list
    flange_pose: list


@dataclass
class RobotInfo:
    serial_num: str
    model_name: str = "Rizon4"
    software_ver: str = "fake"
    DoF: int = DOF


@dataclass
class FakeRobotWorld:
    serial: str
    enable_delay_s: float = 0.05
    plan_duration_s: float = 0.1
    primitive_duration_s: float = 0.05
    plans: tuple[str, ...] = ("PLAN-Home",)
    fault_clearable: bool = True
    # simulation state
    connected: bool = True
    estop_released: bool = True
    fault: bool = False
    enabled_at: float | None = None
    mode: Mode = Mode.IDLE
    busy_until: float = 0.0
    tcp_pose: np.ndarray = field(default_factory=lambda: np.array([0.4, 0.1, 0.5, 0.0, 0.0, 1.0, 0.0]))
    q: np.ndarray = field(default_factory=lambda: np.zeros(DOF))
    ext_wrench: np.ndarray = field(default_factory=lambda: np.zeros(6))
    ft_zeroed: bool = False
    force_axes: list | None = None
    target: np.ndarray | None = None
    motion_limits: dict = field(default_factory=lambda: dict(RDK_DEFAULT_LIMITS))  # of the newest command
    linear_velocity: np.ndarray = field(default_factory=lambda: np.zeros(3))  # m/s, base frame
    angular_velocity: np.ndarray = field(default_factory=lambda: np.zeros(3))  # rad/s, base frame
    last_step_s: float = field(default_factory=time.monotonic)
    pending_home: bool = False
    # what tests inspect
    calls: list = field(default_factory=list)  # (method name, monotonic time)
    commands: list = field(default_factory=list)  # (monotonic time, pose (7,), kwargs)
    modes: list = field(default_factory=list)
    stops: int = 0
    tcp_trace: list = field(default_factory=list)  # (monotonic time, pose (7,)) after each simulated stretch of motion
    peak_linear_speed: float = 0.0
    peak_angular_speed: float = 0.0
    peak_linear_acc: float = 0.0
    peak_angular_acc: float = 0.0
    lock: threading.RLock = field(default_factory=threading.RLock)

    _registry = {}

    @classmethod
    def create(cls, serial: str, **kwargs) -> FakeRobotWorld:
        world = cls(serial, **kwargs)
        cls._registry[serial] = world
        return world

    # -- test hooks ----------------------------------------------------------------------------------------------------
    def inject_fault(self) -> None:
        with self.lock:
            self.fault = True
            self.target = None
            self.mode = Mode.IDLE

    def press_estop(self) -> None:
        with self.lock:
            self.estop_released = False
            self.enabled_at = None
            self.target = None
            self.mode = Mode.IDLE

    def release_estop(self) -> None:
        with self.lock:
            self.estop_released = True

    def disconnect(self) -> None:
        with self.lock:
            self.connected = False

    def place_tcp(self, pose) -> None:
        """Put the TCP somewhere else while the arm is not streaming (an operator moved it in hand-guiding)."""
        with self.lock:
            if self.target is not None:
                raise RuntimeError("place_tcp: the arm is following a streamed target; stop it first")
            self.tcp_pose = np.array(pose, dtype=np.float64)
            self.linear_velocity[:] = 0.0
            self.angular_velocity[:] = 0.0

    # -- simulation ----------------------------------------------------------------------------------------------------
    def operational(self, now: float) -> bool:
        return (
            self.connected
            and self.estop_released
            and not self.fault
            and self.enabled_at is not None
            and now >= self.enabled_at + self.enable_delay_s
        )

    def step(self, now: float) -> None:
        dt = max(0.0, now - self.last_step_s)
        self.last_step_s = now
        if self.pending_home and now >= self.busy_until:
            self.tcp_pose = np.array(HOME_TCP_POSE)
            self.q = np.array(HOME_Q)
            self.pending_home = False
        if self.target is None or not self.operational(now) or self.mode != Mode.NRT_CARTESIAN_MOTION_FORCE:
            self.linear_velocity[:] = 0.0
            self.angular_velocity[:] = 0.0
            return
        substeps = math.ceil(dt / MOTION_SUBSTEP_S) if dt > 0 else 0
        for _ in range(substeps):
            self._move(dt / substeps)
        self.tcp_trace.append((now, self.tcp_pose.copy()))

    def _move(self, dt: float) -> None:
        limits, target = self.motion_limits, self.target
        velocity, displacement = accelerate_towards(
            target[:3] - self.tcp_pose[:3], self.linear_velocity, limits["max_linear_vel"], limits["max_linear_acc"], dt
        )
        self.peak_linear_acc = max(self.peak_linear_acc, float(np.linalg.norm(velocity - self.linear_velocity)) / dt)
        self.peak_linear_speed = max(self.peak_linear_speed, float(np.linalg.norm(displacement)) / dt)
        self.linear_velocity = velocity
        self.tcp_pose[:3] += displacement
        if not velocity.any():
            self.tcp_pose[:3] = target[:3]
        orientation = self.tcp_pose[3:]
        error = rotation_vector(quaternion_multiply(target[3:], quaternion_conjugate(orientation)))
        spin, turn = accelerate_towards(
            error, self.angular_velocity, limits["max_angular_vel"], limits["max_angular_acc"], dt
        )
        self.peak_angular_acc = max(self.peak_angular_acc, float(np.linalg.norm(spin - self.angular_velocity)) / dt)
        self.peak_angular_speed = max(self.peak_angular_speed, float(np.linalg.norm(turn)) / dt)
        self.angular_velocity = spin
        if spin.any():
            turned = quaternion_multiply(quaternion_from_rotation_vector(turn), orientation)
            self.tcp_pose[3:] = turned / np.linalg.norm(turned)
        else:
            self.tcp_pose[3:] = target[3:]

    def log(self, name: str) -> None:
        self.calls.append((name, time.monotonic()))


def _world_or_raise(robot) -> FakeRobotWorld:
    world = robot._world
    if not world.connected:
        raise RuntimeError(f"[flexiv::rdk::Robot] connection with robot {world.serial} lost")
    return world


class Robot:
    def __init__(self, robot_sn: str, network_interface_whitelist: list | None = None, verbose: bool = True):
        if " " in robot_sn:
            raise ValueError("[flexiv::rdk::Robot] Invalid format of robot serial number, remove spaces")
        world = FakeRobotWorld._registry.get(robot_sn)
        if world is None:
            raise RuntimeError(f"[flexiv::rdk::Robot] Failed to establish connection with {robot_sn}: not found")
        self._world = world
        world.log("Robot")

    # -- status --------------------------------------------------------------------------------------------------------
    def connected(self) -> bool:
        return self._world.connected

    def fault(self) -> bool:
        return _world_or_raise(self).fault

    def estop_released(self) -> bool:
        return _world_or_raise(self).estop_released

    def operational(self) -> bool:
        return _world_or_raise(self).operational(time.monotonic())

    def operational_status(self) -> OperationalStatus:
        world = _world_or_raise(self)
        if not world.estop_released:
            return OperationalStatus.ESTOP_NOT_RELEASED
        if world.fault:
            return OperationalStatus.MINOR_FAULT
        if world.enabled_at is None:
            return OperationalStatus.NOT_ENABLED
        if not world.operational(time.monotonic()):
            return OperationalStatus.RELEASING_BRAKE
        return OperationalStatus.READY

    def busy(self) -> bool:
        world = _world_or_raise(self)
        with world.lock:
            world.step(time.monotonic())
            return time.monotonic() < world.busy_until

    def mode(self) -> Mode:
        return _world_or_raise(self).mode

    def info(self) -> RobotInfo:
        return RobotInfo(serial_num=_world_or_raise(self).serial)

    def states(self) -> RobotStates:
        world = _world_or_raise(self)
        with world.lock:
            world.step(time.monotonic())
            pose = world.tcp_pose.tolist()
            return RobotStates(
                pose,
                world.q.tolist(),
                [0.0] * DOF,
                [0.0] * 6,
                world.ext_wrench.tolist(),
                world.ext_wrench.tolist(),
                pose,
            )

    # -- control -------------------------------------------------------------------------------------------------------
    def ClearFault(self, timeout_sec: int = 30) -> bool:  # noqa: N802 - the RDK's name
        world = _world_or_raise(self)
        with world.lock:
            world.log("ClearFault")
            if world.fault and world.fault_clearable:
                world.fault = False
                world.enabled_at = None  # a cleared robot must be enabled again
            return not world.fault

    def Enable(self) -> None:  # noqa: N802
        world = _world_or_raise(self)
        with world.lock:
            world.log("Enable")
            if not world.estop_released:
                raise RuntimeError("[flexiv::rdk::Robot] E-stop is not released")
            if world.fault:
                raise RuntimeError("[flexiv::rdk::Robot] Fault occurred on the robot, clear it first")
            world.enabled_at = time.monotonic()

    def Stop(self) -> None:  # noqa: N802
        world = _world_or_raise(self)
        with world.lock:
            world.log("Stop")
            world.stops += 1
            world.target = None
            world.mode = Mode.IDLE
            world.busy_until = 0.0

    def _require_operational(self, world: FakeRobotWorld) -> None:
        if not world.operational(time.monotonic()):
            raise RuntimeError("[flexiv::rdk::Robot] Robot is not operational")

    def _require_mode(self, world: FakeRobotWorld, mode: Mode, call: str) -> None:
        if world.mode != mode:
            raise RuntimeError(f"[flexiv::rdk::Robot] {call}: robot is not in the correct control mode ({mode.name})")

    def SwitchMode(self, mode: Mode) -> None:  # noqa: N802
        world = _world_or_raise(self)
        if not isinstance(mode, Mode):
            raise TypeError(f"SwitchMode(): incompatible argument {mode!r}")
        with world.lock:
            world.log("SwitchMode")
            self._require_operational(world)
            world.mode = mode
            world.modes.append(mode)
            world.target = None
            world.force_axes = None

    def ExecutePlan(self, name, continue_exec: bool = False, block_until_started: bool = True) -> None:  # noqa: N802
        world = _world_or_raise(self)
        with world.lock:
            world.log("ExecutePlan")
            self._require_mode(world, Mode.NRT_PLAN_EXECUTION, "ExecutePlan")
            self._require_operational(world)
            if name not in world.plans:
                raise RuntimeError(f"[flexiv::rdk::Robot] plan {name!r} does not exist")
            world.busy_until = time.monotonic() + world.plan_duration_s
            world.pending_home = name == "PLAN-Home"

    def ExecutePrimitive(  # noqa: N802
        self, primitive_name: str, input_params: dict, block_until_started: bool = True
    ) -> None:
        world = _world_or_raise(self)
        with world.lock:
            world.log("ExecutePrimitive")
            self._require_mode(world, Mode.NRT_PRIMITIVE_EXECUTION, "ExecutePrimitive")
            self._require_operational(world)
            if primitive_name != "ZeroFTSensor":
                raise RuntimeError(f"[flexiv::rdk::Robot] unknown primitive {primitive_name!r}")
            if not isinstance(input_params, dict):
                raise TypeError("ExecutePrimitive(): input_params must be a dict")
            world.busy_until = time.monotonic() + world.primitive_duration_s
            world.ft_zeroed = True

    def SetForceControlAxis(self, enabled_axes, max_linear_vel=(1.0, 1.0, 1.0)) -> None:  # noqa: N802
        world = _world_or_raise(self)
        with world.lock:
            world.log("SetForceControlAxis")
            self._require_mode(world, Mode.NRT_CARTESIAN_MOTION_FORCE, "SetForceControlAxis")
            if len(enabled_axes) != 6 or len(max_linear_vel) != 3:
                raise ValueError("SetForceControlAxis(): enabled_axes needs 6 flags, max_linear_vel 3 values")
            world.force_axes = [bool(a) for a in enabled_axes]

    def SendCartesianMotionForce(  # noqa: N802
        self,
        pose,
        wrench=(0.0, 0.0, 0.0, 0.0, 0.0, 0.0),
        velocity=(0.0, 0.0, 0.0, 0.0, 0.0, 0.0),
        max_linear_vel: float = 0.5,
        max_angular_vel: float = 1.0,
        max_linear_acc: float = 2.0,
        max_angular_acc: float = 5.0,
    ) -> None:
        world = _world_or_raise(self)
        pose = [float(v) for v in pose]
        if len(pose) != 7 or len(wrench) != 6 or len(velocity) != 6:
            raise ValueError("SendCartesianMotionForce(): pose needs 7 values, wrench and velocity 6")
        if min(max_linear_vel, max_angular_vel, max_linear_acc, max_angular_acc) <= 0:
            raise ValueError("SendCartesianMotionForce(): the last 4 input parameters must be positive")
        if not all(math.isfinite(v) for v in pose):
            raise ValueError("SendCartesianMotionForce(): pose contains NaN or inf")
        with world.lock:
            self._require_mode(world, Mode.NRT_CARTESIAN_MOTION_FORCE, "SendCartesianMotionForce")
            self._require_operational(world)
            world.step(time.monotonic())
            world.target = np.array(pose)
            world.motion_limits = {
                "max_linear_vel": float(max_linear_vel),
                "max_angular_vel": float(max_angular_vel),
                "max_linear_acc": float(max_linear_acc),
                "max_angular_acc": float(max_angular_acc),
            }
            world.commands.append(
                (
                    time.monotonic(),
                    np.array(pose),
                    {
                        "max_linear_vel": max_linear_vel,
                        "max_angular_vel": max_angular_vel,
                        "max_linear_acc": max_linear_acc,
                        "max_angular_acc": max_angular_acc,
                        "wrench": list(wrench),
                    },
                )
            )


def install(monkeypatch) -> None:
    """Make `import flexivrdk` return this module for the duration of a test."""
    monkeypatch.setitem(sys.modules, "flexivrdk", sys.modules[__name__])


def reset() -> None:
    FakeRobotWorld._registry.clear()
