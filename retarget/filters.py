"""First-order low-pass filter for joint targets: y += alpha * (x - y)."""

from __future__ import annotations

import numpy as np


class LowPassFilter:
    """Exponential smoothing; the first sample after `reset()` passes through unchanged.

    The output is a convex combination of inputs, so inputs within joint limits give outputs within them.
    """

    def __init__(self, alpha: float):
        if not 0.0 < alpha <= 1.0:
            raise ValueError(f"low-pass alpha must be in (0, 1] (1 = no filtering), got {alpha}")
        self.alpha = float(alpha)
        self._y: np.ndarray | None = None

    @property
    def value(self) -> np.ndarray | None:
        return None if self._y is None else self._y.copy()

    def reset(self, value: np.ndarray | None = None) -> None:
        self._y = None if value is None else np.array(value, dtype=np.float64)

    def __call__(self, x: np.ndarray) -> np.ndarray:
        x = np.asarray(x, dtype=np.float64)
        if self._y is None:
            self._y = x.copy()
        else:
            self._y = self._y + self.alpha * (x - self._y)
        return self._y.copy()


def low_pass_sequence(x: np.ndarray, alpha: float, update: np.ndarray | None = None) -> np.ndarray:
    """Filter a (T, n) sequence exactly as `LowPassFilter` would frame by frame.

    `update[t] == False` frames do not move the filter: their output repeats the previous output (held frames).
    """
    x = np.asarray(x, dtype=np.float64)
    out = np.empty_like(x)
    lpf = LowPassFilter(alpha)
    last = None
    for t in range(x.shape[0]):
        if update is None or update[t]:
            last = lpf(x[t])
        elif last is None:
            last = x[t].copy()
        out[t] = last
    return out
