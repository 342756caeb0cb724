"""Property tests of the command safety layer: clamps, rate limiters, the workspace box, the watchdog.

No test here bounds how long anything takes: hypothesis runs without its per-example deadline (a wall-clock limit
that a loaded machine breaks), and the watchdog thread's test waits for events instead of sleeping a fixed time.
"""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from adaptac_collect.devices.safety import (
    JointRateLimiter,
    PoseRateLimiter,
    UnsafeCommandError,
    Watchdog,
    WorkspaceBox,
    clamp_joints,
    normalized_pose,
    quaternion_angle,
)

finite = st.floats(-50, 50, allow_nan=False, allow_infinity=False)
vec16 = arrays(np.float64, 16, elements=finite)
LOWER = np.linspace(-1.0, -0.1, 16)
UPPER = np.linspace(0.5, 2.5, 16)


@settings(deadline=None)
@given(vec16)
def test_clamp_stays_within_limits_and_is_identity_inside(q):
    out = clamp_joints(q, LOWER, UPPER)
    assert np.all(out >= LOWER) and np.all(out <= UPPER)
    inside = (q >= LOWER) & (q <= UPPER)
    np.testing.assert_array_equal(out[inside], q[inside])


def test_clamp_rejects_non_finite_and_bad_shapes():
    with pytest.raises(UnsafeCommandError, match="NaN"):
        clamp_joints(np.full(16, np.nan), LOWER, UPPER)
    with pytest.raises(UnsafeCommandError, match="shape"):
        clamp_joints(np.zeros(3), LOWER, UPPER)
    with pytest.raises(ValueError, match="inverted"):
        clamp_joints(np.zeros(16), UPPER, LOWER)


@settings(max_examples=200, deadline=None)
@given(st.lists(st.tuples(vec16, st.floats(0.0, 0.5)), min_size=1, max_size=20), st.floats(0.1, 10.0))
def test_joint_rate_limiter_bounds_steps_and_converges(commands, max_velocity):
    limiter = JointRateLimiter(max_velocity, max_step_dt_s=0.1)
    now = 0.0
    limiter.reset(np.zeros(16), now)
    previous = np.zeros(16)
    for target, dt in commands:
        now += dt
        out = limiter.limit(target, now)
        assert np.all(np.abs(out - previous) <= max_velocity * min(dt, 0.1) + 1e-9)
        # moves towards the target, never past it
        assert np.all(np.abs(target - out) <= np.abs(target - previous) + 1e-9)
        previous = out
    target = commands[-1][0]
    out = previous
    for _ in range(int(np.max(np.abs(target - out)) / (max_velocity * 0.1)) + 2):
        now += 0.1
        out = limiter.limit(target, now)
    np.testing.assert_allclose(out, target)


quaternion = (
    arrays(np.float64, 4, elements=st.floats(-1, 1))
    .filter(lambda q: np.linalg.norm(q) > 0.2)
    .map(lambda q: q / np.linalg.norm(q))
)
position = arrays(np.float64, 3, elements=st.floats(-1, 1))


@settings(max_examples=200, deadline=None)
@given(st.lists(st.tuples(position, quaternion, st.floats(0.0, 0.3)), min_size=1, max_size=15))
def test_pose_rate_limiter_bounds_linear_and_angular_steps(commands):
    linear, angular = 0.25, 1.0
    limiter = PoseRateLimiter(linear, angular, max_step_dt_s=0.2)
    now = 0.0
    previous = np.array([0.5, 0.0, 0.3, 1.0, 0.0, 0.0, 0.0])
    limiter.reset(previous, now)
    for p, q, dt in commands:
        now += dt
        out = limiter.limit(np.concatenate([p, q]), now)
        step_dt = min(dt, 0.2)
        assert np.linalg.norm(out[:3] - previous[:3]) <= linear * step_dt + 1e-9
        assert quaternion_angle(previous[3:], out[3:]) <= angular * step_dt + 1e-6
        assert abs(np.linalg.norm(out[3:]) - 1.0) < 1e-9 and out[3] >= 0
        previous = out


