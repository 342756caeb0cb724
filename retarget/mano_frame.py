"""Tracker landmarks -> the wrist-centred MANO frame that the LEAP hand's `base` link is aligned with.

The wrist frame is estimated from three palm landmarks (wrist 0, index MCP 5, middle MCP 9): x points from the
middle MCP to the wrist, the palm-plane normal comes from an SVD of the three points, and z = x x normal, oriented so
that it points from the middle MCP towards the index MCP. A fixed axis permutation (OPERATOR2MANO) then gives the MANO
convention: z from wrist to middle finger, y towards the index finger (right hand), x out of the palm's back/front.

Result, row-vector convention: `mano = (landmarks - landmarks[0]) @ frame @ OPERATOR2MANO[side]`, so the rotation of
the MANO frame in the landmark (camera-aligned) frame is `frame @ OPERATOR2MANO[side]`.
"""

from __future__ import annotations

import numpy as np

from retarget.config import HAND_SIDES, INDEX_MCP, MIDDLE_MCP, NUM_KEYPOINTS, WRIST

OPERATOR2MANO = {
    "right": np.array([[0.0, 0.0, -1.0], [-1.0, 0.0, 0.0], [0.0, 1.0, 0.0]]),
    "left": np.array([[0.0, 0.0, -1.0], [1.0, 0.0, 0.0], [0.0, -1.0, 0.0]]),
}


def _check_side(side: str) -> None:
    if side not in HAND_SIDES:
        raise ValueError(f"hand side must be one of {HAND_SIDES}, got {side!r}")


def estimate_wrist_frame(keypoints: np.ndarray) -> np.ndarray:
    """(21, 3) wrist-relative landmarks -> (3, 3) rotation whose columns are the x, normal, z axes of the palm frame."""
    palm = keypoints[[WRIST, INDEX_MCP, MIDDLE_MCP]]
    x_axis = palm[0] - palm[2]
    centred = palm - palm.mean(axis=0)
    _, _, vt = np.linalg.svd(centred)
    normal = vt[2]
    # Gram-Schmidt: x exactly in the plane (it nearly is already: both points lie in it).
    x_axis = x_axis - np.dot(x_axis, normal) * normal
    x_norm = np.linalg.norm(x_axis)
    if not np.isfinite(x_norm) or x_norm < 1e-9:
        raise ValueError("degenerate hand landmarks: wrist and middle-finger MCP coincide")
    x_axis = x_axis / x_norm
    z_axis = np.cross(x_axis, normal)
    if np.dot(z_axis, palm[1] - palm[2]) < 0:
        # Flip both so the frame stays right-handed.
        normal = -normal
        z_axis = -z_axis
    return np.stack([x_axis, normal, z_axis], axis=1)


def mano_rotation(landmarks: np.ndarray, side: str) -> np.ndarray:
    """(3, 3) rotation of the MANO wrist frame expressed in the landmarks' frame (columns = MANO axes)."""
    _check_side(side)
    landmarks = _as_landmarks(landmarks)
    return estimate_wrist_frame(landmarks - landmarks[WRIST]) @ OPERATOR2MANO[side]


def to_mano_frame(landmarks: np.ndarray, side: str) -> tuple[np.ndarray, np.ndarray]:
    """(21, 3) landmarks in any metric frame -> ((21, 3) keypoints in the MANO wrist frame, (3, 3) its rotation).

    The rotation R satisfies `landmarks - landmarks[0] == mano @ R.T`.
    """
    _check_side(side)
    landmarks = _as_landmarks(landmarks)
    centred = landmarks - landmarks[WRIST]
    rotation = estimate_wrist_frame(centred) @ OPERATOR2MANO[side]
    return centred @ rotation, rotation


def _as_landmarks(landmarks) -> np.ndarray:
    arr = np.asarray(landmarks, dtype=np.float64)
    if arr.shape != (NUM_KEYPOINTS, 3):
        raise ValueError(f"expected (21, 3) hand landmarks in MediaPipe order, got shape {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError("hand landmarks contain NaN or inf; mark the frame untracked instead of converting it")
    return arr
