"""Command safety shared by the real drivers: joint clamps, rate limiters for joints and TCP poses, a workspace box,
and a command watchdog.

The drivers apply these on every command, in this order: reject non-finite input, clamp to the joint limits or the
workspace box, then limit the step from the previous command by a maximum speed. The watchdog turns "commands
stopped arriving" into an action: the hand holds its current position, the arm stops.

Poses are (7,) arrays x, y, z (m), qw, qx, qy, qz in the robot base frame, as everywhere in adaptac.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from retarget import rotations

POSE_SIZE = 7
QUATERNION_NORM_TOLERANCE = 1e-3  # a unit quaternion from a solver is rarely normalised to better than this


class UnsafeCommandError(ValueError):
    """A command is malformed (wrong shape, NaN/inf, not a unit quaternion); it is rejected, never sent."""


def require_finite(values: np.ndarray, what: str, expected_shape: tuple[int, ...]) -> np.ndarray:
    array = np.asarray(values, dtype=np.float64)
    if array.shape != expected_shape:
        raise UnsafeCommandError(f"{what} must have shape {expected_shape}, got {array.shape}")
    if not np.all(np.isfinite(array)):
        raise UnsafeCommandError(f"{what} contains NaN or inf ({array.tolist()}); the command was not sent")
    return array


def clamp_joints(positions: np.ndarray, lower: np.ndarray, upper: np.ndarray) -> np.ndarray:
    """Clamp joint targets into [lower, upper] element-wise; rejects non-finite targets."""
    lower = np.asarray(lower, dtype=np.float64)
    upper = np.asarray(upper, dtype=np.float64)
    if np.any(lower > upper):
        raise ValueError(f"joint limits are inverted: lower {lower.tolist()} > upper {upper.tolist()}")
    q = require_finite(positions, "joint target", lower.shape)
    return np.clip(q, lower, upper)


@dataclass(frozen=True)
class WorkspaceBox:
    """Axis-aligned box (base frame, metres) the TCP position is clamped into."""

    lower_m: tuple[float, float, float]
    upper_m: tuple[float, float, float]

    def __post_init__(self):
        if any(lo >= hi for lo, hi in zip(self.lower_m, self.upper_m)):
            raise ValueError(f"workspace box lower {self.lower_m} must be below upper {self.upper_m} on every axis")

    def clamp_pose(self, pose: np.ndarray) -> np.ndarray:
        pose = np.array(pose, dtype=np.float64)
        pose[:3] = np.clip(pose[:3], self.lower_m, self.upper_m)
        return pose


def normalized_pose(pose: np.ndarray) -> np.ndarray:
    """Validate a (7,) pose and return it with a unit quaternion with qw >= 0 (same rotation)."""
    pose = require_finite(pose, "TCP pose", (POSE_SIZE,)).copy()
    norm = float(np.linalg.norm(pose[3:]))
    if abs(norm - 1.0) > QUATERNION_NORM_TOLERANCE:
        raise UnsafeCommandError(
            f"TCP pose quaternion (qw, qx, qy, qz) = {pose[3:].tolist()} has norm {norm:.4f}; send a unit quaternion"
        )
    pose[3:] /= norm
    if pose[3] < 0:
        pose[3:] = -pose[3:]
    return pose


def quaternion_angle(q_from: np.ndarray, q_to: np.ndarray) -> float:
    """Rotation angle (rad, in [0, pi]) between two unit quaternions (w, x, y, z)."""
    return rotations.quaternion_angle(q_from, q_to)


def slerp(q_from: np.ndarray, q_to: np.ndarray, fraction: float) -> np.ndarray:
    """Spherical interpolation along the shorter arc between unit quaternions (w, x, y, z)."""
    return rotations.slerp_wxyz(q_from, q_to, fraction)


class JointRateLimiter:
    """Bounds each joint's change between consecutive commands by `max_velocity * dt`.

    `dt` is the time since the previous command, capped at `max_step_dt_s`, so a command after a long pause still
    moves at most one capped step rather than jumping to the target.
    """

    def __init__(self, max_velocity_rad_s: float | np.ndarray, max_step_dt_s: float = 0.1):
        self.max_velocity = np.asarray(max_velocity_rad_s, dtype=np.float64)
        if np.any(self.max_velocity <= 0):
            raise ValueError(f"max joint velocity must be positive, got {self.max_velocity.tolist()}")
        if max_step_dt_s <= 0:
            raise ValueError(f"max_step_dt_s must be positive, got {max_step_dt_s}")
        self.max_step_dt_s = max_step_dt_s
        self._last: np.ndarray | None = None
        self._last_time_s: float | None = None

    def reset(self, current: np.ndarray, now_s: float) -> None:
        """Start limiting from `current` (e.g. the measured position at start-up or after a hold)."""
        self._last = np.array(current, dtype=np.float64)
        self._last_time_s = now_s

    @property
    def last(self) -> np.ndarray | None:
        return None if self._last is None else self._last.copy()

    def limit(self, target: np.ndarray, now_s: float) -> np.ndarray:
        target = np.asarray(target, dtype=np.float64)
        if self._last is None or self._last_time_s is None:
            self.reset(target, now_s)
            return target.copy()
        dt = min(max(now_s - self._last_time_s, 0.0), self.max_step_dt_s)
        max_step = self.max_velocity * dt
        limited = self._last + np.clip(target - self._last, -max_step, max_step)
        self._last = limited
        self._last_time_s = now_s
        return limited.copy()


class PoseRateLimiter:
    """Bounds the TCP's linear and angular step between consecutive commands by a speed times `dt`.

    The position moves along the straight line to the target, the orientation along the slerp arc, each by at most
    its own bound; `dt` is capped at `max_step_dt_s` as in `JointRateLimiter`.
    """

    def __init__(self, max_linear_speed_m_s: float, max_angular_speed_rad_s: float, max_step_dt_s: float = 0.2):
        if max_linear_speed_m_s <= 0 or max_angular_speed_rad_s <= 0 or max_step_dt_s <= 0:
            raise ValueError(
                "pose rate limits must be positive: "
                f"linear {max_linear_speed_m_s}, angular {max_angular_speed_rad_s}, max_step_dt_s {max_step_dt_s}"
            )
        self.max_linear_speed = max_linear_speed_m_s
        self.max_angular_speed = max_angular_speed_rad_s
        self.max_step_dt_s = max_step_dt_s
        self._last: np.ndarray | None = None
        self._last_time_s: float | None = None

    def reset(self, current_pose: np.ndarray, now_s: float) -> None:
        self._last = normalized_pose(current_pose)
        self._last_time_s = now_s

    @property
    def last(self) -> np.ndarray | None:
        return None if self._last is None else self._last.copy()

    def limit(self, target_pose: np.ndarray, now_s: float) -> np.ndarray:
        target = normalized_pose(target_pose)
        if self._last is None or self._last_time_s is None:
            self.reset(target, now_s)
            return target.copy()
        dt = min(max(now_s - self._last_time_s, 0.0), self.max_step_dt_s)
        result = np.empty(POSE_SIZE)
        delta = target[:3] - self._last[:3]
        distance = float(np.linalg.norm(delta))
        max_distance = self.max_linear_speed * dt
        result[:3] = self._last[:3] + (delta * (max_distance / distance) if distance > max_distance else delta)
        angle = quaternion_angle(self._last[3:], target[3:])
        max_angle = self.max_angular_speed * dt
        fraction = 1.0 if angle <= max_angle else max_angle / angle
        result[3:] = slerp(self._last[3:], target[3:], fraction)
        if result[3] < 0:
            result[3:] = -result[3:]
        self._last = result
        self._last_time_s = now_s
        return result.copy()


class Watchdog:
    """Calls `on_timeout` once when `kick()` has not been called for longer than `timeout_s`.

    Arms on the first kick (a device nobody has commanded yet is not "stalled"), fires at most once per silence,
    and re-arms on the next kick. `check()` evaluates it deterministically (tests, or a driver's own loop);
    `start()` runs a background thread that checks every `timeout_s / 4`. `on_timeout` runs in whichever thread
    called `check`; exceptions it raises are kept in `last_error` and do not kill the thread.
    """

    CHECKS_PER_TIMEOUT = 4

    def __init__(self, timeout_s: float, on_timeout: Callable[[], None], clock: Callable[[], float] = time.monotonic):
        if timeout_s <= 0:
            raise ValueError(f"watchdog timeout must be positive, got {timeout_s}")
        self.timeout_s = timeout_s
        self._on_timeout = on_timeout
        self._clock = clock
        self._lock = threading.Lock()
        self._last_kick_s: float | None = None
        self._fired = False
        self.fire_count = 0
        self.last_error: BaseException | None = None
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    def kick(self) -> None:
        with self._lock:
            self._last_kick_s = self._clock()
            self._fired = False

    @property
    def expired(self) -> bool:
        """True while the watchdog has fired and no kick has come since."""
        with self._lock:
            return self._fired

    def disarm(self) -> None:
        """Forget the last kick (e.g. after a deliberate stop): nothing fires until the next kick."""
        with self._lock:
            self._last_kick_s = None
            self._fired = False

    def check(self, now_s: float | None = None) -> bool:
        """Fire if overdue; returns True when this call fired."""
        with self._lock:
            now = self._clock() if now_s is None else now_s
            if self._last_kick_s is None or self._fired or now - self._last_kick_s <= self.timeout_s:
                return False
            self._fired = True
            self.fire_count += 1
        try:
            self._on_timeout()
        except BaseException as exc:  # noqa: BLE001 - kept for the owner to inspect, the watchdog must keep running
            self.last_error = exc
        return True

    def start(self) -> None:
        if self._thread is not None:
            return
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, name="command-watchdog", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        period = self.timeout_s / self.CHECKS_PER_TIMEOUT
        while not self._stop.wait(period):
            self.check()

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None and self._thread is not threading.current_thread():
            self._thread.join(timeout=1.0)
        self._thread = None
