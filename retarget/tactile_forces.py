"""Contact forces from taxel readings, the one definition the policy (observed net force) and the viewer (taxel
arrows, net force arrow) share.

A PaXini taxel reads (fx, fy, fz) in its pad frame (z = outward palmar normal) with fz > 0 when pressed; the force
the object applies on the pad is `READING_SIGNS * reading`, i.e. pointing into the pad along -z.
"""

from __future__ import annotations

import numpy as np

from retarget.tactile_layout import TAXELS_PER_PAD

READING_SIGNS = (1.0, 1.0, -1.0)


def applied_forces(readings: np.ndarray, reading_signs=READING_SIGNS) -> np.ndarray:
    """(..., 3) taxel readings -> (..., 3) force the object applies, in the pad frame (same dtype as the readings)."""
    readings = np.asarray(readings)
    return readings * np.asarray(reading_signs, dtype=readings.dtype)


def pad_forces(pad_rotations: np.ndarray, readings: np.ndarray, reading_signs=READING_SIGNS) -> np.ndarray:
    """(..., P, 3) force on each pad in the frame of `pad_rotations` (..., P, 3, 3) (R_frame_pad), from readings
    (..., P, 15, 3): R_frame_pad @ (signs * sum of the pad's readings). Summed in float64."""
    pad_rotations, readings = np.asarray(pad_rotations), np.asarray(readings)
    if (readings.shape[-2:] != (TAXELS_PER_PAD, 3) or pad_rotations.shape[-2:] != (3, 3)
            or pad_rotations.shape[-3] != readings.shape[-3]):
        raise ValueError(
            f"expected rotations (..., P, 3, 3) and readings (..., P, {TAXELS_PER_PAD}, 3) for the same pads; got "
            f"{pad_rotations.shape} and {readings.shape}"
        )
    local = readings.sum(axis=-2, dtype=np.float64) * np.asarray(reading_signs, dtype=np.float64)
    return np.einsum("...ij,...j->...i", pad_rotations, local)


def net_force(pad_rotations: np.ndarray, readings: np.ndarray, reading_signs=READING_SIGNS) -> np.ndarray:
    """(..., 3) net force (N) in the frame of `pad_rotations`: the sum over the pads of `pad_forces`, identical to
    rotating each taxel separately, since a pad's taxels share its rotation."""
    return pad_forces(pad_rotations, readings, reading_signs).sum(axis=-2)
