"""Vectorised numpy forward kinematics and position Jacobians of selected links of a URDF tree.

Built once from URDF text (`LeapHandModel(side).urdf_xml()`); then `positions_and_jacobians(q)` works on any batch
shape `(..., n_joints)`. Every target link is its own serial chain from the base, padded to a common number of
revolute steps, so one FK pass is a handful of batched 3x3 products whatever the batch size: ~20 numpy calls for a
single frame (the online solver's hot loop) and the same calls for thousands of frames (the offline batch path).
"""

from __future__ import annotations

import xml.etree.ElementTree as ET
from dataclasses import dataclass

import numpy as np

_MOVABLE = ("revolute", "continuous")
_LEVI_CIVITA = np.zeros((3, 3, 3))
_LEVI_CIVITA[0, 1, 2] = _LEVI_CIVITA[1, 2, 0] = _LEVI_CIVITA[2, 0, 1] = 1.0
_LEVI_CIVITA[0, 2, 1] = _LEVI_CIVITA[2, 1, 0] = _LEVI_CIVITA[1, 0, 2] = -1.0
_SMALL_BATCH = 512  # elements; below this the einsum path is faster
_SUPPORTED = _MOVABLE + ("fixed",)


def rpy_matrix(rpy) -> np.ndarray:
    """URDF fixed-axis roll-pitch-yaw -> rotation, R = Rz(yaw) Ry(pitch) Rx(roll)."""
    r, p, y = rpy
    cr, sr, cp, sp, cy, sy = np.cos(r), np.sin(r), np.cos(p), np.sin(p), np.cos(y), np.sin(y)
    return np.array(
        [
            [cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
            [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
            [-sp, cp * sr, cp * cr],
        ]
    )


def _skew(v: np.ndarray) -> np.ndarray:
    return np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])


@dataclass(frozen=True)
class _Joint:
    name: str
    kind: str
    parent: str
    child: str
    rotation: np.ndarray
    translation: np.ndarray
    axis: np.ndarray


def parse_urdf_joints(urdf_xml: str) -> dict[str, _Joint]:
    """child link name -> the joint that connects it to its parent."""
    try:
        root = ET.fromstring(urdf_xml)
    except ET.ParseError as exc:
        raise ValueError(f"hand model URDF is not valid XML: {exc}") from exc
    by_child: dict[str, _Joint] = {}
    for element in root.iter("joint"):
        name, kind = element.get("name"), element.get("type")
        if kind not in _SUPPORTED:
            raise ValueError(f"URDF joint {name!r} has type {kind!r}; only {_SUPPORTED} are supported")
        if element.find("mimic") is not None:
            raise ValueError(f"URDF joint {name!r} is a mimic joint; mimic joints are not supported")
        origin = element.find("origin")
        xyz = [0.0, 0.0, 0.0] if origin is None else [float(v) for v in origin.get("xyz", "0 0 0").split()]
        rpy = [0.0, 0.0, 0.0] if origin is None else [float(v) for v in origin.get("rpy", "0 0 0").split()]
        axis_el = element.find("axis")
        axis = np.array([1.0, 0.0, 0.0] if axis_el is None else [float(v) for v in axis_el.get("xyz").split()])
        if kind in _MOVABLE:
            axis = axis / np.linalg.norm(axis)
        child = element.find("child").get("link")
        by_child[child] = _Joint(
            name, kind, element.find("parent").get("link"), child, rpy_matrix(rpy), np.array(xyz), axis
        )
    return by_child


