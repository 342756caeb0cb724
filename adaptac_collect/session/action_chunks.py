"""Action chunks on the control grid: a policy plans H actions for the H control ticks from the one its observation
was taken at; overlapping chunks are blended per tick (ACT's temporal ensembling; RISE's modes act / new / avg).

An action is the policy's 25-D vector in the robot base frame: TCP xyz (3), the first two columns of the TCP
rotation (6) and 16 joint targets. Blending the vectors and re-orthonormalising the rotation columns afterwards is
what ACT and RISE do.
"""

from __future__ import annotations

from typing import Literal

import numpy as np

from retarget.rotations import matrix_to_quat_wxyz, rotation_from_6d

EnsembleMode = Literal["act", "new", "avg"]
ENSEMBLE_MODES = ("act", "new", "avg")
ACTION_DIM = 25


class TemporalEnsembler:
    """Overlapping action chunks -> one action per tick."""

    def __init__(self, mode: EnsembleMode = "act", k: float = 0.01):
        if mode not in ENSEMBLE_MODES:
            raise ValueError(f"ensemble mode must be one of {ENSEMBLE_MODES}, got {mode!r}")
        self.mode, self.k = mode, k
        self._chunks: list[tuple[int, np.ndarray]] = []  # (first tick, (H, D) chunk), oldest first

    def reset(self) -> None:
        self._chunks = []

    def add(self, start_step: int, chunk: np.ndarray) -> None:
        self._chunks.append((int(start_step), np.asarray(chunk, dtype=np.float64)))

    def covers(self, step: int) -> bool:
        return any(s <= step < s + len(c) for s, c in self._chunks)

    def action(self, step: int) -> np.ndarray:
        covering = [c[step - s] for s, c in self._chunks if s <= step < s + len(c)]
        if not covering:
            raise ValueError(f"no action chunk covers step {step}; re-plan before the last chunk runs out")
        if self.mode == "new":
            return covering[-1]
        preds = np.stack(covering)
        if self.mode == "avg":
            return preds.mean(axis=0)
        weights = np.exp(-self.k * np.arange(len(preds)))  # oldest first, as ACT
        return (weights[:, None] * preds).sum(axis=0) / weights.sum()

    def prune(self, step: int) -> None:
        """Forget chunks that end before ``step``."""
        self._chunks = [(s, c) for s, c in self._chunks if s + len(c) > step]


def action_targets(action: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(25,) base-frame action -> (TCP target (7,) x, y, z, qw, qx, qy, qz; hand joint targets (16,))."""
    action = np.asarray(action, dtype=np.float64)
    if action.shape != (ACTION_DIM,):
        raise ValueError(f"an action has {ACTION_DIM} values (xyz, rot6d, 16 joints), got shape {action.shape}")
    quat = matrix_to_quat_wxyz(rotation_from_6d(action[3:9]))
    return np.concatenate([action[0:3], quat]), action[9:25].copy()
