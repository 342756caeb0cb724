"""Wrist -> arm TCP mapping: clutch without jumps, workspace, velocity/acceleration limits, tracking loss."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from retarget.config import WristToArmConfig
from retarget.wrist_to_arm import (
    WristToArm,
    pose_to_vector,
    quaternion_to_rotation,
    rotation_exp,
    rotation_log,
    rotation_to_quaternion,
    vector_to_pose,
)

TOL = 1e-9
START = np.array([0.5, 0.0, 0.35, 0.0, 1.0, 0.0, 0.0])  # TCP pointing down


def wrist(position, rotvec=(0.0, 0.0, 0.0)) -> np.ndarray:
    pose = np.eye(4)
    pose[:3, :3] = rotation_exp(np.asarray(rotvec, dtype=float))
    pose[:3, 3] = position
    return pose


def run_until_still(mapper: WristToArm, pose, ticks: int = 400) -> np.ndarray:
    for _ in range(ticks):
        out = mapper.update(pose)
    return out


# Each event: (wrist position, rotation vector, tracked, clutch action, dt)
events = st.lists(
    st.tuples(
        st.tuples(*[st.floats(-1.0, 1.0)] * 3),
        st.tuples(*[st.floats(-2.0, 2.0)] * 3),
        st.booleans() | st.just(True),
        st.sampled_from(["none", "none", "none", "engage", "disengage"]),
        st.sampled_from([1 / 30, 1 / 100, 0.05]),
    ),
    min_size=5,
    max_size=80,
)


@settings(max_examples=150, deadline=None)
@given(events=events, scale=st.floats(0.5, 3.0), relative=st.booleans())
def test_limits_always_hold(events, scale, relative):
    cfg = WristToArmConfig(position_scale=scale, relative=relative)
    mapper = WristToArm(START, cfg)
    mapper.engage()
    lo, hi = np.array(cfg.workspace_min), np.array(cfg.workspace_max)
    prev_p, prev_v, prev_w = mapper.command[:3, 3], mapper.velocity, np.zeros(3)
    prev_r = mapper.command[:3, :3]
    for position, rotvec, tracked, action, dt in events:
        if action == "engage":
            mapper.engage()
        elif action == "disengage":
            mapper.disengage()
        out = mapper.update(wrist(position, rotvec), tracked=tracked, dt=dt)
        p, v = out[:3, 3], mapper.velocity
        assert np.all(p >= lo - TOL) and np.all(p <= hi + TOL)
        assert np.all(np.abs(p - prev_p) <= cfg.max_linear_velocity * dt + TOL)
        assert np.all(np.abs(v - prev_v) <= cfg.max_linear_acceleration * dt + TOL)
        omega = rotation_log(out[:3, :3] @ prev_r.T) / dt
        assert np.linalg.norm(omega) <= cfg.max_angular_velocity + 1e-6
        assert np.linalg.norm(omega - prev_w) <= cfg.max_angular_acceleration * dt + 1e-6
        np.testing.assert_allclose(out[:3, :3] @ out[:3, :3].T, np.eye(3), atol=1e-9)
        prev_p, prev_v, prev_w, prev_r = p, v, omega, out[:3, :3]


@settings(max_examples=100, deadline=None)
@given(
    first=st.tuples(*[st.floats(-1.0, 1.0)] * 3),
    rotvec=st.tuples(*[st.floats(-2.0, 2.0)] * 3),
    later=st.tuples(*[st.floats(-1.0, 1.0)] * 3),
)
def test_engaging_and_reacquiring_never_jump(first, rotvec, later):
    mapper = WristToArm(START)
    start = mapper.command
    mapper.engage()
    out = mapper.update(wrist(first, rotvec))  # first engaged tick anchors: no motion at all
    np.testing.assert_allclose(out, start, atol=1e-12)
    mapper.update(None, tracked=False)  # hand lost ...
    out = mapper.update(wrist(later, (0.3, 0.0, 0.0)))  # ... and found elsewhere: re-anchored, still no motion
    np.testing.assert_allclose(out, start, atol=1e-12)
    mapper.disengage()
    out = mapper.update(wrist((5.0, 5.0, 5.0)))  # clutch out: the wrist is ignored
    np.testing.assert_allclose(out, start, atol=1e-12)


def test_relative_motion_follows_the_wrist_scaled():
    cfg = WristToArmConfig(position_scale=2.0)
    mapper = WristToArm(START, cfg)
    mapper.engage()
    mapper.update(wrist((0.1, 0.2, 0.6)))
    out = run_until_still(mapper, wrist((0.15, 0.2, 0.6), (0.0, 0.0, 0.2)))
    np.testing.assert_allclose(out[:3, 3], START[:3] + [0.10, 0.0, 0.0], atol=1e-6)
    expected_rot = rotation_exp(np.array([0.0, 0.0, 0.2])) @ quaternion_to_rotation(START[3:])
    np.testing.assert_allclose(out[:3, :3], expected_rot, atol=1e-6)
    np.testing.assert_allclose(mapper.velocity, 0.0, atol=1e-9)  # came to rest, no overshoot oscillation


def test_calibration_rotates_camera_motion_into_the_base_frame():
    base_from_camera = np.eye(4)
    base_from_camera[:3, :3] = rotation_exp(np.array([0.0, 0.0, np.pi / 2]))  # camera x = base y
    cfg = WristToArmConfig(base_from_camera=tuple(map(tuple, base_from_camera)))
    mapper = WristToArm(START, cfg)
    mapper.engage()
    mapper.update(wrist((0.0, 0.0, 0.5)))
    out = run_until_still(mapper, wrist((0.05, 0.0, 0.5)))
    np.testing.assert_allclose(out[:3, 3], START[:3] + [0.0, 0.05, 0.0], atol=1e-6)


def test_workspace_clamps_the_target():
    cfg = WristToArmConfig()
    mapper = WristToArm(START, cfg)
    mapper.engage()
    mapper.update(wrist((0.0, 0.0, 0.5)))
    out = run_until_still(mapper, wrist((0.0, 0.0, 3.0)), ticks=600)  # 2.5 m forward: far outside
    assert out[2, 3] == pytest.approx(cfg.workspace_max[2], abs=1e-6)


def test_tracking_loss_holds_the_last_target():
    mapper = WristToArm(START)
    mapper.engage()
    mapper.update(wrist((0.0, 0.0, 0.5)))
    for _ in range(5):
        mapper.update(wrist((0.1, 0.0, 0.5)))  # moving towards +x
    goal = mapper._desired[:3, 3].copy()  # noqa: SLF001 - white-box: where it was heading
    nan_pose = np.full((4, 4), np.nan)
    for _ in range(300):
        out = mapper.update(nan_pose)  # NaN pose = lost
    np.testing.assert_allclose(out[:3, 3], goal, atol=1e-6)  # stops at the last target, no further


def test_pose_conversions_round_trip():
    rng = np.random.default_rng(0)
    for _ in range(50):
        rotvec = rng.normal(size=3)
        rotvec *= min(1.0, 3.1 / np.linalg.norm(rotvec))
        rotation = rotation_exp(rotvec)
        np.testing.assert_allclose(rotation_log(rotation), rotvec, atol=1e-8)
        np.testing.assert_allclose(quaternion_to_rotation(rotation_to_quaternion(rotation)), rotation, atol=1e-12)
    half_turn = rotation_exp(np.array([0.0, np.pi, 0.0]))
    np.testing.assert_allclose(rotation_exp(rotation_log(half_turn)), half_turn, atol=1e-9)
    pose = vector_to_pose(START)
    np.testing.assert_allclose(pose_to_vector(pose), START, atol=1e-12)
    mapper = WristToArm(START)
    np.testing.assert_allclose(mapper.update_vector(None, tracked=False), START, atol=1e-12)


def test_bad_config_and_input_are_clear_errors():
    with pytest.raises(ValueError, match="workspace_min"):
        WristToArmConfig(workspace_min=(1.0, 0.0, 0.0), workspace_max=(0.5, 1.0, 1.0))
    with pytest.raises(ValueError, match="max_linear_velocity"):
        WristToArmConfig(max_linear_velocity=0.0)
    with pytest.raises(ValueError, match=r"\(4, 4\)"):
        WristToArm(np.zeros(5))
    mapper = WristToArm(START)
    with pytest.raises(ValueError, match="dt"):
        mapper.update(wrist((0, 0, 0.5)), dt=0.0)
    with pytest.raises(ValueError, match=r"\(4, 4\)"):
        mapper.update(np.zeros(3))
