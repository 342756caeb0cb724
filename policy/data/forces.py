"""Net contact force: every taxel's force rotated from its pad frame into the camera frame, summed over all 120
(`pad_forces` and `net_force` come from `retarget.tactile_forces`, shared with the viewer).

The paper's observed net force F_O (Sec. III-A) and the targets of the future-force head. Samples carry newtons;
the policy divides by ``net_force_scale_newton`` itself, which training derives from the data
(``force_scale_from_data``) so that the force head's clipped output range covers every net force of the dataset.
FoAR's contact threshold is per task; ``contact_threshold_from_data`` picks it from the dataset's force magnitudes.
"""

from __future__ import annotations

import numpy as np

from retarget.tactile_forces import net_force, pad_forces

__all__ = ["clean_tactile", "contact_threshold_from_data", "force_scale_from_data", "net_force", "pad_forces",
           "scale_net_force"]

FORCE_SCALE_MARGIN = 1.1  # the largest net force of the data maps to 1 / 1.1 of the clip range
MIN_FORCE_SCALE_NEWTON = 1.0  # a dataset without contact keeps a scale of at least this
OTSU_LEVELS = 256  # histogram bins of the contact-threshold search (OpenCV's Otsu works on 8-bit levels)


def clean_tactile(forces: np.ndarray, valid: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Taxel readings (..., 8, 15, 3) + the message's per-pad valid flags (..., 8) -> (readings with every invalid or
    non-finite pad zeroed, pad valid flags). A pad the driver flagged, or one holding NaN/inf, contributes no force."""
    forces = np.asarray(forces, dtype=np.float32)
    valid = np.asarray(valid, dtype=bool) & np.isfinite(forces).all(axis=(-1, -2))
    return np.where(valid[..., None, None], forces, np.float32(0.0)), valid


def scale_net_force(force: np.ndarray, scale_newton: float = 5.0) -> np.ndarray:
    """Newtons -> the model's input scale (AdapTac divides net forces by net_force_scale = 5)."""
    return np.asarray(force) / scale_newton


def force_scale_from_data(max_magnitude_newton: float, clip_range: float = 1.0) -> float:
    """Newtons per model unit so that the dataset's largest net-force magnitude (any axis can carry all of it once the
    cloud is rotated by augmentation) lies inside the force head's clip range with a 10 % margin."""
    return max(MIN_FORCE_SCALE_NEWTON, FORCE_SCALE_MARGIN * float(max_magnitude_newton) / clip_range)


def contact_threshold_from_data(magnitudes_newton: np.ndarray) -> float:
    """FoAR's contact threshold for one task, from its net-force magnitudes: Otsu's split of their histogram (the
    level that best separates the free-motion cluster near 0 N from the contact cluster). NaN when the data hold no
    spread at all (no contact anywhere), so that the caller can say so."""
    import cv2

    values = np.asarray(magnitudes_newton, dtype=np.float64).reshape(-1)
    values = values[np.isfinite(values)]
    if values.size < 2 or values.max() - values.min() <= 1e-6:
        return float("nan")
    low, high = values.min(), values.max()
    levels = np.round((values - low) / (high - low) * (OTSU_LEVELS - 1)).astype(np.uint8)
    level, _ = cv2.threshold(levels.reshape(1, -1), 0, OTSU_LEVELS - 1, cv2.THRESH_BINARY + cv2.THRESH_OTSU)
    # cv2 puts levels > level in the upper class; every cut inside the gap between the classes splits alike, so take
    # the middle of the gap rather than its lower edge.
    upper = levels > level
    return float(0.5 * (values[~upper].max() + values[upper].min()))
