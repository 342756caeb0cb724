"""A scripted stand-in for the human operator: a repeating pick motion over one object of the simulated rig.

`target(t_s)` is a pure function of time: reach above the object, descend, close the fingers on it, lift a little,
open, return home; then again, with period `period_s`. Poses are (x, y, z, qw, qx, qy, qz) in the base frame.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from adaptac_collect.sim.config import PALM_DOWN_QUAT, SimRigConfig, initial_object_positions

# Top-down pinch of the right hand, palm down: the thumb swings under the palm (joint "12") so its tip pad faces the
# fingertips, and the middle finger's tip pad closes on the object against it. Joint order "0".."15" (index, middle, ring, thumb).
OPEN_HAND_Q = (0.0, 0.6, 0.2, 0.0, 0.0, 0.6, 0.2, 0.0, 0.0, 0.6, 0.2, 0.0, 1.84, 0.0, -0.3, -0.2)
CLOSED_HAND_Q = (0.0, 1.6, 0.3, 0.1, 0.0, 1.6, 0.3, 0.1, 0.0, 1.6, 0.3, 0.1, 1.84, 0.0, 0.4, 0.3)
# Joints "12".."15" of the left hand turn the other way for "12" and "13" (mirrored limits).
_LEFT_FLIP = np.array([1.0] * 12 + [-1.0, -1.0, 1.0, 1.0])
PHASES = ("reach", "descend", "close", "lift", "open", "return")


@dataclass(frozen=True)
class ScriptedOperatorConfig:
    period_s: float = 8.0
    # fraction of the period spent in each phase, in PHASES order (normalised to sum to 1)
    phase_fractions: tuple[float, ...] = (0.2, 0.15, 0.15, 0.15, 0.1, 0.25)
    object_name: str | None = None  # None: the first object of the rig config
    # TCP relative to the object centre at the grasp (base frame, palm-down hand): the palm above the object and
    # shifted back so the object sits between the thumb and middle tip pads (index and ring pass beside it)
    grasp_offset_m: tuple[float, float, float] = (-0.070, 0.0, 0.142)
    hover_m: float = 0.08  # approach height above the grasp pose
    lift_m: float = 0.05
    tcp_quat: tuple[float, float, float, float] = PALM_DOWN_QUAT
    open_hand_q: tuple[float, ...] = OPEN_HAND_Q
    closed_hand_q: tuple[float, ...] = CLOSED_HAND_Q

    def __post_init__(self):
        if self.period_s <= 0:
            raise ValueError(f"period_s must be positive, got {self.period_s}")
        if len(self.phase_fractions) != len(PHASES) or min(self.phase_fractions) < 0 or sum(self.phase_fractions) <= 0:
            raise ValueError(f"phase_fractions needs {len(PHASES)} non-negative values ({', '.join(PHASES)})")


def smooth(s: float) -> float:
    s = min(max(s, 0.0), 1.0)
    return s * s * (3.0 - 2.0 * s)


class ScriptedOperator:
    def __init__(self, rig_config: SimRigConfig | None = None, config: ScriptedOperatorConfig | None = None):
        self.rig_config = rig_config or SimRigConfig()
        self.config = cfg = config or ScriptedOperatorConfig()
        objects = {o.name: o for o in self.rig_config.objects}
        if not objects:
            raise ValueError("the rig config has no objects; the scripted operator needs one to pick")
        name = cfg.object_name or self.rig_config.objects[0].name
        if name not in objects:
            raise ValueError(f"no object {name!r} in the rig config; objects: {sorted(objects)}")
        self.object_name = name
        obj = initial_object_positions(self.rig_config)[name]
        flip = _LEFT_FLIP if self.rig_config.hand_side == "left" else np.ones(16)
        offset = np.array(cfg.grasp_offset_m)
        if self.rig_config.hand_side == "left":
            offset[1] = -offset[1]  # the left thumb sits on the other side
        quat = np.array(cfg.tcp_quat) / np.linalg.norm(cfg.tcp_quat)
        self._home = np.asarray(self.rig_config.arm.home_tcp_pose, dtype=float)
        grasp = obj + offset
        self._grasp = np.concatenate([grasp, quat])
        self._above = np.concatenate([grasp + [0, 0, cfg.hover_m], quat])
        self._lifted = np.concatenate([grasp + [0, 0, cfg.lift_m], quat])
        self._open = np.asarray(cfg.open_hand_q) * flip
        self._closed = np.asarray(cfg.closed_hand_q) * flip
        fractions = np.asarray(cfg.phase_fractions, dtype=float)
        self._bounds = np.concatenate([[0.0], np.cumsum(fractions / fractions.sum())]) * cfg.period_s

    def phase(self, t_s: float) -> tuple[str, float]:
        """(phase name, progress 0..1 within it) at time t_s."""
        t = float(t_s) % self.config.period_s
        k = int(np.searchsorted(self._bounds, t, side="right")) - 1
        k = min(max(k, 0), len(PHASES) - 1)
        span = self._bounds[k + 1] - self._bounds[k]
        return PHASES[k], (t - self._bounds[k]) / span if span > 0 else 1.0

    def target(self, t_s: float) -> tuple[np.ndarray, np.ndarray]:
        """(TCP pose (7,), hand joint targets (16,)) at time t_s."""
        name, s = self.phase(t_s)
        s = smooth(s)
        home_pose = np.concatenate([self._home[:3], self._home[3:] / np.linalg.norm(self._home[3:])])

        def blend(a, b):
            return (1.0 - s) * a + s * b

        if name == "reach":
            pose, hand = blend_pose(home_pose, self._above, s), self._open
        elif name == "descend":
            pose, hand = blend_pose(self._above, self._grasp, s), self._open
        elif name == "close":
            pose, hand = self._grasp, blend(self._open, self._closed)
        elif name == "lift":
            pose, hand = blend_pose(self._grasp, self._lifted, s), self._closed
        elif name == "open":
            pose, hand = self._lifted, blend(self._closed, self._open)
        else:
            pose, hand = blend_pose(self._lifted, home_pose, s), self._open
        return pose.copy(), np.asarray(hand, dtype=float).copy()


def blend_pose(a: np.ndarray, b: np.ndarray, s: float) -> np.ndarray:
    """Linear position, normalised-linear quaternion (shortest arc) interpolation."""
    qa, qb = a[3:], b[3:]
    if qa @ qb < 0:
        qb = -qb
    q = (1.0 - s) * qa + s * qb
    return np.concatenate([(1.0 - s) * a[:3] + s * b[:3], q / np.linalg.norm(q)])
