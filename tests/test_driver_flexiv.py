"""Flexiv driver against the behavioural flexivrdk 1.x fake (tests/fakes/flexivrdk_fake.py)."""

from __future__ import annotations

import sys
import time
import types

import numpy as np
import pytest
from fakes import flexivrdk_fake
from fakes.flexivrdk_fake import HOME_TCP_POSE, FakeRobotWorld, Mode

from adaptac_collect.devices.base import DeviceError
from adaptac_collect.devices.flexiv import FlexivArm
from adaptac_collect.devices.real_config import FlexivConfig, SafetyConfig
from adaptac_collect.devices.safety import UnsafeCommandError

SERIAL = "Rizon4-123456"
LIMITER_STEP_S = 0.05  # what the stepping clock advances per rate-limiter step (one 20 Hz stream period)
EXACT = 1e-12  # m / rad: floating-point noise only


@pytest.fixture
def world(monkeypatch):
    flexivrdk_fake.reset()
    flexivrdk_fake.install(monkeypatch)
    return FakeRobotWorld.create(SERIAL)


def _arm(rate_hz=30.0, timeout_s=5.0, linear=0.25, angular=1.0, limiter_clock=time.monotonic, **config):
    return FlexivArm(
        FlexivConfig(robot_sn=SERIAL, command_rate_hz=rate_hz, **config),
        SafetyConfig(command_timeout_s=timeout_s, arm_max_linear_speed_m_s=linear, arm_max_angular_speed_rad_s=angular),
        limiter_clock=limiter_clock,
    )


class SteppingClock:
    """A clock that advances by `step_s` each time it is read (0 freezes it): every rate-limiter step then spans
    exactly `step_s`, however the stream thread happens to be scheduled."""

    def __init__(self, step_s: float):
        self.step_s = step_s
        self.now_s = 0.0

    def __call__(self) -> float:
        self.now_s += self.step_s
        return self.now_s


def _rotated_about(axis: str, angle_rad: float, quaternion) -> np.ndarray:
    """quaternion (w, x, y, z) turned by angle_rad about a base-frame axis."""
    half = angle_rad / 2
    w, v = np.cos(half), np.sin(half) * np.eye(3)["xyz".index(axis)]
    q = np.asarray(quaternion, dtype=np.float64)
    turned = np.concatenate([[w * q[0] - v @ q[1:]], w * q[1:] + q[0] * v + np.cross(v, q[1:])])
    return turned if turned[0] >= 0 else -turned


def _same_pose(a, b) -> bool:
    """Equal poses to floating-point noise; q and -q are the same orientation."""
    a, b = np.asarray(a), np.asarray(b)
    same_orientation = min(np.abs(a[3:] - b[3:]).max(), np.abs(a[3:] + b[3:]).max()) <= EXACT
    return bool(np.abs(a[:3] - b[:3]).max() <= EXACT and same_orientation)


def _angle_between(q1, q2) -> float:
    return 2.0 * float(np.arccos(min(1.0, abs(float(np.dot(q1, q2))))))


def _command_until(arm, target, condition, timeout_s=20.0):
    """Keep sending `target` (as a teleop loop would) until `condition()`; False if it never came."""
    deadline = time.monotonic() + timeout_s
    while not condition():
        if time.monotonic() > deadline:
            return False
        arm.command_tcp(target)
        time.sleep(0.005)
    return True


def _wait_until(condition, timeout_s=3.0):
    deadline = time.monotonic() + timeout_s
    while not condition():
        if time.monotonic() > deadline:
            return False
        time.sleep(0.01)
    return True


def test_start_enables_homes_zeroes_and_enters_motion_force(world):
    world.fault = True  # a stale fault from the last session is cleared first
    with _arm() as arm:
        names = [name for name, _ in world.calls]
        order = [
            names.index(n) for n in ("ClearFault", "Enable", "ExecutePlan", "ExecutePrimitive", "SetForceControlAxis")
        ]
        assert order == sorted(order)
        assert world.modes == [Mode.NRT_PLAN_EXECUTION, Mode.NRT_PRIMITIVE_EXECUTION, Mode.NRT_CARTESIAN_MOTION_FORCE]
        assert world.ft_zeroed and world.force_axes == [False] * 6
        state = arm.read_state(timeout_s=1.0)
        np.testing.assert_allclose(state.tcp_pose, HOME_TCP_POSE)  # the home plan ran to the end
        assert state.joint_positions.shape == (7,) and state.external_wrench.shape == (6,)
        assert state.host_time_ns == state.device_time_ns
    assert world.stops >= 1  # close() stops the arm


