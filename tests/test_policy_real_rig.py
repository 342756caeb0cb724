"""run-policy's real-rig path on the behavioural Flexiv fake: the TCP box comes from the rig's RIG.yaml (and the
command line can replace it), a target outside it is clamped, and a large rotation is limited to pi/16 per tick,
before the command reaches the Flexiv driver and the (fake) robot."""

from __future__ import annotations

import argparse
import dataclasses
import math
import time

import numpy as np
import pytest
from fakes import flexivrdk_fake
from fakes.flexivrdk_fake import HOME_TCP_POSE, FakeRobotWorld

from adaptac_collect.contract import codec
from adaptac_collect.devices.base import CameraIntrinsics, HandState, RGBDFrame, TactileFrame
from adaptac_collect.devices.real_config import load_rig_config
from adaptac_collect.devices.safety import quaternion_angle
from adaptac_collect.session.policy_controller import LatestSamples, PolicyController, PolicyDecision, camera_stream
from policy import cli as policy_cli
from retarget.rotations import matrix_to_quat_wxyz, quat_wxyz_to_matrix

ARM_SERIAL = "Rizon4-777011"
BOX_LOWER, BOX_UPPER = (0.30, -0.20, 0.10), (0.60, 0.20, 0.50)
OUTSIDE = (1.20, 0.60, 0.90)  # beyond the box on every axis
TURN_RAD = math.pi / 2  # the policy asks for a quarter turn about z at once
RISE_STEP_RAD = math.pi / 16
NOW_NS = 10**12


class CalibratedCamera:
    """What the controller reads of a camera: its intrinsics and extrinsics (frames come through LatestSamples)."""

    intrinsics = CameraIntrinsics(8, 6, 5.0, 5.0, 4.0, 3.0, "none", (), 0.001)
    extrinsics_base_from_camera = np.eye(4)


class TurnAndReachPolicy:
    """A policy whose every chunk points outside the rig's box and a quarter turn away from the measured TCP."""

    def __init__(self, horizon: int = 8):
        self.horizon = horizon
        self.plans = 0

    def reset(self) -> None:
        self.plans = 0

    def plan(self, observation) -> PolicyDecision:
        self.plans += 1
        home = np.asarray(observation.arm.tcp_pose, dtype=np.float64)
        c, s = math.cos(TURN_RAD), math.sin(TURN_RAD)
        turn = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])  # about the base z axis
        target = np.concatenate([OUTSIDE, matrix_to_quat_wxyz(turn @ quat_wxyz_to_matrix(home[3:]))])
        action = codec.action_vector(target, np.zeros(16))
        actions = np.tile(action, (self.horizon, 1))
        return PolicyDecision(actions=actions, tcp_targets=np.tile(target, (self.horizon, 1)),
                              hand_targets=np.zeros((self.horizon, 16)))


@pytest.fixture
def robot_world(monkeypatch):
    flexivrdk_fake.reset()
    flexivrdk_fake.install(monkeypatch)  # no flexivrdk wheel exists for Python 3.11: the fake stands in for it
    yield FakeRobotWorld.create(ARM_SERIAL)
    flexivrdk_fake.reset()


@pytest.fixture
def rig_yaml(tmp_path):
    path = tmp_path / "RIG.yaml"
    path.write_text(f"name: fake-bench\narm:\n  robot_sn: {ARM_SERIAL}\n  workspace_lower_m: {list(BOX_LOWER)}\n"
                    f"  workspace_upper_m: {list(BOX_UPPER)}\nsafety:\n  command_timeout_s: 30.0\n")
    return path


def run_policy_args(*extra: str) -> argparse.Namespace:
    """The arguments exactly as `adaptac-collect run-policy` parses them."""
    parser = argparse.ArgumentParser()
    policy_cli.register(parser.add_subparsers(dest="command"))
    return parser.parse_args(["run-policy", "--checkpoint", "unused.pt", *extra])


