"""Net contact force: every taxel's force rotated from its pad frame into the camera frame, summed over all 120.

The paper's observed net force F_O (Sec. III-A) and the targets of the future-force head. Samples carry newtons;
the policy divides by ``net_force_scale_newton`` (5, AdapTac's net_force_scale) itself.
"""

from __future__ import annotations

import numpy as np

from retarget.tactile_layout import NUM_PADS, TAXELS_PER_PAD


def clean_tactile(forces: np.ndarray, valid: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Taxel readings (..., 8, 15, 3) + the message's per-pad valid flags (..., 8) -> (readings with every invalid or
    non-finite pad zeroed, pad valid flags). A pad the driver flagged, or one holding NaN/inf, contributes no force."""
    forces = np.asarray(forces, dtype=np.float32)
    valid = np.asarray(valid, dtype=bool) & np.isfinite(forces).all(axis=(-1, -2))
    return np.where(valid[..., None, None], forces, np.float32(0.0)), valid


def pad_forces(pad_rotations: np.ndarray, forces: np.ndarray, reading_signs=(1.0, 1.0, -1.0)) -> np.ndarray:
    """(..., 8, 3) force on each pad in the camera frame: R_camera_pad @ (signs * sum of the pad's readings)."""
    if forces.shape[-3:] != (NUM_PADS, TAXELS_PER_PAD, 3) or pad_rotations.shape[-3:] != (NUM_PADS, 3, 3):
        raise ValueError(
            f"expected rotations (..., 8, 3, 3) and readings (..., 8, 15, 3); got "
            f"{pad_rotations.shape} and {forces.shape}"
        )
    local = forces.sum(axis=-2, dtype=np.float64) * np.asarray(reading_signs, dtype=np.float64)
    return np.einsum("...ij,...j->...i", pad_rotations, local)


def net_force(pad_rotations: np.ndarray, forces: np.ndarray, reading_signs=(1.0, 1.0, -1.0)) -> np.ndarray:
    """(..., 3) net force (N) in the frame of ``pad_rotations`` (camera): the sum over the 8 pads of
    ``pad_forces`` — identical to rotating each taxel separately, since a pad's taxels share its rotation."""
    return pad_forces(pad_rotations, forces, reading_signs).sum(axis=-2)


def scale_net_force(force: np.ndarray, scale_newton: float = 5.0) -> np.ndarray:
    """Newtons -> the model's input scale (AdapTac divides net forces by net_force_scale = 5)."""
    return np.asarray(force) / scale_newton