def test_start_refuses_with_estop_pressed_and_unknown_serial(world):
    world.estop_released = False
    with pytest.raises(DeviceError, match="E-stop"):
        _arm().start()
    world.estop_released = True
    with pytest.raises(DeviceError, match="Rizon4-999999"):
        FlexivArm(FlexivConfig(robot_sn="Rizon4-999999")).start()


def test_streams_the_newest_target_in_exact_speed_limited_steps(world):
    linear, angular = 0.25, 1.0
    clock = SteppingClock(LIMITER_STEP_S)
    limits = dict(max_linear_vel=0.3, max_angular_vel=1.0, max_linear_acc=0.5, max_angular_acc=1.0)
    with _arm(rate_hz=20.0, linear=linear, angular=angular, limiter_clock=clock, **limits) as arm:
        start = arm.read_state(1.0).tcp_pose
        target = start.copy()
        target[0] += 0.08
        target[3:] = _rotated_about("z", 0.22, start[3:])
        # The target is re-sent every 5 ms; the robot gets one rate-limited step of the newest target per stream tick.
        assert _command_until(arm, target, lambda: len(world.commands) >= 10)
        assert _command_until(arm, target, lambda: _same_pose(arm.read_state(1.0).tcp_pose, target))
        final = arm.read_state(1.0).tcp_pose
    poses = np.array([pose for _, pose, _ in world.commands])
    assert len(poses) == arm.sent  # every command the driver counted reached the robot, and nothing else did
    linear_step, angular_step = linear * LIMITER_STEP_S, angular * LIMITER_STEP_S  # 12.5 mm, 0.05 rad
    for k, pose in enumerate(poses, start=1):
        expected_x = start[0] + min(k * linear_step, 0.08)
        np.testing.assert_allclose(pose[:3], [expected_x, start[1], start[2]], rtol=0, atol=EXACT)
        assert _angle_between(start[3:], pose[3:]) == pytest.approx(min(k * angular_step, 0.22), abs=1e-9)
    reached = [k for k, pose in enumerate(poses, start=1) if _same_pose(pose, target)]
    assert reached[0] == 7 and reached == list(range(7, len(poses) + 1))  # 0.08 m at 12.5 mm a step, then stays
    assert all(kw == {**limits, "wrench": [0.0] * 6} for _, _, kw in world.commands)  # the robot-side limits
    assert _same_pose(final, target)  # the simulated TCP got there


def test_robot_side_limits_hold_on_the_simulated_tcp(world):
    """The fake moves its TCP under the velocity and acceleration limits each command carries, so the TCP's
    motion shows whether the driver passes the configured limits (the RDK defaults are 2.5-10x higher)."""
    limits = dict(max_linear_vel=0.1, max_angular_vel=0.5, max_linear_acc=0.3, max_angular_acc=0.8)
    lower, upper = (0.3, -0.2, 0.1), (0.6, 0.12, 0.5)
    with _arm(rate_hz=20.0, workspace_lower_m=lower, workspace_upper_m=upper, **limits) as arm:
        start = arm.read_state(1.0).tcp_pose
        far = start.copy()
        far[:3] = (2.0, 1.0, -1.0)  # far outside the workspace: clamped to its corner (0.6, 0.12, 0.1)
        far[3:] = _rotated_about("x", 0.6, start[3:])
        clamped = far.copy()
        clamped[:3] = (upper[0], upper[1], lower[2])
        assert _command_until(arm, far, lambda: _same_pose(arm.read_state(1.0).tcp_pose, clamped))
    tolerance = 1e-9  # floating point
    assert world.peak_linear_speed <= limits["max_linear_vel"] + tolerance
    assert world.peak_angular_speed <= limits["max_angular_vel"] + tolerance
    assert world.peak_linear_acc <= limits["max_linear_acc"] + tolerance
    assert world.peak_angular_acc <= limits["max_angular_acc"] + tolerance
    # the limits were what bounded the motion (the host-side limiter alone would allow 0.25 m/s and 1 rad/s)
    assert world.peak_linear_speed > 0.99 * limits["max_linear_vel"]
    assert world.peak_angular_speed > 0.99 * limits["max_angular_vel"]
    path = np.array([pose[:3] for _, pose in world.tcp_trace])
    overshoot_m = 1e-5  # the fake's 2 ms integration steps, braking onto a target just stopped at the corner
    assert np.all(path >= np.array(lower) - overshoot_m) and np.all(path <= np.array(upper) + overshoot_m)
    assert all(kw == {**limits, "wrench": [0.0] * 6} for _, _, kw in world.commands)


