"""The project's one forward kinematics: vectorised numpy poses, positions and position Jacobians of links of a URDF
tree, used by the retargeting optimizers (hot loop), the hand model and the viewer.

Built once from URDF text (`KinematicChain(urdf_xml, ...)`) or from parsed joints (`KinematicChain.from_joints`); then
`positions_and_jacobians(q)`, `positions(q)` and `poses(q)` work on any batch shape `(..., n_joints)`. The tree is
cut into branches (the longest distinct paths of moving joints from the base), each a serial chain padded to a common
number of steps, so one FK pass is a handful of batched products whatever the batch size: ~20 numpy calls for a
single frame (the online solver's hot loop) and the same calls for thousands of frames (the offline batch path, the
viewer). A link is a step of a branch followed by its fixed offset, so links along one finger share one chain.

Measured against pytorch-kinematics on the LEAP hand (2-core Xeon, float64): one frame's 4 fingertip positions and
Jacobians 25 us here vs ~1.3 ms there; every link of 3000 frames ~10 ms vs ~46 ms. Hence this, not that, in the loop.
"""

from __future__ import annotations

import xml.etree.ElementTree as ET
from collections.abc import Iterable
from dataclasses import dataclass

import numpy as np

from retarget.rotations import rpy_to_matrix

_REVOLUTE = ("revolute", "continuous")
_MOVABLE = _REVOLUTE + ("prismatic",)
_LEVI_CIVITA = np.zeros((3, 3, 3))
_LEVI_CIVITA[0, 1, 2] = _LEVI_CIVITA[1, 2, 0] = _LEVI_CIVITA[2, 0, 1] = 1.0
_LEVI_CIVITA[0, 2, 1] = _LEVI_CIVITA[2, 1, 0] = _LEVI_CIVITA[1, 0, 2] = -1.0
_SMALL_BATCH = 512  # elements; below this the einsum path is faster
_SUPPORTED = _MOVABLE + ("fixed",)


def _skew(v: np.ndarray) -> np.ndarray:
    return np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])


@dataclass(frozen=True)
class UrdfJoint:
    name: str
    kind: str  # revolute | continuous | prismatic | fixed
    parent: str
    child: str
    rotation: np.ndarray  # (3, 3) joint frame in the parent link at q = 0
    translation: np.ndarray  # (3,)
    axis: np.ndarray  # (3,) unit for moving joints, in the joint frame


def parse_urdf_joints(urdf_xml: str, lenient: bool = False) -> dict[str, UrdfJoint]:
    """child link name -> the joint that connects it to its parent.

    Strict (the retargeter's hand): joint types beyond revolute/continuous/prismatic/fixed and mimic joints are
    errors. `lenient` (drawing whatever URDF an episode carries): other types are rigid at their origin and a mimic
    joint moves by its own value."""
    try:
        root = ET.fromstring(urdf_xml)
    except ET.ParseError as exc:
        raise ValueError(f"hand model URDF is not valid XML: {exc}") from exc
    by_child: dict[str, UrdfJoint] = {}
    for element in root.iter("joint"):
        name, kind = element.get("name"), element.get("type")
        if kind not in _SUPPORTED:
            if not lenient:
                raise ValueError(f"URDF joint {name!r} has type {kind!r}; only {_SUPPORTED} are supported")
            kind = "fixed"
        if element.find("mimic") is not None and not lenient:
            raise ValueError(f"URDF joint {name!r} is a mimic joint; mimic joints are not supported")
        origin = element.find("origin")
        xyz = [0.0, 0.0, 0.0] if origin is None else [float(v) for v in origin.get("xyz", "0 0 0").split()]
        rpy = [0.0, 0.0, 0.0] if origin is None else [float(v) for v in origin.get("rpy", "0 0 0").split()]
        axis_el = element.find("axis")
        axis = np.array([1.0, 0.0, 0.0] if axis_el is None else [float(v) for v in axis_el.get("xyz").split()])
        if kind in _MOVABLE:
            axis = axis / np.linalg.norm(axis)
        child = element.find("child").get("link")
        by_child[child] = UrdfJoint(
            name, kind, element.find("parent").get("link"), child, rpy_to_matrix(rpy), np.array(xyz), axis
        )
    return by_child


