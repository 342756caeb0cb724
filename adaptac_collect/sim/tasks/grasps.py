"""The hand postures and grasp geometry the scripted experts share: the rig's top-down thumb-middle pinch (thumb
swung under the palm, as the pick demonstration uses), expressed for any hand yaw."""

from __future__ import annotations

import numpy as np

from adaptac_collect.sim.config import PALM_DOWN_QUAT
from adaptac_collect.sim.scripted_operator import CLOSED_HAND_Q, OPEN_HAND_Q
from adaptac_collect.sim.tasks.base import axis_quat, quat_mul, quat_rotate

# TCP relative to the pinch point, hand yaw 0 (palm down, fingers along +x): as ScriptedOperatorConfig.grasp_offset_m
PINCH_OFFSET_M = np.array([-0.070, 0.0, 0.142])
HOVER_M = 0.08  # approach height above the grasp
# Joints "12".."15" of the left hand turn the other way for "12" and "13" (mirrored limits).
LEFT_FLIP = np.array([1.0] * 12 + [-1.0, -1.0, 1.0, 1.0])
FLEXION_JOINTS = np.array([1, 2, 5, 6, 9, 10, 14, 15])  # the joints a person's grip strength varies


def palm_down(yaw: float) -> np.ndarray:
    """Palm-down hand quaternion with the fingers pointing along world yaw `yaw`."""
    return quat_mul(axis_quat([0, 0, 1], yaw), PALM_DOWN_QUAT)


def pinch_pose(point, yaw: float, offset=(0.0, 0.0, 0.0)) -> np.ndarray:
    """The TCP pose that pinches world point `point` with the hand's fingers along `yaw` (offset in the hand's yaw
    frame: x along the fingers, y towards the index finger of a right hand, z up)."""
    q = palm_down(yaw)
    yaw_q = axis_quat([0, 0, 1], yaw)
    position = np.asarray(point, float) + quat_rotate(yaw_q, PINCH_OFFSET_M + np.asarray(offset, float))
    return np.concatenate([position, q])


def hand_postures(side: str, rng: np.random.Generator, grip_jitter: float = 0.06) -> tuple[np.ndarray, np.ndarray]:
    """(open, closed) hand targets with a person's variation in how far the fingers close."""
    flip = LEFT_FLIP if side == "left" else np.ones(16)
    closed = np.asarray(CLOSED_HAND_Q, float).copy()
    closed[FLEXION_JOINTS] += rng.uniform(-grip_jitter, grip_jitter, len(FLEXION_JOINTS))
    return np.asarray(OPEN_HAND_Q, float) * flip, closed * flip
