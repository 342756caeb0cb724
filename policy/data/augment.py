"""Random SE(3) augmentation in the camera frame, applied to every geometric quantity of a sample alike.

One 4x4 transform A per sample: cloud points p -> A p, TCP and pad poses T -> A T, force vectors f -> R_A f.
Rotating the scene and the robot together keeps every relative quantity (the TCP's position among the cloud's
points, forces in each pad's frame, joint angles) unchanged, which is what makes the augmented sample a valid one.
"""

from __future__ import annotations

import numpy as np

from policy.data_config import AugmentationConfig


def rotation_zyx(angles_rad) -> np.ndarray:
    """R = Rz(c) @ Ry(b) @ Rx(a) for angles (a, b, c) about x, y, z (RISE's rot_mat order)."""
    a, b, c = angles_rad
    ca, sa, cb, sb, cc, sc = np.cos(a), np.sin(a), np.cos(b), np.sin(b), np.cos(c), np.sin(c)
    rx = np.array([[1, 0, 0], [0, ca, -sa], [0, sa, ca]])
    ry = np.array([[cb, 0, sb], [0, 1, 0], [-sb, 0, cb]])
    rz = np.array([[cc, -sc, 0], [sc, cc, 0], [0, 0, 1]])
    return rz @ ry @ rx


def sample_transform(
    rng: np.random.Generator, config: AugmentationConfig, centroid: np.ndarray | None = None
) -> np.ndarray:
    """A random 4x4: rotation about the camera origin (or ``centroid`` when rotation_center='centroid'),
    then translation, each component uniform in its configured range."""
    angles = np.deg2rad(rng.uniform(config.rotation_min_deg, config.rotation_max_deg))
    translation = rng.uniform(config.translation_min_m, config.translation_max_m)
    transform = np.eye(4)
    rotation = rotation_zyx(angles)
    transform[:3, :3] = rotation
    center = np.zeros(3)
    if config.rotation_center == "centroid":
        if centroid is None:
            raise ValueError("rotation_center='centroid' needs the cloud centroid")
        center = np.asarray(centroid, dtype=float)
    transform[:3, 3] = center - rotation @ center + translation
    return transform


def transform_points(transform: np.ndarray, points: np.ndarray) -> np.ndarray:
    """(N, 3) -> (N, 3) float32."""
    r = transform[:3, :3].astype(np.float32)
    t = transform[:3, 3].astype(np.float32)
    out = points.astype(np.float32, copy=False) @ r.T
    # The translation column by column: a (3,) broadcast over (N, 3) rows runs numpy's inner loop 3 elements at a
    # time and took twice as long as the matrix product (issue 11).
    for axis in range(3):
        out[:, axis] += t[axis]
    return out


def transform_poses(transform: np.ndarray, poses: np.ndarray) -> np.ndarray:
    """(..., 4, 4) -> (..., 4, 4)."""
    return transform @ poses


def rotate_vectors(transform: np.ndarray, vectors: np.ndarray) -> np.ndarray:
    """(..., 3) free vectors (forces) -> rotated, translation ignored."""
    return vectors @ transform[:3, :3].T


def jitter_colors(rng: np.random.Generator, rgb: np.ndarray, config: AugmentationConfig) -> np.ndarray:
    """Brightness, contrast and saturation jitter of per-point colours (N, 3) in [0, 255], as torchvision's
    ColorJitter factors (each uniform in [1 - x, 1 + x]), applied with ``color_jitter_probability``."""
    rgb = rgb.astype(np.float32)
    if config.color_jitter_probability <= 0 or rng.random() >= config.color_jitter_probability or len(rgb) == 0:
        return rgb
    luma_weights = np.array([0.299, 0.587, 0.114], np.float32)
    b = rng.uniform(max(0.0, 1 - config.brightness), 1 + config.brightness)
    c = rng.uniform(max(0.0, 1 - config.contrast), 1 + config.contrast)
    s = rng.uniform(max(0.0, 1 - config.saturation), 1 + config.saturation)
    # In place, and the per-point grey broadcast column by column (same float32 operations, so the same colours as
    # the three-pass form; a broadcast of (N, 1) over (N, 3) runs numpy's inner loop 3 elements at a time).
    np.multiply(rgb, np.float32(b), out=rgb)
    np.clip(rgb, 0, 255, out=rgb)
    mean_gray = np.float32((rgb @ luma_weights).mean())
    rgb -= mean_gray
    rgb *= np.float32(c)
    rgb += mean_gray
    np.clip(rgb, 0, 255, out=rgb)
    gray = rgb @ luma_weights
    for channel in range(3):
        column = rgb[:, channel]
        column -= gray
        column *= np.float32(s)
        column += gray
    return np.clip(rgb, 0, 255, out=rgb)