def test_pose_limiter_reaches_target_and_validates():
    limiter = PoseRateLimiter(0.5, 2.0)
    limiter.reset(np.array([0, 0, 0, 1.0, 0, 0, 0]), 0.0)
    target = np.array([0.3, -0.2, 0.1, 0.0, 0.0, 1.0, 0.0])
    now = 0.0
    for _ in range(50):
        now += 0.05
        out = limiter.limit(target, now)
    np.testing.assert_allclose(out[:3], target[:3], atol=1e-9)
    assert quaternion_angle(out[3:], target[3:]) < 1e-6
    with pytest.raises(UnsafeCommandError, match="norm"):
        normalized_pose(np.array([0, 0, 0, 2.0, 0, 0, 0]))


@settings(deadline=None)
@given(arrays(np.float64, 3, elements=st.floats(-5, 5)))
def test_workspace_box_clamps_position_only(p):
    box = WorkspaceBox((-0.5, -0.4, 0.0), (0.5, 0.4, 0.8))
    pose = np.concatenate([p, [1.0, 0.0, 0.0, 0.0]])
    out = box.clamp_pose(pose)
    assert np.all(out[:3] >= box.lower_m) and np.all(out[:3] <= box.upper_m)
    np.testing.assert_array_equal(out[3:], pose[3:])
    with pytest.raises(ValueError):
        WorkspaceBox((0, 0, 0), (0, 1, 1))


@settings(max_examples=200, deadline=None)
@given(
    st.lists(
        st.one_of(st.tuples(st.just("kick"), st.floats(0, 1)), st.tuples(st.just("check"), st.floats(0, 1))),
        max_size=40,
    ),
    st.floats(0.05, 0.5),
)
def test_watchdog_fires_exactly_when_silence_exceeds_timeout(events, timeout):
    """Model check: the watchdog fires once per silence longer than the timeout, only after a kick."""
    now = [0.0]
    fired = []
    dog = Watchdog(timeout, lambda: fired.append(now[0]), clock=lambda: now[0])
    last_kick, already = None, False
    expected = 0
    for kind, dt in events:
        now[0] += dt
        if kind == "kick":
            dog.kick()
            last_kick, already = now[0], False
        else:
            should = last_kick is not None and not already and now[0] - last_kick > timeout
            assert dog.check() == should
            if should:
                expected += 1
                already = True
            assert dog.expired == already
    assert len(fired) == expected == dog.fire_count


def _wait_for(condition, timeout_s=10.0) -> bool:
    """Poll until `condition()`; a liveness guard, not a timing assertion."""
    deadline = time.monotonic() + timeout_s
    while not condition():
        if time.monotonic() > deadline:
            return False
        time.sleep(0.005)
    return True


def test_watchdog_thread_fires_and_survives_callback_errors():
    calls = []

    def on_timeout():
        calls.append(time.monotonic())
        raise RuntimeError("the device is gone")

    dog = Watchdog(0.05, on_timeout)
    dog.start()
    thread = dog._thread
    try:
        time.sleep(0.1)
        assert calls == []  # never kicked: nothing to supervise
        dog.kick()
        assert _wait_for(lambda: len(calls) == 1)
        assert isinstance(dog.last_error, RuntimeError) and dog.fire_count == 1
        time.sleep(0.1)  # silence goes on: still once per silence, however many checks ran meanwhile
        assert len(calls) == 1 and dog.expired
        assert thread.is_alive()  # the callback's exception did not kill the watchdog's thread ...
        dog.kick()
        assert not dog.expired
        assert _wait_for(lambda: len(calls) == 2)  # ... which fires again after the next kick and silence
        assert dog.fire_count == 2 and thread.is_alive()
    finally:
        dog.stop()
    assert not thread.is_alive()  # stop() ends the thread
    with pytest.raises(ValueError):
        Watchdog(0, lambda: None)
