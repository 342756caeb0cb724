"""Operator wrist pose (camera frame) -> arm TCP target (robot base frame), safe to stream to the arm.

Pipeline per control tick:
1. desired pose: calibration (`base_from_camera`), then either relative motion since the clutch engaged (default:
   TCP at engage + scaled wrist translation, wrist rotation delta applied in the base frame) or the absolute mapping;
   position offset, workspace box clamp;
2. hold: while the clutch is out or the hand is lost, the desired pose stays where it was;
3. rate limiting of the commanded pose: per-axis velocity and acceleration limits with a braking law, so the command
   stops at (never overshoots) the desired position, hence never leaves the box; angular velocity/acceleration
   limits on the rotation.
Engaging, disengaging and re-acquiring the hand never make the target jump: the clutch re-anchors on the current
wrist and the current command.
"""

from __future__ import annotations

import numpy as np

from retarget.config import WristToArmConfig
from retarget.rotations import matrix_to_quat_wxyz as rotation_to_quaternion
from retarget.rotations import matrix_to_pose7, pose7_to_matrix
from retarget.rotations import matrix_to_rotvec as rotation_log
from retarget.rotations import quat_wxyz_to_matrix as quaternion_to_rotation
from retarget.rotations import rotvec_to_matrix as rotation_exp

__all__ = [  # the rotation helpers are re-exported: callers and tests import them from here
    "WristToArm",
    "pose_to_vector",
    "quaternion_to_rotation",
    "rotation_exp",
    "rotation_log",
    "rotation_to_quaternion",
    "vector_to_pose",
]

_EPS = 1e-12


def pose_to_vector(pose: np.ndarray) -> np.ndarray:
    """(4, 4) -> (7,) x, y, z, qw, qx, qy, qz (the `Arm.command_tcp` format)."""
    return matrix_to_pose7(pose)


def vector_to_pose(vector) -> np.ndarray:
    vector = np.asarray(vector, dtype=np.float64)
    if vector.shape != (7,):
        raise ValueError(f"expected a (7,) pose x, y, z, qw, qx, qy, qz, got shape {vector.shape}")
    return pose7_to_matrix(vector)


def _as_pose(pose, what: str) -> np.ndarray:
    arr = np.asarray(pose, dtype=np.float64)
    if arr.shape == (7,):
        return vector_to_pose(arr)
    if arr.shape != (4, 4):
        raise ValueError(f"{what} must be a (4, 4) homogeneous transform or a (7,) pose, got shape {arr.shape}")
    return arr


def _braking_speed(distance: np.ndarray, max_acc: float, dt: float) -> np.ndarray:
    """Largest speed from which a discrete-time stop at `max_acc` decel covers at most `distance`.

    Stopping from v in ticks of dt at decel a covers at most v^2 / (2a) + v dt / 2; solved for v.
    """
    a = max_acc
    return a * (-dt / 2.0 + np.sqrt(dt * dt / 4.0 + 2.0 * np.maximum(distance, 0.0) / a))