class KinematicChain:
    """FK and position Jacobians of `link_names`, w.r.t. joints in `joint_names` order, in `base_link`'s frame."""

    def __init__(self, urdf_xml: str, base_link: str, link_names, joint_names):
        joints = parse_urdf_joints(urdf_xml)
        self.base_link = base_link
        self.link_names = tuple(link_names)
        self.joint_names = tuple(joint_names)
        joint_index = {name: i for i, name in enumerate(self.joint_names)}
        n = len(self.joint_names)

        chains = []  # per link: list of (R_fixed, t_fixed, axis, joint_index) steps, and the tip offset
        for link in self.link_names:
            path = []
            current = link
            while current != base_link:
                if current not in joints:
                    raise ValueError(
                        f"link {current!r} (on the way from {link!r}) has no parent joint and is not the base link "
                        f"{base_link!r}: is {link!r} a link of this hand model?"
                    )
                joint = joints[current]
                path.append(joint)
                current = joint.parent
            path.reverse()
            steps = []
            rot, trans = np.eye(3), np.zeros(3)  # fixed transform accumulated since the last movable joint
            for joint in path:
                # T_acc @ T_origin
                trans = trans + rot @ joint.translation
                rot = rot @ joint.rotation
                if joint.kind in _MOVABLE:
                    if joint.name not in joint_index:
                        raise ValueError(f"URDF joint {joint.name!r} is not among the hand joints {self.joint_names}")
                    steps.append((rot, trans, joint.axis, joint_index[joint.name]))
                    rot, trans = np.eye(3), np.zeros(3)
            chains.append((steps, trans))

        self.num_steps = max(1, max(len(steps) for steps, _ in chains))
        num_links, k = len(chains), self.num_steps
        fixed_rot = np.tile(np.eye(3), (num_links, k, 1, 1))
        fixed_trans = np.zeros((num_links, k, 3))
        axes = np.tile(np.array([0.0, 0.0, 1.0]), (num_links, k, 1))
        step_joint = np.full((num_links, k), n, dtype=np.int64)  # index n = padding (angle 0)
        tip = np.zeros((num_links, 3))
        for c, (steps, tip_trans) in enumerate(chains):
            pad = k - len(steps)  # pad at the front with identity steps
            for s, (rot, trans, axis, j) in enumerate(steps):
                fixed_rot[c, pad + s], fixed_trans[c, pad + s], axes[c, pad + s], step_joint[c, pad + s] = (
                    rot, trans, axis, j,
                )  # fmt: skip
            tip[c] = tip_trans
        skew = np.array([[_skew(a) for a in row] for row in axes])
        # Step transform A = [R_fixed @ Rot(axis, q) | t_fixed] with Rot = I + sin q K + (1 - cos q) K^2 (Rodrigues):
        # A = [1, sin q, 1 - cos q] @ three constant 4x4 factors, one small matmul for every step of a batch.
        factors = np.zeros((num_links, k, 3, 4, 4))
        factors[..., 0, :3, :3] = fixed_rot
        factors[..., 0, :3, 3] = fixed_trans
        factors[..., 0, 3, 3] = 1.0
        factors[..., 1, :3, :3] = fixed_rot @ skew
        factors[..., 2, :3, :3] = fixed_rot @ skew @ skew
        self._factors = factors.reshape(num_links, k, 3, 16)
        # Rot(axis, q) leaves the axis unchanged, so the joint axis in the base frame is R_after_step @ axis.
        self._axes = axes[..., None]  # (L, K, 3, 1)
        self._step_joint = step_joint
        self._tip = np.concatenate([tip, np.ones((num_links, 1))], axis=1)[..., None]  # (L, 4, 1) homogeneous
        onehot = np.zeros((num_links, k, n + 1))
        onehot[np.arange(num_links)[:, None], np.arange(k)[None, :], step_joint] = 1.0
        self._selector = onehot[..., :n]  # (L, K, n): which joint drives each step (padding steps: none)
        # q @ angle_map + phase -> (L, K, 3) arguments whose sines are [1, sin q, 1 - cos q - 1] per step:
        # sin(0 q + pi/2) = 1, sin(q), sin(q - pi/2) = -cos q (the +1 is folded into the constant factor below).
        scales = np.array([0.0, 1.0, 1.0])
        self._angle_map = np.ascontiguousarray(
            (self._selector.reshape(num_links * k, n).T[:, :, None] * scales).reshape(n, num_links * k * 3)
        )
        self._angle_phase = np.tile(np.array([np.pi / 2, 0.0, -np.pi / 2]), num_links * k)
        self._factors[..., 0, :] += self._factors[..., 2, :]  # 1 - cos q = 1 + sin(q - pi/2)
        self.num_joints = n

    def _step_transforms(self, q: np.ndarray) -> np.ndarray:
        """(..., n) -> (..., L, K, 4, 4) transform of every step (fixed origin then joint rotation)."""
        num_links, k = self._factors.shape[:2]
        coeffs = np.sin(q @ self._angle_map + self._angle_phase).reshape(q.shape[:-1] + (num_links, k, 1, 3))
        return (coeffs @ self._factors).reshape(q.shape[:-1] + (num_links, k, 4, 4))

    def _chain_products(self, q: np.ndarray) -> np.ndarray:
        """(..., L, K, 4, 4): base -> frame after each step."""
        steps = self._step_transforms(q)
        frames = np.empty_like(steps)
        frames[..., 0, :, :] = steps[..., 0, :, :]
        for k in range(1, self.num_steps):
            frames[..., k, :, :] = frames[..., k - 1, :, :] @ steps[..., k, :, :]
        return frames

    def positions(self, q: np.ndarray) -> np.ndarray:
        """(..., n) joint angles -> (..., L, 3) link positions in the base frame."""
        q = np.asarray(q, dtype=np.float64)
        steps = self._step_transforms(q)
        frame = steps[..., 0, :, :]
        for k in range(1, self.num_steps):
            frame = frame @ steps[..., k, :, :]
        return (frame @ self._tip)[..., :3, 0]

    def positions_and_jacobians(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(..., n) -> positions (..., L, 3) and d position / d q (..., L, 3, n)."""
        q = np.asarray(q, dtype=np.float64)
        frames = self._chain_products(q)
        tip = (frames[..., -1, :, :] @ self._tip)[..., :3, 0]  # (..., L, 3)
        origins = frames[..., :3, 3]  # (..., L, K, 3): each joint's origin
        axes = (frames[..., :3, :3] @ self._axes)[..., 0]  # (..., L, K, 3)
        lever = tip[..., None, :] - origins
        # d tip / d q_step = axis x (tip - joint origin). For one frame an einsum with the Levi-Civita symbol is the
        # fastest (fewest numpy calls); for batches the explicit components are.
        if lever.size <= _SMALL_BATCH:
            cross = np.einsum("ijk,...j,...k->...i", _LEVI_CIVITA, axes, lever)
        else:
            cross = np.empty_like(lever)
            cross[..., 0] = axes[..., 1] * lever[..., 2] - axes[..., 2] * lever[..., 1]
            cross[..., 1] = axes[..., 2] * lever[..., 0] - axes[..., 0] * lever[..., 2]
            cross[..., 2] = axes[..., 0] * lever[..., 1] - axes[..., 1] * lever[..., 0]
        # Scatter steps onto joints: (..., L, 3, K) @ (L, K, n) -> (..., L, 3, n)
        return tip, np.swapaxes(cross, -1, -2) @ self._selector
