"""Rotation conversions in the project's conventions: the one place for them, on top of `scipy.spatial.transform`.

Conventions (shared by the episodes, the drivers, the retargeter, the viewer and the policy):
- quaternions are (w, x, y, z) with w >= 0, as the episodes store them (`*_wxyz`); Rerun takes (x, y, z, w) (`*_xyzw`);
- a pose 7-vector is (x, y, z, qw, qx, qy, qz), the `Arm.command_tcp` and `/arm/state` format;
- roll-pitch-yaw is the URDF's fixed-axis convention, R = Rz(yaw) Ry(pitch) Rx(roll) (scipy's extrinsic "xyz");
- the 6-D rotation is the first two COLUMNS of R, [R[:, 0], R[:, 1]], the action layout the policy was trained on
  (Zhou et al. 2019); it is decoded by Gram-Schmidt, which scipy does not offer, so it is written out here.

Every function takes batches (..., 3, 3) / (..., 4) where that makes sense. scipy is imported on first use: it costs
about 0.2 s of start-up that most command-line tools never need. The three conversions the viewer and the hand model
need on every start (roll-pitch-yaw -> matrix, matrix <-> quaternion) are closed forms written in numpy, so that
`view` never imports scipy; tests/test_rotations.py checks them against scipy.
"""

from __future__ import annotations

import warnings

import numpy as np

_URDF_EULER = "xyz"  # scipy: lower case = extrinsic (fixed axes), applied x then y then z


def _rotation():
    from scipy.spatial.transform import Rotation

    return Rotation


def _from_matrix(matrix):
    """scipy Rotation of (..., 3+, 3+) matrices (the upper-left 3x3 is used, so 4x4 transforms work too)."""
    m = np.asarray(matrix, dtype=np.float64)[..., :3, :3]
    return _rotation().from_matrix(m.reshape(-1, 3, 3)), m.shape[:-2]