class WristToArm:
    """Stateful mapping from tracked wrist poses to rate-limited TCP targets; one per episode (or `reset`)."""

    def __init__(self, initial_tcp_pose, config: WristToArmConfig | None = None):
        self.config = config or WristToArmConfig()
        cfg = self.config
        self._base_from_camera = np.asarray(cfg.base_from_camera, dtype=np.float64)
        if self._base_from_camera.shape != (4, 4):
            raise ValueError("WristToArmConfig.base_from_camera must be a 4x4 matrix (rows)")
        self._lo = np.asarray(cfg.workspace_min, dtype=np.float64)
        self._hi = np.asarray(cfg.workspace_max, dtype=np.float64)
        self.reset(initial_tcp_pose)

    def reset(self, tcp_pose) -> None:
        """Start from the arm's current TCP pose (4x4 or 7-vector); clutch out, at rest."""
        pose = _as_pose(tcp_pose, "tcp_pose")
        self._command = pose.copy()
        self._command[:3, 3] = np.clip(pose[:3, 3], self._lo, self._hi)
        self._desired = self._command.copy()
        self._velocity = np.zeros(3)
        self._angular_velocity = np.zeros(3)
        self._engaged = False
        self._anchor_wrist: np.ndarray | None = None  # wrist pose in the base frame at engage
        self._anchor_tcp: np.ndarray | None = None

    @property
    def engaged(self) -> bool:
        return self._engaged

    @property
    def command(self) -> np.ndarray:
        """Current commanded TCP pose (4, 4)."""
        return self._command.copy()

    @property
    def velocity(self) -> np.ndarray:
        return self._velocity.copy()

    def engage(self) -> None:
        """Clutch in: from the next tracked wrist pose on, the arm follows relative wrist motion."""
        self._engaged = True
        self._anchor_wrist = None  # set on the next tracked pose, so the first engaged tick does not move

    def disengage(self) -> None:
        """Clutch out: the desired pose freezes; the command brakes to it smoothly."""
        self._engaged = False
        self._anchor_wrist = None

    def _desired_from(self, wrist_base: np.ndarray) -> np.ndarray:
        cfg = self.config
        desired = np.eye(4)
        if cfg.relative:
            if self._anchor_wrist is None:
                # Anchor on the current command, which is where the arm actually is being driven: no jump.
                self._anchor_wrist, self._anchor_tcp = wrist_base.copy(), self._command.copy()
            delta_rot = wrist_base[:3, :3] @ self._anchor_wrist[:3, :3].T
            desired[:3, :3] = delta_rot @ self._anchor_tcp[:3, :3]
            desired[:3, 3] = self._anchor_tcp[:3, 3] + cfg.position_scale * (
                wrist_base[:3, 3] - self._anchor_wrist[:3, 3]
            )
        else:
            desired[:3, :3] = wrist_base[:3, :3]
            desired[:3, 3] = cfg.position_scale * wrist_base[:3, 3]
        desired[:3, 3] += np.asarray(cfg.position_offset, dtype=np.float64)
        desired[:3, 3] = np.clip(desired[:3, 3], self._lo, self._hi)
        return desired

    def update(self, wrist_pose_camera=None, tracked: bool = True, dt: float | None = None) -> np.ndarray:
        """One control tick: returns the (4, 4) TCP target in the base frame.

        `wrist_pose_camera` (4, 4) from the tracker; pass `tracked=False` or None/NaN when the hand is lost, which
        holds the last desired pose. In absolute mode (`relative=False`) the clutch still gates motion.
        """
        cfg = self.config
        dt = cfg.control_dt if dt is None else float(dt)
        if not dt > 0:
            raise ValueError(f"dt must be > 0 seconds, got {dt}")
        have_pose = tracked and wrist_pose_camera is not None
        if have_pose:
            wrist = np.asarray(wrist_pose_camera, dtype=np.float64)
            if wrist.shape != (4, 4):
                raise ValueError(f"wrist_pose_camera must be (4, 4), got shape {wrist.shape}")
            have_pose = bool(np.all(np.isfinite(wrist)))
        if not have_pose and cfg.reanchor_after_tracking_loss:
            self._anchor_wrist = None  # re-anchor when the hand comes back
        if have_pose and self._engaged:
            self._desired = self._desired_from(self._base_from_camera @ wrist)
        self._step_position(dt)
        self._step_rotation(dt)
        return self._command.copy()

    def update_vector(self, wrist_pose_camera=None, tracked: bool = True, dt: float | None = None) -> np.ndarray:
        """`update`, returned as the (7,) x, y, z, qw, qx, qy, qz pose `Arm.command_tcp` takes."""
        return pose_to_vector(self.update(wrist_pose_camera, tracked, dt))

    def _step_position(self, dt: float) -> None:
        cfg = self.config
        p, v = self._command[:3, 3], self._velocity
        error = self._desired[:3, 3] - p
        # Speed that still stops at the desired point, per axis; then the velocity and acceleration limits.
        reference = np.sign(error) * np.minimum(
            cfg.max_linear_velocity,
            np.minimum(_braking_speed(np.abs(error), cfg.max_linear_acceleration, dt), np.abs(error) / dt),
        )
        dv_max = cfg.max_linear_acceleration * dt
        v_new = np.clip(v + np.clip(reference - v, -dv_max, dv_max), -cfg.max_linear_velocity, cfg.max_linear_velocity)
        p_new = p + v_new * dt
        # Safety net against rounding: the braking law keeps the command inside the box on its own.
        p_clamped = np.clip(p_new, self._lo, self._hi)
        v_new = np.where(p_clamped != p_new, (p_clamped - p) / dt, v_new)
        self._command[:3, 3] = p_clamped
        self._velocity = v_new

    def _step_rotation(self, dt: float) -> None:
        cfg = self.config
        error = rotation_log(self._desired[:3, :3] @ self._command[:3, :3].T)  # base-frame rotation still to go
        angle = float(np.linalg.norm(error))
        axis = error / angle if angle > _EPS else np.zeros(3)
        speed = min(
            cfg.max_angular_velocity,
            float(_braking_speed(np.array(angle), cfg.max_angular_acceleration, dt)),
            angle / dt,
        )
        reference = axis * speed
        change = reference - self._angular_velocity
        max_change = cfg.max_angular_acceleration * dt
        norm = float(np.linalg.norm(change))
        if norm > max_change:
            change *= max_change / norm
        omega = self._angular_velocity + change
        norm = float(np.linalg.norm(omega))
        if norm > cfg.max_angular_velocity:
            omega *= cfg.max_angular_velocity / norm
        self._command[:3, :3] = rotation_exp(omega * dt) @ self._command[:3, :3]
        self._angular_velocity = omega
