"""Net contact force: every taxel's force rotated from its pad frame into the camera frame, summed over all 120
(`pad_forces` and `net_force` come from `retarget.tactile_forces`, shared with the viewer).

The paper's observed net force F_O (Sec. III-A) and the targets of the future-force head. Samples carry newtons;
the policy divides by ``net_force_scale_newton`` (5, AdapTac's net_force_scale) itself.
"""

from __future__ import annotations

import numpy as np

from retarget.tactile_forces import net_force, pad_forces

__all__ = ["clean_tactile", "net_force", "pad_forces", "scale_net_force"]


def clean_tactile(forces: np.ndarray, valid: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Taxel readings (..., 8, 15, 3) + the message's per-pad valid flags (..., 8) -> (readings with every invalid or
    non-finite pad zeroed, pad valid flags). A pad the driver flagged, or one holding NaN/inf, contributes no force."""
    forces = np.asarray(forces, dtype=np.float32)
    valid = np.asarray(valid, dtype=bool) & np.isfinite(forces).all(axis=(-1, -2))
    return np.where(valid[..., None, None], forces, np.float32(0.0)), valid


def scale_net_force(force: np.ndarray, scale_newton: float = 5.0) -> np.ndarray:
    """Newtons -> the model's input scale (AdapTac divides net forces by net_force_scale = 5)."""
    return np.asarray(force) / scale_newton
