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


@pytest.fixture
def world(monkeypatch):
    flexivrdk_fake.reset()
    flexivrdk_fake.install(monkeypatch)
    return FakeRobotWorld.create(SERIAL)


def _arm(rate_hz=30.0, timeout_s=5.0, linear=0.25, **config):
    return FlexivArm(
        FlexivConfig(robot_sn=SERIAL, command_rate_hz=rate_hz, **config),
        SafetyConfig(command_timeout_s=timeout_s, arm_max_linear_speed_m_s=linear),
    )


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


def test_streams_rate_and_speed_limited_targets(world):
    rate = 20.0
    with _arm(rate_hz=rate, linear=0.25, max_linear_vel=0.3) as arm:
        start = arm.read_state(1.0).tcp_pose
        target = start.copy()
        target[0] += 0.08
        t0 = time.monotonic()
        while time.monotonic() - t0 < 0.8:
            arm.command_tcp(target)
            time.sleep(0.005)  # commands arrive much faster than the stream rate
        sent = [(t, pose, kw) for t, pose, kw in world.commands]
        final = arm.read_state(1.0).tcp_pose
    times = np.array([t for t, _, _ in sent])
    poses = np.array([p for _, p, _ in sent])
    assert 0.8 * rate * 0.8 <= len(sent) <= 0.8 * rate * 1.25 + 2  # the stream rate, not the command rate
    steps = np.linalg.norm(np.diff(poses[:, :3], axis=0), axis=1)
    dts = np.diff(times)
    assert np.all(steps <= 0.25 * np.minimum(np.maximum(dts, 1 / rate), 0.2) * 1.5 + 1e-6)  # host-side speed limit
    assert np.linalg.norm(poses[-1, :3] - target[:3]) < 1e-6  # it got there
    assert all(kw["max_linear_vel"] == 0.3 and kw["max_angular_vel"] == 1.0 for _, _, kw in sent)
    assert all(kw["max_linear_acc"] == 0.2 and kw["max_angular_acc"] == 0.2 for _, _, kw in sent)
    assert final[0] == pytest.approx(target[0], abs=0.02)  # the simulated TCP followed


def test_workspace_clamp_and_bad_poses(world):
    with _arm(workspace_lower_m=(0.3, -0.2, 0.1), workspace_upper_m=(0.6, 0.2, 0.5)) as arm:
        far = np.array([2.0, 0.0, -1.0, 0.0, 0.0, 1.0, 0.0])
        for _ in range(60):
            arm.command_tcp(far)
            time.sleep(0.01)
        _wait_until(lambda: len(world.commands) > 5)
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
    with _arm(timeout_s=0.2) as arm:
        start = arm.read_state(1.0).tcp_pose
        target = start.copy()
        target[1] += 0.1
        for _ in range(10):
            arm.command_tcp(target)
            time.sleep(0.02)
        assert _wait_until(lambda: arm.watchdog_stops == 1, timeout_s=2.0)
        assert world.stops == 1 and world.mode == Mode.IDLE
        sent = len(world.commands)
        time.sleep(0.3)
        assert len(world.commands) == sent and arm.watchdog_stops == 1  # stays stopped, fires once
        stopped_at = arm.read_state(1.0).tcp_pose
        arm.command_tcp(target)  # resume
        assert _wait_until(lambda: len(world.commands) > sent)
        assert world.mode == Mode.NRT_CARTESIAN_MOTION_FORCE
        first = world.commands[sent][1]
        assert np.linalg.norm(first[:3] - stopped_at[:3]) <= 0.25 * 0.2 + 1e-6  # no jump from a stale target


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