class KinematicChain:
    """FK and position Jacobians of `link_names`, w.r.t. joints in `joint_names` order, in `base_link`'s frame.

    A moving joint missing from `joint_names` is an error, or, with `missing_joints_at_zero` (implied by `lenient`
    URDF parsing), held at 0."""

    def __init__(self, urdf_xml: str, base_link: str, link_names, joint_names, *, lenient: bool = False):
        self._build(parse_urdf_joints(urdf_xml, lenient).values(), base_link, link_names, joint_names, lenient)

    @classmethod
    def from_joints(cls, joints: Iterable[UrdfJoint], base_link: str, link_names, joint_names,
                    *, missing_joints_at_zero: bool = False) -> KinematicChain:
        chain = cls.__new__(cls)
        chain._build(joints, base_link, link_names, joint_names, missing_joints_at_zero)
        return chain

    def _build(self, joints, base_link, link_names, joint_names, missing_joints_at_zero: bool) -> None:
        by_child = {j.child: j for j in joints}
        self.base_link = base_link
        self.link_names = tuple(link_names)
        self.joint_names = tuple(joint_names)
        joint_index = {name: i for i, name in enumerate(self.joint_names)}
        n = len(self.joint_names)

        # Per link: its moving steps (R_fixed, t_fixed, axis, joint index, prismatic, joint name) and the fixed
        # transform after the last of them.
        per_link = []
        for link in self.link_names:
            path = []
            current = link
            while current != base_link:
                if current not in by_child:
                    raise ValueError(
                        f"link {current!r} (on the way from {link!r}) has no parent joint and is not the base link "
                        f"{base_link!r}: is {link!r} a link of this hand model?"
                    )
                joint = by_child[current]
                path.append(joint)
                current = joint.parent
            path.reverse()
            steps = []
            rot, trans = np.eye(3), np.zeros(3)  # fixed transform accumulated since the last moving joint
            for joint in path:
                # T_acc @ T_origin
                trans = trans + rot @ joint.translation
                rot = rot @ joint.rotation
                if joint.kind not in _MOVABLE:
                    continue
                if joint.name not in joint_index:
                    if missing_joints_at_zero:
                        continue  # at 0 a moving joint is its origin: fold it into the fixed transform
                    raise ValueError(f"URDF joint {joint.name!r} is not among the hand joints {self.joint_names}")
                steps.append((rot, trans, joint.axis, joint_index[joint.name], joint.kind == "prismatic", joint.name))
                rot, trans = np.eye(3), np.zeros(3)
            tip = np.eye(4)
            tip[:3, :3], tip[:3, 3] = rot, trans
            per_link.append((steps, tip))

        # Branches: the distinct longest step paths; every link is (branch, step) on one of them.
        branches: list[list] = []
        keys: list[tuple[str, ...]] = []
        placement: dict[int, tuple[int, int]] = {}  # link index -> (branch, step in the branch, -1: before any)
        for c in sorted(range(len(per_link)), key=lambda i: -len(per_link[i][0])):
            steps = per_link[c][0]
            key = tuple(s[5] for s in steps)
            for b, existing in enumerate(keys):
                if existing[: len(key)] == key:
                    placement[c] = (b, len(key) - 1)
                    break
            else:
                keys.append(key)
                branches.append(steps)
                placement[c] = (len(branches) - 1, len(key) - 1)
        if not branches:
            branches, keys = [[]], [()]
        rooted = any(step < 0 for _, step in placement.values())
        # a leading identity step for links before any moving joint (the base itself, the palm)
        k = max(1, max(len(steps) for steps in branches) + (1 if rooted else 0))
        self.num_steps = k
        num_branches = len(branches)
        fixed_rot = np.tile(np.eye(3), (num_branches, k, 1, 1))
        fixed_trans = np.zeros((num_branches, k, 3))
        axes = np.tile(np.array([0.0, 0.0, 1.0]), (num_branches, k, 1))
        step_joint = np.full((num_branches, k), n, dtype=np.int64)  # index n = padding (angle 0)
        prismatic = np.zeros((num_branches, k), dtype=bool)
        for b, steps in enumerate(branches):
            pad = k - len(steps)  # pad at the front with identity steps
            for s, (rot, trans, axis, j, slide, _) in enumerate(steps):
                fixed_rot[b, pad + s], fixed_trans[b, pad + s], axes[b, pad + s] = rot, trans, axis
                step_joint[b, pad + s], prismatic[b, pad + s] = j, slide
        link_branch = np.array([placement[c][0] for c in range(len(per_link))], dtype=np.int64)
        link_step = np.array([k - len(branches[placement[c][0]]) + placement[c][1] for c in range(len(per_link))],
                             dtype=np.int64)  # fmt: skip
        tips = np.array([tip for _, tip in per_link]).reshape(len(per_link), 4, 4)
        # Each link the end of its own branch, in order: the optimizer's layout, which skips the gathers.
        self._direct = bool(num_branches == len(per_link) and np.array_equal(link_branch, np.arange(len(per_link)))
                            and np.all(link_step == k - 1))  # fmt: skip
        self._link_branch, self._link_step = link_branch, link_step

        skew = np.array([[_skew(a) for a in row] for row in axes])
        # Revolute step A = [R_fixed @ Rot(axis, q) | t_fixed] with Rot = I + sin q K + (1 - cos q) K^2 (Rodrigues):
        # A = [1, sin q, 1 - cos q] @ three constant 4x4 factors, one small matmul for every step of a batch.
        # Prismatic step A = [R_fixed | t_fixed + q R_fixed axis]: the same with coefficients [1, q, 0].
        factors = np.zeros((num_branches, k, 3, 4, 4))
        factors[..., 0, :3, :3] = fixed_rot
        factors[..., 0, :3, 3] = fixed_trans
        factors[..., 0, 3, 3] = 1.0
        factors[..., 1, :3, :3] = np.where(prismatic[..., None, None], 0.0, fixed_rot @ skew)
        factors[..., 1, :3, 3] = np.where(prismatic[..., None], (fixed_rot @ axes[..., None])[..., 0], 0.0)
        factors[..., 2, :3, :3] = np.where(prismatic[..., None, None], 0.0, fixed_rot @ skew @ skew)
        self._factors = factors.reshape(num_branches, k, 3, 16)
        # Rot(axis, q) leaves the axis unchanged, so the joint axis in the base frame is R_after_step @ axis.
        self._axes = axes[..., None]  # (B, K, 3, 1)
        self._step_joint = step_joint
        self._tip = tips[:, :, 3:4]  # (L, 4, 1) homogeneous tip points
        self._tip_pose = tips  # (L, 4, 4)
        onehot = np.zeros((num_branches, k, n + 1))
        onehot[np.arange(num_branches)[:, None], np.arange(k)[None, :], step_joint] = 1.0
        selector = onehot[..., :n]  # (B, K, n): which joint drives each step (padding steps: none)
        # per link: only the steps up to its own drive it
        upto = np.arange(k)[None, :] <= link_step[:, None]  # (L, K)
        self._selector = selector if self._direct else selector[link_branch] * upto[..., None]
        self._prismatic = prismatic if prismatic.any() else None
        # q @ angle_map + phase -> (B, K, 3) arguments whose sines are [1, sin q, 1 - cos q - 1] per step:
        # sin(0 q + pi/2) = 1, sin(q), sin(q - pi/2) = -cos q (the +1 is folded into the constant factor below).
        flat_selector = selector.reshape(num_branches * k, n).T[:, :, None]
        revolute = (~prismatic).reshape(-1)[None, :, None]
        self._angle_map = np.ascontiguousarray(
            (flat_selector * revolute * np.array([0.0, 1.0, 1.0])).reshape(n, num_branches * k * 3)
        )
        self._linear_map = None  # prismatic steps: q itself in the middle coefficient
        if self._prismatic is not None:
            self._linear_map = np.ascontiguousarray(
                (flat_selector * ~revolute * np.array([0.0, 1.0, 0.0])).reshape(n, num_branches * k * 3)
            )
        self._angle_phase = np.tile(np.array([np.pi / 2, 0.0, -np.pi / 2]), num_branches * k)
        self._factors[..., 0, :] += self._factors[..., 2, :]  # 1 - cos q = 1 + sin(q - pi/2)
        self.num_joints = n

    def _step_transforms(self, q: np.ndarray) -> np.ndarray:
        """(..., n) -> (..., B, K, 4, 4) transform of every step (fixed origin then joint motion)."""
        num_branches, k = self._factors.shape[:2]
        coeffs = np.sin(q @ self._angle_map + self._angle_phase)
        if self._linear_map is not None:
            coeffs = coeffs + q @ self._linear_map
        coeffs = coeffs.reshape(q.shape[:-1] + (num_branches, k, 1, 3))
        return (coeffs @ self._factors).reshape(q.shape[:-1] + (num_branches, k, 4, 4))

    def _chain_products(self, q: np.ndarray) -> np.ndarray:
        """(..., B, K, 4, 4): base -> frame after each step."""
        steps = self._step_transforms(q)
        frames = np.empty_like(steps)
        frames[..., 0, :, :] = steps[..., 0, :, :]
        for k in range(1, self.num_steps):
            frames[..., k, :, :] = frames[..., k - 1, :, :] @ steps[..., k, :, :]
        return frames

    def _link_frames(self, frames: np.ndarray) -> np.ndarray:
        """(..., B, K, 4, 4) -> (..., L, 4, 4): the frame of the step each link hangs from."""
        if self._direct:
            return frames[..., -1, :, :]
        return frames[..., self._link_branch, self._link_step, :, :]

    def poses(self, q: np.ndarray) -> np.ndarray:
        """(..., n) joint values -> (..., L, 4, 4) link poses in the base frame."""
        q = np.asarray(q, dtype=np.float64)
        return self._link_frames(self._chain_products(q)) @ self._tip_pose

    def positions(self, q: np.ndarray) -> np.ndarray:
        """(..., n) joint values -> (..., L, 3) link positions in the base frame."""
        q = np.asarray(q, dtype=np.float64)
        if not self._direct:
            return (self._link_frames(self._chain_products(q)) @ self._tip)[..., :3, 0]
        steps = self._step_transforms(q)
        frame = steps[..., 0, :, :]
        for k in range(1, self.num_steps):
            frame = frame @ steps[..., k, :, :]
        return (frame @ self._tip)[..., :3, 0]

    def positions_and_jacobians(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(..., n) -> positions (..., L, 3) and d position / d q (..., L, 3, n)."""
        q = np.asarray(q, dtype=np.float64)
        frames = self._chain_products(q)
        tip = (self._link_frames(frames) @ self._tip)[..., :3, 0]  # (..., L, 3)
        origins = frames[..., :3, 3]  # (..., B, K, 3): each joint's origin
        axes = (frames[..., :3, :3] @ self._axes)[..., 0]  # (..., B, K, 3)
        prismatic = self._prismatic
        if not self._direct:  # per link: the steps of its branch
            origins, axes = origins[..., self._link_branch, :, :], axes[..., self._link_branch, :, :]
            prismatic = None if prismatic is None else prismatic[self._link_branch]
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
        if prismatic is not None:  # d tip / d q_step = the sliding axis
            cross = np.where(prismatic[..., None], axes, cross)
        # Scatter steps onto joints: (..., L, 3, K) @ (L, K, n) -> (..., L, 3, n)
        return tip, np.swapaxes(cross, -1, -2) @ self._selector
