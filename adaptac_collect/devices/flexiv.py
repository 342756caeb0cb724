"""Flexiv Rizon 4 through the Flexiv RDK Python API (extra `flexiv`).

Supported: flexivrdk 1.6 to 1.9.x, the single-arm PascalCase API (`Robot(serial)`, `Enable`, `operational`,
`SwitchMode(Mode.X)`, `ExecutePlan`, `ExecutePrimitive(name, params)`, `SetForceControlAxis`,
`SendCartesianMotionForce(pose, wrench, max_linear_vel=..., max_angular_vel=..., max_linear_acc=...,
max_angular_acc=...)`, `states()` with `tcp_pose`, `q`, `ext_wrench_in_world`). The limits are passed by keyword
because 1.9 inserted a `velocity` argument after `wrench`. flexivrdk 2.x (joint groups, `NrtCartesianCmd`) is
detected and refused with a message; flexivrdk publishes wheels for CPython 3.10 / 3.12 only, not 3.11.

Sequence in `start()`: connect, clear a fault if there is one, refuse while the E-stop is pressed, Enable and wait
until operational, optionally home (`PLAN-Home` in NRT_PLAN_EXECUTION) and zero the force-torque sensor
(`ZeroFTSensor` primitive), then NRT_CARTESIAN_MOTION_FORCE with force control off on all axes (pure motion).

`command_tcp` only records the newest target (validated, unit quaternion, clamped into the workspace box). A
streaming thread sends it at `command_rate_hz` (5..30 Hz), each step rate-limited host-side by
`SafetyConfig.arm_max_*_speed` (timed by `limiter_clock`) on top of the robot-side velocity/acceleration limits.
The thread also watches for faults and the E-stop: while either is active nothing is sent and `command_tcp` raises
`DeviceError`;
`clear_fault()` recovers. A watchdog stops the arm (`Stop()`) when no command has arrived for
`SafetyConfig.command_timeout_s`; the next command re-enters the streaming mode from the pose the arm is at.

The tests drive this module against `tests/fakes/flexivrdk_fake.py`, a behavioural stand-in for the 1.x module
(state machine, modes, busy plans, faults, E-stop, a TCP that moves under the commanded velocity and acceleration
limits) installed as
`sys.modules['flexivrdk']`, because no wheel exists for the project's Python 3.11.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable

import numpy as np

from adaptac_collect import clock
from adaptac_collect.devices.base import Arm, ArmState, DeviceDisconnected, DeviceError, DeviceTimeout
from adaptac_collect.devices.real_config import FlexivConfig, SafetyConfig
from adaptac_collect.devices.safety import PoseRateLimiter, Watchdog, WorkspaceBox, normalized_pose

FLEXIV_EXTRA_HINT = (
    "pip install 'adaptac[flexiv]' (flexivrdk>=1.6,<2; wheels exist for CPython 3.10 and 3.12, not 3.11)"
)
HOME_PLAN_TIMEOUT_HINT = "check the robot's plan list in Flexiv Elements"
ZERO_FT_PRIMITIVE = "ZeroFTSensor"
PURE_MOTION_AXES = [False] * 6
ZERO_WRENCH = [0.0] * 6
POLL_INTERVAL_S = 0.02


def _import_flexivrdk():
    try:
        import flexivrdk
    except ImportError as exc:
        raise ImportError(f"the Flexiv driver needs flexivrdk: {FLEXIV_EXTRA_HINT}") from exc
    if hasattr(flexivrdk, "JointGroup") or hasattr(flexivrdk, "NrtCartesianCmd"):
        version = getattr(flexivrdk, "__version__", "2.x")
        raise ImportError(
            f"flexivrdk {version} uses the 2.x joint-group API, which this driver does not support; "
            "install 'flexivrdk>=1.6,<2'"
        )
    return flexivrdk


class FlexivArm(Arm):
    name = "flexiv_rizon4"

    def __init__(
        self,
        config: FlexivConfig,
        safety: SafetyConfig | None = None,
        sleep: Callable = time.sleep,
        limiter_clock: Callable[[], float] = time.monotonic,
    ):
        """`limiter_clock` (seconds) times the host-side rate limiter's steps: the time between two streamed targets
        is what bounds their distance. Tests pass (or set, before start()) a deterministic clock to get exact steps;
        pacing, the watchdog and the state stamps always use the real clocks."""
        self.config = config
        self.safety = safety or SafetyConfig()
        self._sleep = sleep
        self.limiter_clock = limiter_clock
        self._rdk = None
        self._robot = None
        self._lock = threading.RLock()
        self._workspace = WorkspaceBox(config.workspace_lower_m, config.workspace_upper_m)
        self._limiter = PoseRateLimiter(
            self.safety.arm_max_linear_speed_m_s, self.safety.arm_max_angular_speed_rad_s, self.safety.max_step_dt_s
        )
        self._watchdog = Watchdog(self.safety.command_timeout_s, self._watchdog_stop)
        self._target: np.ndarray | None = None
        self._streaming = False  # in NRT_CARTESIAN_MOTION_FORCE and allowed to send
        self._problem: str | None = None  # fault / E-stop / lost connection, as a message
        self._next_state_ns = 0  # when read_state() may deliver the next state
        self._stop_thread = threading.Event()
        self._thread: threading.Thread | None = None
        self.sent = 0  # commands sent to the robot
        self.watchdog_stops = 0

    # -- lifecycle -----------------------------------------------------------------------------------------------------
    def start(self) -> None:
        if self._robot is not None:
            return
        rdk = _import_flexivrdk()
        self._rdk = rdk
        try:
            robot = rdk.Robot(self.config.robot_sn, list(self.config.network_interfaces))
        except Exception as exc:
            raise DeviceError(
                f"Flexiv: cannot connect to {self.config.robot_sn} ({exc}); check the serial number, the network "
                "cable and arm.network_interfaces"
            ) from exc
        self._robot = robot
        try:
            self._bring_up(home=self.config.home_on_start, zero_ft=self.config.zero_ft_sensor_on_start)
        except Exception:
            self._stop_robot_quietly()
            self._robot = None
            raise
        self._thread = threading.Thread(target=self._stream, name="flexiv-stream", daemon=True)
        self._thread.start()
        self._watchdog.start()

    def _bring_up(self, home: bool, zero_ft: bool) -> None:
        robot, rdk = self._robot, self._rdk
        if robot.fault() and not robot.ClearFault():
            raise DeviceError("Flexiv: the robot has a fault that cannot be cleared; check Flexiv Elements")
        if not robot.estop_released():
            raise DeviceError("Flexiv: the E-stop is pressed; release it and start again")
        robot.Enable()
        self._wait(robot.operational, self.config.operational_timeout_s, "become operational after Enable()")
        if home:
            robot.SwitchMode(rdk.Mode.NRT_PLAN_EXECUTION)
            robot.ExecutePlan(self.config.home_plan)
            self._wait(lambda: not robot.busy(), self.config.motion_timeout_s, f"finish {self.config.home_plan}")
        if zero_ft:
            robot.SwitchMode(rdk.Mode.NRT_PRIMITIVE_EXECUTION)
            robot.ExecutePrimitive(ZERO_FT_PRIMITIVE, {})
            self._wait(lambda: not robot.busy(), self.config.motion_timeout_s, "zero the force-torque sensor")
        self._enter_streaming()

    def _wait(self, condition: Callable[[], bool], timeout_s: float, what: str) -> None:
        deadline = time.monotonic() + timeout_s
        while not condition():
            if self._robot.fault():
                raise DeviceError(f"Flexiv: a fault occurred while waiting to {what}")
            if not self._robot.estop_released():
                raise DeviceError(f"Flexiv: the E-stop was pressed while waiting to {what}")
            if time.monotonic() > deadline:
                status = getattr(self._robot, "operational_status", lambda: "unknown")()
                raise DeviceTimeout(f"Flexiv: the robot did not {what} within {timeout_s:.0f} s (status {status})")
            self._sleep(POLL_INTERVAL_S)

    def _enter_streaming(self) -> None:
        with self._lock:
            self._robot.SwitchMode(self._rdk.Mode.NRT_CARTESIAN_MOTION_FORCE)
            self._robot.SetForceControlAxis(PURE_MOTION_AXES)
            current = np.asarray(self._robot.states().tcp_pose, dtype=np.float64)
            self._limiter.reset(current, self.limiter_clock())
            self._target = None
            self._streaming = True

    def close(self) -> None:
        self._watchdog.stop()
        self._stop_thread.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
            self._thread = None
        with self._lock:
            if self._robot is not None:
                self._stop_robot_quietly()
                self._robot = None
            self._streaming = False

    def _stop_robot_quietly(self) -> None:
        try:
            self._robot.Stop()
        except Exception:  # noqa: BLE001 - the connection may be gone; the robot stops on its own then
            pass

    # -- streaming -----------------------------------------------------------------------------------------------------
    def _check_health(self) -> str | None:
        robot = self._robot
        if not robot.connected():
            return f"Flexiv: lost the connection to {self.config.robot_sn}"
        if not robot.estop_released():
            return "Flexiv: the E-stop is pressed; release it, then call clear_fault()"
        if robot.fault():
            return "Flexiv: the robot reported a fault; call clear_fault() (or clear it in Flexiv Elements)"
        return None

    def _stream(self) -> None:
        period = 1.0 / self.config.command_rate_hz
        next_tick = time.monotonic()
        while not self._stop_thread.is_set():
            next_tick += period
            with self._lock:
                try:
                    problem = self._check_health()
                    if problem is not None:
                        self._problem = problem
                        self._streaming = False
                    elif self._streaming and self._target is not None:
                        pose = self._limiter.limit(self._target, self.limiter_clock())
                        self._robot.SendCartesianMotionForce(
                            pose.tolist(),
                            ZERO_WRENCH,
                            max_linear_vel=self.config.max_linear_vel,
                            max_angular_vel=self.config.max_angular_vel,
                            max_linear_acc=self.config.max_linear_acc,
                            max_angular_acc=self.config.max_angular_acc,
                        )
                        self.sent += 1
                except Exception as exc:  # noqa: BLE001 - the RDK raises RuntimeError on mode / state problems
                    self._problem = f"Flexiv: sending the TCP target failed ({exc})"
                    self._streaming = False
            delay = next_tick - time.monotonic()
            if delay < 0:
                next_tick = time.monotonic()  # fell behind: do not burst to catch up
            self._stop_thread.wait(max(0.0, delay))

    def _watchdog_stop(self) -> None:
        """No command for `command_timeout_s`: stop the arm where it is."""
        with self._lock:
            if self._robot is None or not self._streaming:
                return
            self._streaming = False
            self._target = None
            self._robot.Stop()
            self.watchdog_stops += 1

    # -- Arm interface -------------------------------------------------------------------------------------------------
    def command_tcp(self, tcp_pose: np.ndarray) -> np.ndarray:
        if self._robot is None:
            raise DeviceDisconnected("Flexiv arm is not started or was closed")
        pose = self._workspace.clamp_pose(normalized_pose(tcp_pose))
        with self._lock:
            if self._problem is not None:
                raise DeviceError(self._problem)
            if not self._streaming:  # stopped by the watchdog: resume from where the arm is
                self._enter_streaming()
            self._target = pose
        self._watchdog.kick()
        return pose

    def read_state(self, timeout_s: float) -> ArmState:
        """The newest state, at `state_rate_hz`: the RDK caches only its latest state, so reads are paced (an
        unpaced reader would spin, flood the recorder and starve the command thread of the driver lock)."""
        if self._robot is None:
            raise DeviceDisconnected("Flexiv arm is not started or was closed")
        period_ns = int(1e9 / self.config.state_rate_hz)
        now = clock.now_ns()
        if self._next_state_ns == 0:
            self._next_state_ns = now
        wait_s = (self._next_state_ns - now) / 1e9
        if wait_s > timeout_s:
            time.sleep(max(0.0, timeout_s))
            raise DeviceTimeout(f"Flexiv: no new state within {timeout_s} s")
        if wait_s > 0:
            time.sleep(wait_s)
        self._next_state_ns = max(self._next_state_ns + period_ns, clock.now_ns() - period_ns)
        with self._lock:
            if not self._robot.connected():
                raise DeviceDisconnected(f"Flexiv: lost the connection to {self.config.robot_sn}")
            states = self._robot.states()
            host = clock.now_ns()
            return ArmState(
                np.asarray(states.tcp_pose, dtype=np.float64),
                np.asarray(states.q, dtype=np.float64),
                np.asarray(states.ext_wrench_in_world, dtype=np.float64),
                host,
                host,
            )

    @property
    def problem(self) -> str | None:
        """The active fault / E-stop message, or None while the arm is healthy."""
        return self._problem

    def clear_fault(self) -> None:
        """Clear a fault (after the E-stop was released), enable again and resume streaming."""
        if self._robot is None:
            raise DeviceDisconnected("Flexiv arm is not started or was closed")
        with self._lock:
            self._bring_up(home=False, zero_ft=False)
            self._problem = None
        self._watchdog.disarm()
