"""retarget.rotations (scipy underneath) against the hand-written formulas it replaced, on random rotations.

The reference functions below are the project's previous implementations, kept here only as independent oracles:
the conventions (wxyz with w >= 0, URDF roll-pitch-yaw, 6-D = first two columns) must not have moved."""

from __future__ import annotations

import numpy as np
from hypothesis import example, given, settings
from hypothesis import strategies as st

from retarget import rotations

unit = st.floats(-1.0, 1.0, allow_nan=False)
angles = st.floats(-np.pi, np.pi, allow_nan=False)


@st.composite
def quaternions(draw):
    q = np.array([draw(unit) for _ in range(4)])
    if np.linalg.norm(q) < 1e-3:
        q = np.array([1.0, 0.0, 0.0, 0.0])
    return q / np.linalg.norm(q)


def reference_rpy_to_matrix(rpy):
    r, p, y = rpy
    cr, sr, cp, sp, cy, sy = np.cos(r), np.sin(r), np.cos(p), np.sin(p), np.cos(y), np.sin(y)
    return np.array([[cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
                     [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
                     [-sp, cp * sr, cp * cr]])


def reference_quat_to_matrix(q):
    w, x, y, z = q / np.linalg.norm(q)
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                     [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                     [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])


def assert_same_quaternion(got, expected, atol):
    """Equal up to the sign (q and -q are one rotation; with w = 0 either is canonical)."""
    assert min(np.abs(got - expected).max(), np.abs(got + expected).max()) < atol, (got, expected)


def reference_slerp(q0, q1, t):
    dot = float(np.dot(q0, q1))
    if dot < 0.0:
        q1, dot = -q1, -dot
    theta = np.arccos(min(1.0, dot))
    if theta < 1e-9:
        out = q0 + t * (q1 - q0)
    else:
        out = (np.sin((1.0 - t) * theta) * q0 + np.sin(t * theta) * q1) / np.sin(theta)
    return out / np.linalg.norm(out)


def reference_rotation_from_6d(r6):
    a, b = r6[:3], r6[3:]
    x = a / np.linalg.norm(a)
    b = b - (x @ b) * x
    y = b / np.linalg.norm(b)
    return np.stack([x, y, np.cross(x, y)], axis=-1)


@settings(max_examples=200, deadline=None)
@given(st.tuples(angles, st.floats(-1.5, 1.5), angles))
def test_rpy_matches_the_urdf_formula_and_round_trips(rpy):
    matrix = rotations.rpy_to_matrix(rpy)
    np.testing.assert_allclose(matrix, reference_rpy_to_matrix(rpy), atol=1e-12)
    np.testing.assert_allclose(rotations.rpy_to_matrix(rotations.matrix_to_rpy(matrix)), matrix, atol=1e-9)


def test_rpy_at_gimbal_lock_puts_the_turn_in_roll_within_minus_pi_to_pi():
    pad = np.array([[0.0, 0.0, -1.0], [0.0, -1.0, 0.0], [-1.0, 0.0, 0.0]])  # the LEAP tip-pad frame
    roll, pitch, yaw = rotations.matrix_to_rpy(pad)
    assert (roll, yaw) == (-np.pi, 0.0) and pitch == np.float64(np.pi / 2)
    np.testing.assert_allclose(rotations.rpy_to_matrix((roll, pitch, yaw)), pad, atol=1e-12)


@settings(max_examples=200, deadline=None)
@given(quaternions())
def test_quaternions_are_wxyz_with_w_non_negative(q):
    matrix = rotations.quat_wxyz_to_matrix(q)
    np.testing.assert_allclose(matrix, reference_quat_to_matrix(q), atol=1e-12)
    back = rotations.matrix_to_quat_wxyz(matrix)
    assert back[0] >= 0.0
    assert_same_quaternion(back, q, 1e-9)
    np.testing.assert_allclose(rotations.matrix_to_quat_xyzw(matrix), np.roll(back, -1), atol=1e-15)


@settings(max_examples=100, deadline=None)
@given(quaternions(), st.floats(-2.0, 2.0), st.floats(-2.0, 2.0), st.floats(-2.0, 2.0))
def test_pose7_round_trips(q, x, y, z):
    pose = np.array([x, y, z, *(q if q[0] >= 0 else -q)])
    matrix = rotations.pose7_to_matrix(pose)
    np.testing.assert_allclose(matrix[:3, :3], reference_quat_to_matrix(q), atol=1e-12)
    np.testing.assert_allclose(matrix[:3, 3], [x, y, z])
    back = rotations.matrix_to_pose7(matrix)
    np.testing.assert_allclose(back[:3], pose[:3])
    assert_same_quaternion(back[3:], pose[3:], 1e-9)


@settings(max_examples=200, deadline=None)
@given(st.tuples(unit, unit, unit), st.floats(0.0, np.pi - 1e-6))
def test_rotation_vectors_are_axis_times_angle(direction, angle):
    axis = np.array(direction)
    if np.linalg.norm(axis) < 1e-3:
        axis = np.array([0.0, 0.0, 1.0])
    rotvec = axis / np.linalg.norm(axis) * angle
    matrix = rotations.rotvec_to_matrix(rotvec)
    half = np.concatenate([[np.cos(angle / 2)], np.sin(angle / 2) * axis / np.linalg.norm(axis)])
    np.testing.assert_allclose(matrix, reference_quat_to_matrix(half), atol=1e-12)
    np.testing.assert_allclose(rotations.matrix_to_rotvec(matrix), rotvec, atol=1e-7)


HALF_TURN_DOT = 1e-9  # |q0 . q1| below this: the rotations are a half turn apart, and both arcs are equally short


@settings(max_examples=200, deadline=None)
@given(quaternions(), quaternions(), st.floats(0.0, 1.0))
@example(np.array([1.0, 0.0, 0.0, 0.0]), np.array([0.0, 0.0, 0.0, -1.0]), 0.5)  # found by CI: a half turn about z
def test_slerp_and_angle_follow_the_shorter_arc(q0, q1, t):
    got = rotations.slerp_wxyz(q0, q1, t)
    if abs(float(q0 @ q1)) < HALF_TURN_DOT:
        # no shorter arc exists: the path either way round is right, and nothing else is
        either = [reference_slerp(q0, q1, t), reference_slerp(q0, -q1, t)]
        assert min(min(np.abs(got - e).max(), np.abs(got + e).max()) for e in either) < 1e-7, (got, either)
    else:
        assert_same_quaternion(got, reference_slerp(q0, q1, t), 1e-7)
    expected_angle = 2.0 * np.arccos(min(1.0, abs(float(q0 @ q1))))
    assert abs(rotations.quaternion_angle(q0, q1) - expected_angle) < 1e-6


@settings(max_examples=200, deadline=None)
@given(quaternions(), st.tuples(*[st.floats(-0.05, 0.05)] * 6))
def test_6d_is_the_first_two_columns_and_decodes_by_gram_schmidt(q, noise):
    matrix = reference_quat_to_matrix(q)
    r6 = rotations.rotation_to_6d(matrix)
    np.testing.assert_array_equal(r6, np.concatenate([matrix[:, 0], matrix[:, 1]]))
    np.testing.assert_allclose(rotations.rotation_from_6d(r6), matrix, atol=1e-12)
    noisy = r6 + np.array(noise)  # a network's output is not orthonormal: Gram-Schmidt, exactly as before
    np.testing.assert_allclose(rotations.rotation_from_6d(noisy), reference_rotation_from_6d(noisy), atol=1e-12)


def test_batches_keep_their_shape():
    matrices = rotations.rpy_to_matrix(np.random.default_rng(0).uniform(-1, 1, (2, 5, 3)))
    assert matrices.shape == (2, 5, 3, 3)
    assert rotations.matrix_to_quat_wxyz(matrices).shape == (2, 5, 4)
    assert rotations.matrix_to_rotvec(matrices).shape == (2, 5, 3)
    assert rotations.rotation_from_6d(rotations.rotation_to_6d(matrices)).shape == (2, 5, 3, 3)
    with np.errstate(invalid="ignore"):
        degenerate = rotations.rotation_from_6d(np.array([1.0, 0, 0, 2.0, 0, 0]))  # parallel columns
    assert np.isnan(degenerate[:, 1:]).all()
