"""Rotation conversions in the project's conventions: the one place for them, on top of `scipy.spatial.transform`.

Conventions (shared by the episodes, the drivers, the retargeter, the viewer and the policy):
- quaternions are (w, x, y, z) with w >= 0, as the episodes store them (`*_wxyz`); Rerun takes (x, y, z, w) (`*_xyzw`);
- a pose 7-vector is (x, y, z, qw, qx, qy, qz), the `Arm.command_tcp` and `/arm/state` format;
- roll-pitch-yaw is the URDF's fixed-axis convention, R = Rz(yaw) Ry(pitch) Rx(roll) (scipy's extrinsic "xyz");
- the 6-D rotation is the first two COLUMNS of R, [R[:, 0], R[:, 1]], the action layout the policy was trained on
  (Zhou et al. 2019); it is decoded by Gram-Schmidt, which scipy does not offer, so it is written out here.

Every function takes batches (..., 3, 3) / (..., 4) where that makes sense. scipy is imported on first use: it costs
about 0.2 s of start-up that most command-line tools never need.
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
    """URDF roll-pitch-yaw (..., 3) -> (..., 3, 3)."""
    rpy = np.asarray(rpy, dtype=np.float64)
    return _rotation().from_euler(_URDF_EULER, rpy.reshape(-1, 3)).as_matrix().reshape(rpy.shape[:-1] + (3, 3))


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
    """(..., 3+, 3+) -> (..., 4) unit quaternions (x, y, z, w), w >= 0 (Rerun's order)."""
    rotation, shape = _from_matrix(matrix)
    return rotation.as_quat(canonical=True).reshape(shape + (4,))


def matrix_to_quat_wxyz(matrix) -> np.ndarray:
    """(..., 3+, 3+) -> (..., 4) unit quaternions (w, x, y, z), w >= 0."""
    return np.roll(matrix_to_quat_xyzw(matrix), 1, axis=-1)


def quat_wxyz_to_matrix(quaternion) -> np.ndarray:
    """(..., 4) quaternions (w, x, y, z), normalised here -> (..., 3, 3)."""
    q = np.asarray(quaternion, dtype=np.float64)
    xyzw = np.roll(q, -1, axis=-1).reshape(-1, 4)
    return _rotation().from_quat(xyzw).as_matrix().reshape(q.shape[:-1] + (3, 3))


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
