"""Conversions between the 25-D action (xyz + 6-D rotation + 16 joints) and 4x4 TCP poses, and between frames.

The 6-D rotation is the first two COLUMNS of R (``retarget.rotations.rotation_to_6d``), the project's convention.
"""

from __future__ import annotations

import numpy as np

from policy.data.normalize import JOINTS, ROT6D, XYZ
from retarget.rotations import rotation_from_6d, rotation_to_6d


def action_poses(actions: np.ndarray) -> np.ndarray:
    """(..., 25) -> (..., 4, 4) TCP poses."""
    actions = np.asarray(actions, dtype=np.float64)
    poses = np.zeros(actions.shape[:-1] + (4, 4))
    poses[..., :3, :3] = rotation_from_6d(actions[..., ROT6D])
    poses[..., :3, 3] = actions[..., XYZ]
    poses[..., 3, 3] = 1.0
    return poses


def with_poses(actions: np.ndarray, poses: np.ndarray) -> np.ndarray:
    """Replace the TCP part of (..., 25) actions by (..., 4, 4) poses (joints kept)."""
    out = np.array(actions, dtype=np.float64, copy=True)
    out[..., XYZ] = poses[..., :3, 3]
    out[..., ROT6D] = rotation_to_6d(poses[..., :3, :3])
    return out


def transform_actions(transform: np.ndarray, actions: np.ndarray) -> np.ndarray:
    """Left-multiply every action's TCP pose by a 4x4 (change of frame or augmentation); joints unchanged."""
    return with_poses(actions, transform @ action_poses(actions))


def actions_to_base(actions_camera: np.ndarray, base_from_camera: np.ndarray) -> np.ndarray:
    """Camera-frame (denormalised) actions -> base-frame actions, the frame the arm is commanded in."""
    return transform_actions(np.asarray(base_from_camera, dtype=np.float64), actions_camera)


def actions_to_camera(actions_base: np.ndarray, base_from_camera: np.ndarray) -> np.ndarray:
    return transform_actions(np.linalg.inv(np.asarray(base_from_camera, dtype=np.float64)), actions_base)


__all__ = [
    "JOINTS",
    "action_poses",
    "actions_to_base",
    "actions_to_camera",
    "rotation_from_6d",
    "rotation_to_6d",
    "transform_actions",
    "with_poses",
]