# ---- roll-pitch-yaw -------------------------------------------------------------------------------------------------
def rpy_to_matrix(rpy) -> np.ndarray:
    """URDF roll-pitch-yaw (..., 3) -> (..., 3, 3) = Rz(yaw) Ry(pitch) Rx(roll)."""
    rpy = np.asarray(rpy, dtype=np.float64)
    (cr, cp, cy), (sr, sp, sy) = np.moveaxis(np.cos(rpy), -1, 0), np.moveaxis(np.sin(rpy), -1, 0)
    rows = [[cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
            [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
            [-sp, cp * sr, cp * cr]]
    return np.stack([np.stack(row, axis=-1) for row in rows], axis=-2)


def matrix_to_rpy(matrix) -> tuple[float, float, float]:
    """(3, 3) -> URDF (roll, pitch, yaw), each in [-pi, pi). At gimbal lock (pitch = +-pi/2) yaw is 0 and roll takes
    the whole turn. (The half-open range keeps the emitted URDF, hence the hand model hash episodes record, as it was.)"""
    rotation, _ = _from_matrix(matrix)
    with warnings.catch_warnings():
        # scipy warns at gimbal lock, then resolves it exactly as documented above; the pad frames sit there
        warnings.filterwarnings("ignore", message="Gimbal lock detected")
        angles = rotation.as_euler(_URDF_EULER)[0]
    roll, pitch, yaw = np.where(angles >= np.pi, angles - 2.0 * np.pi, angles)
    return float(roll), float(pitch), float(yaw)


# ---- quaternions ----------------------------------------------------------------------------------------------------
def matrix_to_quat_xyzw(matrix) -> np.ndarray:
    """(..., 3+, 3+) -> (..., 4) unit quaternions (x, y, z, w), w >= 0 (Rerun's order; at w = 0 the first non-zero
    of x, y, z is positive, as scipy's canonical form). Shepperd's method: each matrix is read from whichever of
    w, x, y, z is largest, so no component is found by dividing by a small one."""
    m = np.asarray(matrix, dtype=np.float64)[..., :3, :3]
    shape = m.shape[:-2]
    m = m.reshape(-1, 3, 3)
    diagonal = np.stack([m[:, 0, 0], m[:, 1, 1], m[:, 2, 2]], axis=-1)
    trace = diagonal.sum(axis=-1)
    choice = np.argmax(np.concatenate([diagonal, trace[:, None]], axis=-1), axis=-1)
    q = np.empty((len(m), 4))
    for axis in range(3):  # the largest is x, y or z
        rows = choice == axis
        i, j, k = axis, (axis + 1) % 3, (axis + 2) % 3
        r = m[rows]
        q[rows, i] = 1.0 - trace[rows] + 2.0 * r[:, i, i]
        q[rows, j] = r[:, j, i] + r[:, i, j]
        q[rows, k] = r[:, k, i] + r[:, i, k]
        q[rows, 3] = r[:, k, j] - r[:, j, k]
    rows = choice == 3  # the largest is w
    r = m[rows]
    q[rows] = np.stack([r[:, 2, 1] - r[:, 1, 2], r[:, 0, 2] - r[:, 2, 0], r[:, 1, 0] - r[:, 0, 1],
                        1.0 + trace[rows]], axis=-1)
    q /= np.linalg.norm(q, axis=-1, keepdims=True)
    first_non_zero = np.take_along_axis(q[:, [3, 0, 1, 2]], np.argmax(q[:, [3, 0, 1, 2]] != 0, axis=-1)[:, None], -1)
    q *= np.where(first_non_zero < 0, -1.0, 1.0)
    return q.reshape(shape + (4,))


def matrix_to_quat_wxyz(matrix) -> np.ndarray:
    """(..., 3+, 3+) -> (..., 4) unit quaternions (w, x, y, z), w >= 0."""
    return np.roll(matrix_to_quat_xyzw(matrix), 1, axis=-1)


def quat_wxyz_to_matrix(quaternion) -> np.ndarray:
    """(..., 4) quaternions (w, x, y, z), normalised here -> (..., 3, 3)."""
    q = np.asarray(quaternion, dtype=np.float64)
    w, x, y, z = np.moveaxis(q / np.linalg.norm(q, axis=-1, keepdims=True), -1, 0)
    rows = [[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]]
    return np.stack([np.stack(row, axis=-1) for row in rows], axis=-2)


def quaternion_angle(q_from, q_to) -> float:
    """Rotation angle (rad, in [0, pi]) from one unit quaternion (w, x, y, z) to another."""
    Rotation = _rotation()
    a, b = (Rotation.from_quat(np.roll(np.asarray(q, dtype=np.float64), -1)) for q in (q_from, q_to))
    return float((a.inv() * b).magnitude())


def slerp_wxyz(q_from, q_to, fraction: float) -> np.ndarray:
    """Spherical interpolation along the shorter arc between unit quaternions (w, x, y, z); fraction 0 -> q_from."""
    from scipy.spatial.transform import Slerp

    Rotation = _rotation()
    ends = Rotation.from_quat(np.roll(np.stack([np.asarray(q_from, float), np.asarray(q_to, float)]), -1, axis=-1))
    return np.roll(Slerp([0.0, 1.0], ends)(float(fraction)).as_quat(canonical=True), 1)


# ---- rotation vectors (axis * angle) --------------------------------------------------------------------------------
def matrix_to_rotvec(matrix) -> np.ndarray:
    """(..., 3, 3) -> (..., 3) axis * angle, angle in [0, pi]."""
    rotation, shape = _from_matrix(matrix)
    return rotation.as_rotvec().reshape(shape + (3,))


def rotvec_to_matrix(rotvec) -> np.ndarray:
    """(..., 3) axis * angle -> (..., 3, 3)."""
    v = np.asarray(rotvec, dtype=np.float64)
    return _rotation().from_rotvec(v.reshape(-1, 3)).as_matrix().reshape(v.shape[:-1] + (3, 3))


# ---- poses ----------------------------------------------------------------------------------------------------------
def matrix_to_pose7(matrix) -> np.ndarray:
    """(..., 4, 4) -> (..., 7) x, y, z, qw, qx, qy, qz."""
    m = np.asarray(matrix, dtype=np.float64)
    return np.concatenate([m[..., :3, 3], matrix_to_quat_wxyz(m)], axis=-1)


def pose7_to_matrix(pose) -> np.ndarray:
    """(..., 7) x, y, z, qw, qx, qy, qz (quaternion normalised here) -> (..., 4, 4)."""
    p = np.asarray(pose, dtype=np.float64)
    out = np.zeros(p.shape[:-1] + (4, 4))
    out[..., :3, :3] = quat_wxyz_to_matrix(p[..., 3:7])
    out[..., :3, 3] = p[..., :3]
    out[..., 3, 3] = 1.0
    return out


# ---- 6-D rotation (the action's) ------------------------------------------------------------------------------------
def rotation_to_6d(matrix) -> np.ndarray:
    """(..., 3, 3) -> (..., 6) = [first column, second column] (x-axis then y-axis)."""
    m = np.asarray(matrix)
    return np.concatenate([m[..., :, 0], m[..., :, 1]], axis=-1)


def rotation_from_6d(r6) -> np.ndarray:
    """(..., 6) -> (..., 3, 3): Gram-Schmidt on the two columns, third = their cross product. Parallel (or zero)
    columns leave NaN in the second and third columns (no rotation), which callers test for."""
    r6 = np.asarray(r6, dtype=np.float64)
    a, b = r6[..., 0:3], r6[..., 3:6]
    x = a / np.linalg.norm(a, axis=-1, keepdims=True)
    b = b - (x * b).sum(axis=-1, keepdims=True) * x
    y = b / np.linalg.norm(b, axis=-1, keepdims=True)
    return np.stack([x, y, np.cross(x, y)], axis=-1)