def test_workspace_clamp_and_bad_poses(world):
    with _arm(workspace_lower_m=(0.3, -0.2, 0.1), workspace_upper_m=(0.6, 0.2, 0.5)) as arm:
        far = np.array([2.0, 0.0, -1.0, 0.0, 0.0, 1.0, 0.0])
        for _ in range(60):
            arm.command_tcp(far)
            time.sleep(0.01)
        assert _wait_until(lambda: len(world.commands) > 5)
        for _, pose, _ in world.commands:
            assert 0.3 - 1e-9 <= pose[0] <= 0.6 + 1e-9 and 0.1 - 1e-9 <= pose[2] <= 0.5 + 1e-9
        with pytest.raises(UnsafeCommandError, match="quaternion"):
            arm.command_tcp(np.array([0.5, 0, 0.3, 1.0, 1.0, 0.0, 0.0]))
        with pytest.raises(UnsafeCommandError, match="NaN"):
            arm.command_tcp(np.array([np.nan, 0, 0.3, 1.0, 0.0, 0.0, 0.0]))


def test_fault_blocks_commands_until_cleared(world):
    with _arm() as arm:
        pose = arm.read_state(1.0).tcp_pose
        arm.command_tcp(pose)
        world.inject_fault()
        assert _wait_until(lambda: arm.problem is not None)
        sent = len(world.commands)
        with pytest.raises(DeviceError, match="fault"):
            arm.command_tcp(pose)
        time.sleep(0.15)
        assert len(world.commands) == sent  # nothing is sent while faulted
        arm.clear_fault()
        assert arm.problem is None
        arm.command_tcp(pose)
        assert _wait_until(lambda: len(world.commands) > sent)


def test_estop_during_streaming(world):
    with _arm() as arm:
        pose = arm.read_state(1.0).tcp_pose
        arm.command_tcp(pose)
        world.press_estop()
        assert _wait_until(lambda: arm.problem is not None and "E-stop" in arm.problem)
        with pytest.raises(DeviceError, match="E-stop"):
            arm.command_tcp(pose)
        with pytest.raises(DeviceError, match="E-stop"):
            arm.clear_fault()  # still pressed
        world.release_estop()
        arm.clear_fault()
        arm.command_tcp(pose)


def test_watchdog_stops_the_arm_and_resumes_from_current_pose(world):
    clock = SteppingClock(LIMITER_STEP_S)
    with _arm(timeout_s=0.2, limiter_clock=clock) as arm:
        start = arm.read_state(1.0).tcp_pose
        target = start.copy()
        target[1] += 0.1
        assert _command_until(arm, target, lambda: len(world.commands) >= 3)
        assert _wait_until(lambda: arm.watchdog_stops >= 1 and world.mode == Mode.IDLE, timeout_s=5.0)
        assert world.stops == arm.watchdog_stops  # each firing stopped the robot once
        fired, sent = arm.watchdog_stops, len(world.commands)
        time.sleep(0.3)
        assert len(world.commands) == sent and arm.watchdog_stops == fired  # stays stopped, fires once
        stale = world.commands[-1][1]  # the last target streamed before the stop
        # While stopped, the arm is moved elsewhere (hand-guided): resuming must start from there.
        present = stale.copy()
        present[1] -= 0.12
        present[3:] = _rotated_about("x", 0.3, stale[3:])
        world.place_tcp(present)
        clock.step_s = 0.0  # no limiter time passes: the first target after resuming is where it starts from
        arm.command_tcp(target)  # resume
        assert _wait_until(lambda: len(world.commands) > sent)
        assert world.mode == Mode.NRT_CARTESIAN_MOTION_FORCE
        first = world.commands[sent][1]
        np.testing.assert_allclose(first, present, rtol=0, atol=EXACT)  # goal == present pose
        assert np.linalg.norm(first[:3] - stale[:3]) > 0.1  # ... not the stale target
        clock.step_s = LIMITER_STEP_S
        assert _command_until(arm, target, lambda: any(not np.allclose(p, present, rtol=0, atol=EXACT)
                                                       for _, p, _ in world.commands[sent:]))
        moved = next(p for _, p, _ in world.commands[sent:] if not np.allclose(p, present, rtol=0, atol=EXACT))
        # then one limiter step from the present pose towards the target
        assert np.linalg.norm(moved[:3] - present[:3]) == pytest.approx(0.25 * LIMITER_STEP_S, abs=1e-9)


def test_rejects_rdk_2x_and_names_the_extra(monkeypatch):
    v2 = types.ModuleType("flexivrdk")
    v2.__version__ = "2.1.0"
    v2.JointGroup = object
    monkeypatch.setitem(sys.modules, "flexivrdk", v2)
    with pytest.raises(ImportError, match="<2"):
        FlexivArm(FlexivConfig(robot_sn=SERIAL)).start()
    monkeypatch.setitem(sys.modules, "flexivrdk", None)
    with pytest.raises(ImportError, match=r"adaptac\[flexiv\]"):
        FlexivArm(FlexivConfig(robot_sn=SERIAL)).start()