def test_the_tcp_box_is_the_rigs_and_the_command_line_can_replace_it(rig_yaml):
    args = run_policy_args("--rig", "real", "--config", str(rig_yaml))
    assert policy_cli.rig_workspace(args) == (BOX_LOWER, BOX_UPPER)
    moved = run_policy_args("--rig", "real", "--config", str(rig_yaml), "--set", "arm.workspace_upper_m=[0.7,0.3,0.6]")
    assert policy_cli.rig_workspace(moved) == (BOX_LOWER, (0.7, 0.3, 0.6))
    flags = run_policy_args("--rig", "real", "--config", str(rig_yaml), "--workspace-min", "0.2", "-0.1", "0.0")
    assert policy_cli.rig_workspace(flags) == ((0.2, -0.1, 0.0), BOX_UPPER)
    from adaptac_collect.sim import SimRigConfig

    sim = run_policy_args("--rig", "sim")
    assert policy_cli.rig_workspace(sim, SimRigConfig()) == (SimRigConfig().arm.workspace_min,
                                                             SimRigConfig().arm.workspace_max)


def test_run_policy_on_the_real_rig_clamps_to_the_rigs_box_and_rate_limits_a_large_rotation(robot_world, rig_yaml):
    from adaptac_collect.devices.flexiv import FlexivArm

    args = run_policy_args("--rig", "real", "--config", str(rig_yaml))
    workspace = policy_cli.rig_workspace(args)
    # run-policy's controller config for this rig, planning in the tick so the test is deterministic.
    config = dataclasses.replace(policy_cli.controller_config(args, lockstep=False, workspace=workspace),
                                 asynchronous=False)
    assert config.max_rotation_step_rad == pytest.approx(RISE_STEP_RAD)
    rig = load_rig_config(rig_yaml)
    arm = FlexivArm(rig.arm, rig.safety)
    arm.start()
    try:
        latest = LatestSamples()
        latest.put(camera_stream("front"), RGBDFrame(np.zeros((6, 8, 3), np.uint8), np.zeros((6, 8), np.uint16),
                                                     NOW_NS, NOW_NS, 0))
        latest.put("tactile", TactileFrame(np.zeros((8, 15, 3), np.float32), np.ones(8, bool), NOW_NS, NOW_NS))
        latest.put("hand", HandState(np.zeros(16), np.zeros(16), np.zeros(16), NOW_NS, NOW_NS))
        measured = arm.read_state(1.0)
        latest.put("arm", dataclasses.replace(measured, host_time_ns=NOW_NS))
        policy = TurnAndReachPolicy()
        controller = PolicyController(policy, latest, CalibratedCamera(), "front", config, clock=lambda: NOW_NS)
        controller.reset()
        sent = []
        for _ in range(10):
            command = controller.step(NOW_NS)
            arm.command_tcp(command.tcp_target)
            sent.append(command.tcp_target.copy())
            time.sleep(0.06)  # the driver streams the newest target at 20 Hz
    finally:
        arm.close()
    sent = np.array(sent)
    assert policy.plans >= 2
    np.testing.assert_allclose(sent[:, :3], np.tile(BOX_UPPER, (len(sent), 1)))  # clamped into the rig's box
    previous = np.asarray(HOME_TCP_POSE[3:])
    steps = []
    for pose in sent:
        steps.append(quaternion_angle(previous, pose[3:]))
        previous = pose[3:]
    assert max(steps) <= RISE_STEP_RAD + 1e-9
    assert steps[:8] == pytest.approx([RISE_STEP_RAD] * 8, abs=1e-6)  # 8 x pi/16 = the quarter turn, then held
    assert steps[8:] == pytest.approx([0.0] * (len(sent) - 8), abs=1e-6)
    assert quaternion_angle(np.asarray(HOME_TCP_POSE[3:]), sent[-1, 3:]) == pytest.approx(TURN_RAD, abs=1e-6)
    # The eighth step is exactly the remaining pi/16: seven ticks were shortened.
    assert controller.stats.clamped_ticks == len(sent) and controller.stats.rotation_limited_ticks == 7
    # The robot was streamed targets inside the rig's box only (the driver's own speed limit shortens them further).
    streamed = np.array([pose for _, pose, _ in robot_world.commands])
    assert len(streamed) >= 3
    assert np.all(streamed[:, :3] >= np.array(BOX_LOWER) - 1e-12) and np.all(streamed[:, :3] <= np.array(BOX_UPPER)
                                                                               + 1e-12)
    assert quaternion_angle(np.asarray(HOME_TCP_POSE[3:]), streamed[-1, 3:]) > RISE_STEP_RAD  # it did turn
