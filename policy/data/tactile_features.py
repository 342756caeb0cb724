"""3DTacDex's canonical tactile representation, as AdapTac feeds it: 120 taxels x 12 features, in the camera frame.

Per taxel (all 15 taxels of a pad share its pose; POLICY.md section 4, robot_tactile_kdl.py coords "original",
space "canonical"):

======== =========================================================================================
channels content
======== =========================================================================================
0:3      pad origin in the camera frame, metres (hand FK of the joint state -> arm TCP pose -> camera)
3:6      pad orientation in the camera frame: Euler angles (scipy ``as_euler("xyz")``) / pi, in [-1, 1]
6:9      canonical taxel position in the pad: 2 (p - centre) / |max - min| of the taxel grid
9:12     taxel force reading (fx, fy, fz) / 50 in the pad's own frame (``tactile_layout`` convention)
======== =========================================================================================

Pads in ``tactile_layout.PAD_NAMES`` order (thumb, index, middle, ring; tip then pulp), taxel k of pad p is node
15 p + k. The graph is the fixed 4-neighbour taxel grid within each pad.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from retarget.tactile_layout import NUM_PADS, PAD_NAMES, TAXELS_PER_PAD, taxel_neighbours, taxel_positions

NUM_TAXELS = NUM_PADS * TAXELS_PER_PAD
FEATURE_CHANNELS = 12
PAD_POSITION = slice(0, 3)
PAD_ORIENTATION = slice(3, 6)
TAXEL_CANONICAL = slice(6, 9)
TAXEL_FORCE = slice(9, 12)


def canonical_taxel_positions() -> np.ndarray:
    """(15, 3) taxel centres normalised as 3DTacDex does: 2 (p - centre) / |max - min| (identical for every pad)."""
    p = taxel_positions()
    lo, hi = p.min(axis=0), p.max(axis=0)
    return 2.0 * (p - (lo + hi) / 2.0) / np.linalg.norm(hi - lo)


_CANONICAL = canonical_taxel_positions().astype(np.float32)


def pad_poses_in_camera(
    hand_model, hand_q: np.ndarray, base_from_tcp: np.ndarray, camera_from_base: np.ndarray
) -> np.ndarray:
    """Joint states (T, 16) + TCP poses in the base (T, 4, 4) + camera extrinsics -> (T, 8, 4, 4) pad frames in the
    camera frame. The LEAP hand's base link is the arm's TCP frame."""
    links = hand_model.forward_kinematics(np.asarray(hand_q, dtype=float))
    mounts = hand_model.pad_mounts()
    camera_from_tcp = camera_from_base @ np.asarray(base_from_tcp, dtype=float)
    pads = [camera_from_tcp @ links[mounts[name][0]] @ mounts[name][1] for name in PAD_NAMES]
    return np.stack(pads, axis=-3)


# Below this |cos(pitch)| the extrinsic x-y-z angles are at gimbal lock (scipy's threshold, on the angle, is 1e-7).
_GIMBAL_LOCK_COS = 1e-7


def _euler_xyz(rotations: np.ndarray) -> np.ndarray:
    """(N, 3, 3) rotations R = Rz(c) Ry(b) Rx(a) -> (N, 3) extrinsic x-y-z angles (a, b, c), scipy's
    as_euler("xyz") in closed form (a pass of scipy's general algorithm per call was ~0.25 ms of an augmented
    sample, issue 11). At gimbal lock (b = +-pi/2) the z angle is 0 and x takes the whole turn, as scipy does."""
    r = rotations
    sin_b = np.clip(-r[:, 2, 0], -1.0, 1.0)
    cos_b = np.hypot(r[:, 0, 0], r[:, 1, 0])
    angles = np.empty((len(r), 3))
    angles[:, 0] = np.arctan2(r[:, 2, 1], r[:, 2, 2])
    angles[:, 1] = np.arctan2(sin_b, cos_b)
    angles[:, 2] = np.arctan2(r[:, 1, 0], r[:, 0, 0])
    locked = cos_b < _GIMBAL_LOCK_COS
    if locked.any():  # R = Ry(+-pi/2) Rx(a) with c = 0: a from the y-z block of the second row
        lock = r[locked]
        angles[locked, 0] = np.arctan2(-lock[:, 1, 2], lock[:, 1, 1])
        angles[locked, 2] = 0.0
    return angles


def pad_orientation_features(rotations: np.ndarray, convention: str = "xyz") -> np.ndarray:
    """(..., 3, 3) -> (..., 3) Euler angles / pi."""
    shape = rotations.shape[:-2]
    flat = np.asarray(rotations, dtype=np.float64).reshape(-1, 3, 3)
    angles = _euler_xyz(flat) if convention == "xyz" else Rotation.from_matrix(flat).as_euler(convention)
    return (angles / np.pi).reshape(*shape, 3)


def tactile_features(
    pad_poses: np.ndarray, forces: np.ndarray, force_scale: float = 50.0, convention: str = "xyz"
) -> np.ndarray:
    """Pad poses (..., 8, 4, 4) in the camera frame + taxel readings (..., 8, 15, 3) -> (..., 120, 12) float32."""
    pad_poses = np.asarray(pad_poses)
    forces = np.asarray(forces)
    lead = pad_poses.shape[:-3]
    if pad_poses.shape[-3:] != (NUM_PADS, 4, 4) or forces.shape != lead + (NUM_PADS, TAXELS_PER_PAD, 3):
        raise ValueError(
            f"expected pad poses (..., {NUM_PADS}, 4, 4) and forces (..., {NUM_PADS}, "
            f"{TAXELS_PER_PAD}, 3) with the same leading shape; got {pad_poses.shape} and {forces.shape}"
        )
    out = np.empty(lead + (NUM_PADS, TAXELS_PER_PAD, FEATURE_CHANNELS), dtype=np.float32)
    out[..., PAD_POSITION] = pad_poses[..., None, :3, 3]
    out[..., PAD_ORIENTATION] = pad_orientation_features(pad_poses[..., :3, :3], convention)[..., None, :]
    out[..., TAXEL_CANONICAL] = _CANONICAL
    out[..., TAXEL_FORCE] = forces / force_scale
    return out.reshape(lead + (NUM_TAXELS, FEATURE_CHANNELS))


def taxel_edge_index(directed: bool = True, self_loops: bool = True) -> np.ndarray:
    """(2, E) int64 edges of the fixed taxel graph: each pad's 4-neighbour 3x5 grid (22 undirected edges per pad,
    176 in all). 3DTacDex's "four" edge set lists both directions and a self-loop per node: 8 x (44 + 15) = 472."""
    pad = np.array(taxel_neighbours(), dtype=np.int64).T
    if directed:
        pad = np.concatenate([pad, pad[::-1]], axis=1)
    if self_loops:
        pad = np.concatenate([pad, np.tile(np.arange(TAXELS_PER_PAD), (2, 1))], axis=1)
    return np.concatenate([pad + p * TAXELS_PER_PAD for p in range(NUM_PADS)], axis=1)
