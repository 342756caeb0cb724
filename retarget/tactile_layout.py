"""Layout of the 8 tactile pads (first-generation PaXini 3x5) on the LEAP hand.

Conventions every producer and consumer shares:
- pads are ordered finger-major: thumb, index, middle, ring; within a finger tip then pulp;
- taxel k of a pad sits at row k // 3 (along the finger, towards the tip) and column k % 3 (across the finger);
- the pad frame has x across the finger, y along it towards the tip, z along the outward surface normal;
- a taxel reports (fx, fy, fz) in newtons: fx, fy the shear the object applies along pad x/y, and fz >= 0 the normal
  force pressing into the pad (the magnitude of the compressive force along -z).
"""

from __future__ import annotations

import numpy as np

FINGERS = ("thumb", "index", "middle", "ring")
PAD_SEGMENTS = ("tip", "pulp")
PAD_NAMES = tuple(f"{finger}_{segment}" for finger in FINGERS for segment in PAD_SEGMENTS)
NUM_PADS = len(PAD_NAMES)
TAXEL_ROWS = 5
TAXEL_COLS = 3
TAXELS_PER_PAD = TAXEL_ROWS * TAXEL_COLS
FORCE_AXES = 3

# Taxel centres in the pad frame (metres), from the sensor's published grid: x in {-4.7, 0, 4.7} mm,
# y from 3.3 mm to 21.3 mm in 4.5 mm steps.
TAXEL_PITCH_X_M = 0.0047
TAXEL_PITCH_Y_M = 0.0045
TAXEL_FIRST_ROW_Y_M = 0.0033


def taxel_positions() -> np.ndarray:
    """(15, 3) taxel centres in the pad frame, metres, in taxel index order."""
    rows, cols = np.divmod(np.arange(TAXELS_PER_PAD), TAXEL_COLS)
    x = (cols - 1) * TAXEL_PITCH_X_M
    y = TAXEL_FIRST_ROW_Y_M + rows * TAXEL_PITCH_Y_M
    return np.stack([x, y, np.zeros_like(x)], axis=1)


def taxel_neighbours() -> list[tuple[int, int]]:
    """Undirected 4-neighbour edges of the 3x5 taxel grid (used by the tactile graph network)."""
    edges = []
    for k in range(TAXELS_PER_PAD):
        row, col = divmod(k, TAXEL_COLS)
        if col + 1 < TAXEL_COLS:
            edges.append((k, k + 1))
        if row + 1 < TAXEL_ROWS:
            edges.append((k, k + TAXEL_COLS))
    return edges
