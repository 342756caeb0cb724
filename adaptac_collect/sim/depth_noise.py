"""The L515-like depth noise of the simulated camera (`DepthNoiseConfig`): what makes the rendered depth look like
the paper's camera, so that touch has to make up for what vision misses.

Applied to each rendered frame: (1) holes at depth edges (pixels whose 4-neighbourhood jumps by more than
`edge_jump_mm`, dropped with `edge_hole_probability`), (2) missing returns on dark and on specular (near-white)
surfaces, judged from the colour of the same pixel, (3) Gaussian noise with sigma = sigma_mm + sigma_mm_per_m2 z^2.
Deterministic: the random stream of frame k is seeded by (rig seed, k).
"""

from __future__ import annotations

import numpy as np

from adaptac_collect.sim.config import DepthNoiseConfig

LUMA_WEIGHTS = np.array([0.299, 0.587, 0.114], dtype=np.float32)  # ITU-R BT.601
MAX_DEPTH_MM = np.iinfo(np.uint16).max


def depth_edges(depth_mm: np.ndarray, jump_mm: float) -> np.ndarray:
    """(H, W) bool: pixels next to a depth discontinuity (a missing return counts as far)."""
    z = depth_mm.astype(np.float32)
    z[depth_mm == 0] = MAX_DEPTH_MM
    edges = np.zeros(z.shape, dtype=bool)
    dy = np.abs(np.diff(z, axis=0)) > jump_mm
    dx = np.abs(np.diff(z, axis=1)) > jump_mm
    edges[1:] |= dy
    edges[:-1] |= dy
    edges[:, 1:] |= dx
    edges[:, :-1] |= dx
    return edges


def apply_depth_noise(depth_mm: np.ndarray, colour: np.ndarray, config: DepthNoiseConfig, seed: int,
                      frame_index: int) -> np.ndarray:
    """-> a noisy copy of `depth_mm` ((H, W) uint16 mm, 0 = no return); `colour` is the (H, W, 3) RGB frame."""
    if not config.enabled:
        return depth_mm
    rng = np.random.default_rng([int(seed) & 0xFFFFFFFF, int(frame_index)])
    valid = depth_mm > 0
    luma = colour.astype(np.float32) @ LUMA_WEIGHTS
    draw = rng.random(depth_mm.shape, dtype=np.float32)
    hole = depth_edges(depth_mm, config.edge_jump_mm) & (draw < config.edge_hole_probability)
    hole |= (luma < config.dark_luminance) & (draw < config.dark_hole_probability)
    hole |= (luma > config.shiny_luminance) & (draw < config.shiny_hole_probability)
    z_m = depth_mm.astype(np.float32) / 1000.0
    sigma = config.sigma_mm + config.sigma_mm_per_m2 * z_m * z_m
    noisy = depth_mm.astype(np.float32) + sigma * rng.standard_normal(depth_mm.shape, dtype=np.float32)
    out = np.clip(np.rint(noisy), 1, MAX_DEPTH_MM).astype(np.uint16)
    out[~valid | hole] = 0
    return out
