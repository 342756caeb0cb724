"""The tracked wrist pose, steadied: a One Euro filter on position (per camera axis) and rotation, and rejection of
position jumps no hand makes. One filter per episode (`reset`), fed once per new tracked frame with its capture
stamp, so the filter's time base is the camera's, not the control loop's."""

from __future__ import annotations

import math

import numpy as np

from retarget.config import WristFilterConfig
from retarget.rotations import matrix_to_rotvec, rotvec_to_matrix

NS_PER_S = 1e9
MIN_DT_S = 1e-4
MONOCULAR_SOURCES = ("pnp", "pnp_depth_missing")  # wrist positions whose depth is a monocular fit
DEPTH_AXIS = 2  # camera z


def _alpha(cutoff_hz, dt: float):
    tau = 1.0 / (2.0 * math.pi * np.asarray(cutoff_hz, dtype=np.float64))
    return 1.0 / (1.0 + tau / dt)


class WristPoseFilter:
    def __init__(self, config: WristFilterConfig | None = None):
        self.config = config or WristFilterConfig()
        self.reset()

    def reset(self) -> None:
        self._pose: np.ndarray | None = None  # filtered (4, 4)
        self._velocity = np.zeros(3)  # filtered position derivative, m/s
        self._angular_speed = 0.0
        self._stamp_ns: int | None = None
        self._rejected_in_row = 0
        self.rejected = 0  # outliers rejected this episode

    def __call__(self, pose: np.ndarray, stamp_ns: int, source: str = "") -> np.ndarray | None:
        """The filtered (4, 4) pose, or None when this frame's position is rejected as an outlier (hold)."""
        cfg = self.config
        pose = np.asarray(pose, dtype=np.float64)
        if not cfg.enabled:
            return pose
        if self._pose is None or self._stamp_ns is None or stamp_ns <= self._stamp_ns:
            if self._pose is not None and stamp_ns <= self._stamp_ns:
                return self._pose.copy()  # the same (or an older) frame again
            return self._seed(pose, stamp_ns)
        dt = max((stamp_ns - self._stamp_ns) / NS_PER_S, MIN_DT_S)
        if dt > cfg.restart_after_gap_s:
            return self._seed(pose, stamp_ns)
        position, previous = pose[:3, 3], self._pose[:3, 3]
        jump = float(np.linalg.norm(position - previous))
        if jump > cfg.outlier_speed_m_s * dt + cfg.outlier_margin_m:
            self._rejected_in_row += 1
            self.rejected += 1
            if self._rejected_in_row <= cfg.max_rejected_frames:
                return None
            return self._seed(pose, stamp_ns)  # it stayed there: the hand really moved (or the view changed)
        self._rejected_in_row = 0
        # position: per-axis One Euro
        raw_velocity = (position - previous) / dt
        self._velocity += _alpha(cfg.derivative_cutoff_hz, dt) * (raw_velocity - self._velocity)
        min_cutoff, beta = np.full(3, cfg.min_cutoff_hz), np.full(3, cfg.beta)
        if source in MONOCULAR_SOURCES:
            min_cutoff[DEPTH_AXIS], beta[DEPTH_AXIS] = cfg.monocular_depth_min_cutoff_hz, cfg.monocular_depth_beta
        cutoff = min_cutoff + beta * np.abs(self._velocity)
        filtered = self._pose.copy()
        filtered[:3, 3] = previous + _alpha(cutoff, dt) * (position - previous)
        # rotation: One Euro on the angle still to go, applied along its axis
        delta = matrix_to_rotvec(self._pose[:3, :3].T @ pose[:3, :3])
        speed = float(np.linalg.norm(delta)) / dt
        self._angular_speed += float(_alpha(cfg.derivative_cutoff_hz, dt)) * (speed - self._angular_speed)
        cutoff_rot = cfg.rotation_min_cutoff_hz + cfg.rotation_beta * self._angular_speed
        filtered[:3, :3] = self._pose[:3, :3] @ rotvec_to_matrix(float(_alpha(cutoff_rot, dt)) * delta)
        self._pose, self._stamp_ns = filtered, stamp_ns
        return filtered.copy()

    def _seed(self, pose: np.ndarray, stamp_ns: int) -> np.ndarray:
        self._pose, self._stamp_ns = pose.copy(), stamp_ns
        self._velocity[:] = 0.0
        self._angular_speed = 0.0
        self._rejected_in_row = 0
        return pose.copy()
