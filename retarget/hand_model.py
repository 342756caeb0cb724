"""The LEAP hand kinematic model: the one source of truth for the rig, the retargeter and the viewer.

Kinematics (joint names "0".."15", origins, axes, limits, link masses, the `*_tip_head` frames) are the published LEAP
numbers of the dex-urdf `leap_hand_{right,left}.urdf`, written here as Python data; nothing is loaded at run time.
Geometry is primitive: the URDF's collision boxes plus one box per soft fingertip (sized to the published tip mesh's
bounding box) and one thin box per tactile pad. Inertials are derived from those boxes (mass from the URDF, spread over
the link's boxes by volume) so that centre of mass and inertia are physically consistent.

Frames, as in the URDF: the root link `base` is the mounting flange; the fingers extend along +z, the palm faces +x
(fingers flex towards +x) and the thumb sits at +y on the right hand, -y on the left.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass
from functools import cached_property

import numpy as np

from retarget.optimizers.kinematics import KinematicChain, UrdfJoint
from retarget.rotations import matrix_to_quat_wxyz as matrix_to_quat
from retarget.rotations import matrix_to_rpy, rpy_to_matrix
from retarget.tactile_layout import (
    FINGERS,
    PAD_NAMES,
    TAXEL_FIRST_ROW_Y_M,
    TAXEL_PITCH_X_M,
    TAXEL_PITCH_Y_M,
    TAXEL_COLS,
    TAXEL_ROWS,
)

JOINT_NAMES: tuple[str, ...] = tuple(str(k) for k in range(16))
FINGER_JOINTS: dict[str, tuple[str, ...]] = {
    "index": ("0", "1", "2", "3"),
    "middle": ("4", "5", "6", "7"),
    "ring": ("8", "9", "10", "11"),
    "thumb": ("12", "13", "14", "15"),
}
FINGERTIP_LINKS: dict[str, str] = {finger: f"{finger}_tip_head" for finger in FINGERS}
SIDES = ("right", "left")

# Real LEAP (TELEOP.md section 5): the Dynamixel reads pi when a joint is at URDF zero ("3.14 rad = flat").
MOTOR_OFFSET_RAD = np.pi
# URDF <limit> effort (N m) and velocity (rad/s), identical for all 16 joints.
JOINT_EFFORT_NM = 0.95
JOINT_VELOCITY_RADPS = 8.48
JOINT_AXIS = (0.0, 0.0, -1.0)

LINK_RGBA = (0.2, 0.2, 0.2, 1.0)
TIP_RGBA = (0.95, 0.95, 0.95, 1.0)
PAD_RGBA = (0.95, 0.55, 0.1, 1.0)
_MATERIAL_NAMES = {LINK_RGBA: "leap_link", TIP_RGBA: "leap_tip", PAD_RGBA: "leap_pad"}

# Tactile pad geometry: the taxel grid of tactile_layout plus a rim, a thin sensor body standing proud of the link
# surface (the PaXini pad is a few millimetres thick), so a pad is what touches first.
PAD_RIM_M = 0.0028
PAD_WIDTH_M = 2 * (TAXEL_PITCH_X_M * (TAXEL_COLS - 1) / 2 + PAD_RIM_M)
PAD_LENGTH_M = 2 * TAXEL_FIRST_ROW_Y_M + TAXEL_PITCH_Y_M * (TAXEL_ROWS - 1)
PAD_THICKNESS_M = 0.003
PAD_STANDOFF_M = 0.0025  # pad surface beyond the link's palmar face
PAD_TOUCH_MARGIN_M = 0.003  # touch-sensor volume beyond the pad box (MJCF only)


# ----------------------------------------------------------------------------------------------------------------------
# Data
# ----------------------------------------------------------------------------------------------------------------------
Vec3 = tuple[float, float, float]


@dataclass(frozen=True)
class Box:
    size: Vec3  # full extents (URDF convention), metres
    xyz: Vec3 = (0.0, 0.0, 0.0)
    rpy: Vec3 = (0.0, 0.0, 0.0)
    rgba: tuple[float, float, float, float] = LINK_RGBA


@dataclass(frozen=True)
class LinkSpec:
    name: str
    mass: float  # kg (URDF); 0 for the massless frames
    boxes: tuple[Box, ...] = ()


@dataclass(frozen=True)
class JointSpec:
    name: str
    parent: str
    child: str
    xyz: Vec3
    rpy: Vec3
    lower: float | None = None  # None: fixed joint
    upper: float | None = None

    @property
    def is_fixed(self) -> bool:
        return self.lower is None


def _boxes(*rows) -> tuple[Box, ...]:
    return tuple(Box(size=s, xyz=x, rpy=r) for x, r, s in rows)


_Z3 = (0.0, 0.0, 0.0)

# Finger link boxes (URDF collision boxes), shared by index/middle/ring.
_MCP_BOXES = _boxes(
    ((0, 0.018, 0.0147), _Z3, (0.02, 0.006, 0.034)),
    ((-0.027, 0.042, 0.015), _Z3, (0.028, 0.04, 0.02)),
    ((-0.0262, 0.02, 0.0146), _Z3, (0.034, 0.006, 0.02)),
    ((-0.0295, 0.035, 0.029), _Z3, (0.02, 0.024, 0.008)),
    ((0, 0.005, 0.03), _Z3, (0.014, 0.02, 0.004)),
    ((0, 0.005, -0.001), _Z3, (0.014, 0.02, 0.004)),
)
_PIP_BOXES = _boxes(((0.0075, -0.0002, -0.011), _Z3, (0.034, 0.026, 0.022)))
_DIP_BOXES = _boxes(
    ((0, -0.02, 0.015), _Z3, (0.016, 0.006, 0.026)),
    ((0, -0.016, 0.015), _Z3, (0.02, 0.004, 0.034)),
    ((0, -0.0045, 0.03), _Z3, (0.014, 0.02, 0.004)),
    ((0, -0.0045, 0), _Z3, (0.014, 0.02, 0.004)),
    ((0.0075, -0.035, 0.015), _Z3, (0.034, 0.022, 0.026)),
)
# The soft white tips: boxes spanning the bounding box of the published tip meshes (x -0.0112..0.0096,
# y -0.0500..-0.0196 (finger) / -0.0621..-0.0315 (thumb), z 0.0024..0.0267 (finger) / -0.0266..-0.0023 (thumb)).
_FINGER_TIP_BOX = Box(size=(0.0208, 0.0304, 0.0243), xyz=(-0.0008, -0.0348, 0.0145), rgba=TIP_RGBA)
_THUMB_TIP_BOX = Box(size=(0.0208, 0.0306, 0.0243), xyz=(-0.0008, -0.0468, -0.0145), rgba=TIP_RGBA)
_FINGERTIP_BOXES = _boxes(
    ((0, -0.017, 0.015), _Z3, (0.02, 0.006, 0.03)),
    ((0, -0.006, 0.03), _Z3, (0.014, 0.022, 0.004)),
    ((0, -0.006, -0.001), _Z3, (0.014, 0.022, 0.004)),
) + (_FINGER_TIP_BOX,)
_THUMB_PIP_BOXES = _boxes(
    ((0, 0, -0.0015), _Z3, (0.018, 0.033, 0.004)),
    ((0, -0.015, -0.013), _Z3, (0.014, 0.004, 0.02)),
    ((0, 0.015, -0.013), _Z3, (0.014, 0.004, 0.02)),
)
_THUMB_DIP_BOXES = _boxes(
    ((0, 0.0105, -0.014), _Z3, (0.02, 0.04, 0.024)),
    ((0, 0.031, -0.015), _Z3, (0.02, 0.004, 0.032)),
    ((0, 0.042, 0.001), _Z3, (0.014, 0.02, 0.004)),
    ((0, 0.042, -0.029), _Z3, (0.014, 0.02, 0.004)),
    ((-0.0135, 0.0175, -0.011656), _Z3, (0.01, 0.024, 0.018)),
)
_THUMB_FINGERTIP_BOXES = _boxes(
    ((0, -0.0085, -0.015), _Z3, (0.02, 0.036, 0.024)),
    ((0, -0.029, -0.014), _Z3, (0.02, 0.004, 0.03)),
    ((0.015, -0.0175, -0.0115), _Z3, (0.008, 0.024, 0.018)),
) + (_THUMB_TIP_BOX,)

_PALM_RIGHT_BOXES = _boxes(
    ((-0.009, 0.008, -0.011), _Z3, (0.022, 0.026, 0.034)),
    ((-0.009, -0.037, -0.011), _Z3, (0.022, 0.026, 0.034)),
    ((-0.009, -0.082, -0.011), _Z3, (0.022, 0.026, 0.034)),
    ((-0.066, -0.078, -0.0115), (0, 0, -0.2967), (0.058, 0.02, 0.046)),
    ((-0.03, -0.035, -0.003), _Z3, (0.02, 0.12, 0.03)),
    ((-0.032, -0.035, -0.024), (0, 0.785, 0), (0.01, 0.12, 0.02)),
    ((-0.048, -0.033, -0.0115), _Z3, (0.024, 0.116, 0.046)),
    ((-0.078, -0.053, -0.0115), _Z3, (0.044, 0.052, 0.046)),
    ((-0.098, -0.009, -0.006), _Z3, (0.004, 0.036, 0.034)),
    ((-0.078, -0.003, 0.01), _Z3, (0.044, 0.056, 0.004)),
)
_PALM_LEFT_BOXES = _boxes(
    ((-0.0848, -0.0996, 0.0152), _Z3, (0.022, 0.026, 0.034)),
    ((-0.0848, -0.0546, 0.0152), _Z3, (0.022, 0.026, 0.034)),
    ((-0.0848, -0.0096, 0.0152), _Z3, (0.022, 0.026, 0.034)),
    ((-0.1428, -0.0126, 0.0147), (0, 0, 0.2967), (0.058, 0.02, 0.046)),
    ((-0.1058, -0.0555, 0.0232), _Z3, (0.02, 0.12, 0.03)),
    ((-0.1078, -0.0555, 0.0002), (0, 0.785, 0), (0.01, 0.12, 0.02)),
    ((-0.1238, -0.0575, 0.0147), _Z3, (0.024, 0.116, 0.046)),
    ((-0.1538, -0.0375, 0.0147), _Z3, (0.044, 0.052, 0.046)),
    ((-0.1738, -0.0815, 0.0202), _Z3, (0.004, 0.036, 0.034)),
    ((-0.1538, -0.0875, 0.0362), _Z3, (0.044, 0.056, 0.004)),
)
_THUMB_BASE_LEFT_BOXES = _boxes(((-0.0069, 0, -0.0109), _Z3, (0.034, 0.026, 0.022)))

_H = 1.57079  # the URDF writes pi/2 this way; keep its numbers so FK matches it exactly
_PI = 3.14159

# Per-side differences: palm link, thumb base link, base->palm origin, palm->MCP and palm->thumb origins, thumb limits.
_SIDE_DATA = {
    "right": dict(
        palm="palm_lower",
        palm_mass=0.237,
        palm_boxes=_PALM_RIGHT_BOXES,
        thumb_base="thumb_temp_base",
        thumb_base_boxes=_PIP_BOXES,
        base_origin=((0, 0.038, 0.098), (0, -_H, 0)),
        mcp_origins={"1": (-0.0070, 0.0230, -0.0187), "5": (-0.0071, -0.0224, -0.0187), "9": (-0.00709, -0.0678, -0.0187)},
        j12=((-0.0693, -0.0012, -0.0216), (0, _H, 0), (-0.349, 2.094)),
        j13=((0, 0.0143, -0.013), (_H, -_H, 0), (-0.47, 2.443)),
    ),
    "left": dict(
        palm="palm_lower_left",
        palm_mass=0.235,
        palm_boxes=_PALM_LEFT_BOXES,
        thumb_base="thumb_left_temp_base",
        thumb_base_boxes=_THUMB_BASE_LEFT_BOXES,
        base_origin=((0.015, 0.055, 0.17), (0, -_H, 0)),
        mcp_origins={"1": (-0.0825, -0.0857, 0.0078), "5": (-0.0825, -0.0403, 0.0078), "9": (-0.0825, 0.0051, 0.0078)},
        j12=((-0.1448, -0.0900, 0.0049), (0, _H, 0), (-2.094, 0.349)),
        j13=((0, -0.0143, -0.013), (-_H, -_H, 0), (-2.443, 0.47)),
    ),
}

# Finger-internal joints and limits (identical on both sides): MCP side, PIP, DIP (and the MCP flex limits).
_MCP_FLEX_LIMITS = (-0.314, 2.23)
_MCP_SIDE_LIMITS = (-1.047, 1.047)
_PIP_LIMITS = (-0.506, 1.885)
_DIP_LIMITS = (-0.366, 2.042)
_FINGER_LINK_SUFFIX = {"index": "", "middle": "_2", "ring": "_3"}
_FINGER_DIP_Y = {"index": -0.0361, "middle": -0.0361, "ring": -0.03609}
_TIP_HEAD_FINGER = (0.0, -0.048, 0.015)
_TIP_HEAD_THUMB = (0.0, -0.06, -0.015)
_LINK_MASS = {"mcp_joint": 0.044, "pip": 0.032, "dip": 0.037, "fingertip": 0.016,
              "thumb_base": 0.032, "thumb_pip": 0.003, "thumb_dip": 0.038, "thumb_fingertip": 0.049}


def _build_tables(side: str) -> tuple[tuple[LinkSpec, ...], tuple[JointSpec, ...]]:
    sd = _SIDE_DATA[side]
    palm = sd["palm"]
    links = [LinkSpec("base", 0.0), LinkSpec(palm, sd["palm_mass"], sd["palm_boxes"])]
    joints = [JointSpec("base_joint", "base", palm, *sd["base_origin"])]
    for finger, first in (("index", 0), ("middle", 4), ("ring", 8)):
        sfx = _FINGER_LINK_SUFFIX[finger]
        mcp, pip, dip, tip = (f"mcp_joint{sfx}", f"pip{sfx}", f"dip{sfx}", f"fingertip{sfx}")
        links += [
            LinkSpec(mcp, _LINK_MASS["mcp_joint"], _MCP_BOXES),
            LinkSpec(pip, _LINK_MASS["pip"], _PIP_BOXES),
            LinkSpec(dip, _LINK_MASS["dip"], _DIP_BOXES),
            LinkSpec(tip, _LINK_MASS["fingertip"], _FINGERTIP_BOXES),
            LinkSpec(FINGERTIP_LINKS[finger], 0.0),
        ]
        flex, side_j, pip_j, dip_j = (str(first + 1), str(first), str(first + 2), str(first + 3))
        joints += [
            JointSpec(flex, palm, mcp, sd["mcp_origins"][flex], (_H, _H, 0), *_MCP_FLEX_LIMITS),
            JointSpec(side_j, mcp, pip, (-0.0122, 0.0381, 0.0145), (-_H, 0, _H), *_MCP_SIDE_LIMITS),
            JointSpec(pip_j, pip, dip, (0.015, 0.0143, -0.013), (_H, -_H, 0), *_PIP_LIMITS),
            JointSpec(dip_j, dip, tip, (0, _FINGER_DIP_Y[finger], 0.0002), (0, 0, 0), *_DIP_LIMITS),
            JointSpec(f"{finger}_tip", tip, FINGERTIP_LINKS[finger], _TIP_HEAD_FINGER, (0, 0, 0)),
        ]
    tb = sd["thumb_base"]
    links += [
        LinkSpec(tb, _LINK_MASS["thumb_base"], sd["thumb_base_boxes"]),
        LinkSpec("thumb_pip", _LINK_MASS["thumb_pip"], _THUMB_PIP_BOXES),
        LinkSpec("thumb_dip", _LINK_MASS["thumb_dip"], _THUMB_DIP_BOXES),
        LinkSpec("thumb_fingertip", _LINK_MASS["thumb_fingertip"], _THUMB_FINGERTIP_BOXES),
        LinkSpec(FINGERTIP_LINKS["thumb"], 0.0),
    ]
    (o12, r12, l12), (o13, r13, l13) = sd["j12"], sd["j13"]
    joints += [
        JointSpec("12", palm, tb, o12, r12, *l12),
        JointSpec("13", tb, "thumb_pip", o13, r13, *l13),
        JointSpec("14", "thumb_pip", "thumb_dip", (0, 0.0145, -0.017), (-_H, 0, 0), -1.20, 1.90),
        JointSpec("15", "thumb_dip", "thumb_fingertip", (0, 0.0466, 0.0002), (0, 0, _PI), -1.34, 1.88),
        JointSpec("thumb_tip", "thumb_fingertip", FINGERTIP_LINKS["thumb"], _TIP_HEAD_THUMB, (0, 0, 0)),
    ]
    return tuple(links), tuple(joints)


# Pad frames in their links (z = outward palmar normal, y towards the tip, x = y cross z). Fingers flex towards the
# link's -x, so the palmar face of the distal and middle finger links is at -x and the tip lies along -y; the thumb's
# middle phalanx (thumb_dip) is turned by pi, so its palmar side is +x and its tip +y.
_R_PAD_DISTAL = np.array([[0.0, 0.0, -1.0], [0.0, -1.0, 0.0], [-1.0, 0.0, 0.0]])  # columns: pad x, y, z in link
_R_PAD_THUMB_DIP = np.array([[0.0, 0.0, 1.0], [0.0, 1.0, 0.0], [-1.0, 0.0, 0.0]])
_FINGER_PALMAR_X = -0.01125  # palmar face of the soft tip / middle phalanx, link x (m)
_THUMB_DIP_PALMAR_X = 0.010
_PAD_MOUNT_DATA = {
    # segment -> (link template, pad origin on the palmar face (before the standoff), rotation); tip pads end flush
    # with the soft tip's end, pulp pads start near the middle phalanx's proximal joint
    "finger_tip": ("fingertip{sfx}", (_FINGER_PALMAR_X, -0.0252, 0.0145), _R_PAD_DISTAL),
    "finger_pulp": ("dip{sfx}", (-0.0100, -0.006, 0.015), _R_PAD_DISTAL),
    "thumb_tip": ("thumb_fingertip", (_FINGER_PALMAR_X, -0.0370, -0.0145), _R_PAD_DISTAL),
    "thumb_pulp": ("thumb_dip", (_THUMB_DIP_PALMAR_X, 0.004, -0.014), _R_PAD_THUMB_DIP),
}


# ----------------------------------------------------------------------------------------------------------------------
# Small geometry helpers
# ----------------------------------------------------------------------------------------------------------------------
def make_transform(xyz, R) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = xyz
    return T


def _fmt(values) -> str:
    return " ".join(f"{float(v):.9g}" for v in values)


def _box_inertia(size, mass) -> np.ndarray:
    a, b, c = size
    return mass / 12.0 * np.diag([b * b + c * c, a * a + c * c, a * a + b * b])


def _link_inertial(link: LinkSpec) -> tuple[np.ndarray, np.ndarray]:
    """(centre of mass (3,), inertia about the CoM in link axes (3, 3)): the link mass spread over its boxes by volume."""
    volumes = np.array([np.prod(b.size) for b in link.boxes])
    masses = link.mass * volumes / volumes.sum()
    centres = np.array([b.xyz for b in link.boxes], dtype=float)
    com = (masses[:, None] * centres).sum(axis=0) / link.mass
    inertia = np.zeros((3, 3))
    for box, m, c in zip(link.boxes, masses, centres):
        R = rpy_to_matrix(box.rpy)
        d = c - com
        inertia += R @ _box_inertia(box.size, m) @ R.T + m * (d @ d * np.eye(3) - np.outer(d, d))
    return com, inertia


@dataclass(frozen=True)
class MjcfOptions:
    """Simulation properties of the hand used when emitting MJCF (not part of the kinematics)."""

    joint_damping: float = 0.05  # N m s/rad
    joint_armature: float = 0.002  # kg m^2, reflected rotor inertia of the geared XC330 servos
    joint_frictionloss: float = 0.001  # N m
    geom_friction: tuple[float, float, float] = (1.0, 0.005, 0.0001)
    contype: int = 2  # hand geoms collide with the world (contype/conaffinity 1) but not with each other
    conaffinity: int = 1
    condim: int = 3
    pad_solref: tuple[float, float] = (0.005, 1.0)  # stiffer contact for the tactile pads (time constant, damping)


class LeapHandModel:
    """Kinematics, limits, tactile pad mounts and MJCF/URDF emitters for one LEAP hand (right or left)."""

    def __init__(self, side: str = "right"):
        if side not in SIDES:
            raise ValueError(f"LEAP hand side must be 'right' or 'left', got {side!r}; pass side='right' or side='left'")
        self.side = side
        self.joint_names = JOINT_NAMES
        self.base_link = "base"
        self.links, self.joints = _build_tables(side)
        self._link_by_name = {link.name: link for link in self.links}
        by_name = {j.name: j for j in self.joints if not j.is_fixed}
        self.lower = np.array([by_name[n].lower for n in JOINT_NAMES], dtype=float)
        self.upper = np.array([by_name[n].upper for n in JOINT_NAMES], dtype=float)
        self.palm_link = _SIDE_DATA[side]["palm"]
        self._moving_links = tuple(j.child for j in self._topological())  # every link but the base, tree order
        joints = [UrdfJoint(j.name, "fixed" if j.is_fixed else "revolute", j.parent, j.child, rpy_to_matrix(j.rpy),
                            np.array(j.xyz, dtype=float), np.array(JOINT_AXIS)) for j in self.joints]
        self._kinematics = KinematicChain.from_joints(joints, self.base_link, self._moving_links, JOINT_NAMES)

    # -- structure -----------------------------------------------------------------------------------------------------
    def _topological(self) -> list[JointSpec]:
        order, frontier = [], [self.base_link]
        while frontier:
            parent = frontier.pop(0)
            for j in self.joints:
                if j.parent == parent:
                    order.append(j)
                    frontier.append(j.child)
        if len(order) != len(self.joints):
            raise AssertionError("LEAP hand tables are not a tree rooted at 'base'")
        return order

    @property
    def link_names(self) -> tuple[str, ...]:
        return tuple(link.name for link in self.links)

    def link(self, name: str) -> LinkSpec:
        return self._link_by_name[name]

    # -- joint space ---------------------------------------------------------------------------------------------------
    def _check_q(self, q) -> np.ndarray:
        q = np.asarray(q, dtype=float)
        if q.shape[-1:] != (16,):
            raise ValueError(f"LEAP joint vector must have a last dimension of 16 (joints '0'..'15'), got {q.shape}")
        return q

    def clamp(self, q) -> np.ndarray:
        return np.clip(self._check_q(q), self.lower, self.upper)

    def motor_from_joint(self, q) -> np.ndarray:
        """Real LEAP motor angles (rad, joint-name order = motor ids 0..15): motor k = q["k"] + pi."""
        return self._check_q(q) + MOTOR_OFFSET_RAD

    def joint_from_motor(self, m) -> np.ndarray:
        return self._check_q(m) - MOTOR_OFFSET_RAD

    # -- kinematics ----------------------------------------------------------------------------------------------------
    def forward_kinematics(self, q) -> dict[str, np.ndarray]:
        """q (..., 16) -> {link name: (..., 4, 4) pose in the base frame}, for every link of the model."""
        q = self._check_q(q)
        link_poses = self._kinematics.poses(q)
        poses = {self.base_link: np.broadcast_to(np.eye(4), q.shape[:-1] + (4, 4)).copy()}
        poses.update({link: link_poses[..., i, :, :] for i, link in enumerate(self._moving_links)})
        return poses

    def fingertip_positions(self, q) -> np.ndarray:
        """(..., 4, 3) tip-head positions in the base frame, fingers in order thumb, index, middle, ring."""
        poses = self.forward_kinematics(q)
        return np.stack([poses[FINGERTIP_LINKS[f]][..., :3, 3] for f in FINGERS], axis=-2)

    # -- tactile pads --------------------------------------------------------------------------------------------------
    def pad_mounts(self) -> dict[str, tuple[str, np.ndarray]]:
        """Pad name -> (link name, 4x4 pad frame in that link). Pad z: outward palmar normal; y: towards the tip."""
        return {name: (link, T.copy()) for name, (link, T) in self._pad_mounts.items()}

    @cached_property
    def _pad_mounts(self) -> dict[str, tuple[str, np.ndarray]]:
        mounts = {}
        for pad in PAD_NAMES:
            finger, segment = pad.split("_")
            key = f"{'thumb' if finger == 'thumb' else 'finger'}_{segment}"
            template, face, R = _PAD_MOUNT_DATA[key]
            link = template.format(sfx=_FINGER_LINK_SUFFIX.get(finger, ""))
            origin = np.asarray(face, dtype=float) + PAD_STANDOFF_M * R[:, 2]
            mounts[pad] = (link, make_transform(origin, R))
        return mounts

    def pad_box(self) -> tuple[np.ndarray, np.ndarray]:
        """(centre, full size) of every pad's sensor box in its pad frame: surface at z = 0, body below it."""
        centre = np.array([0.0, PAD_LENGTH_M / 2, -PAD_THICKNESS_M / 2])
        return centre, np.array([PAD_WIDTH_M, PAD_LENGTH_M, PAD_THICKNESS_M])

    def _pad_boxes_by_link(self) -> dict[str, list[tuple[str, Box]]]:
        centre, size = self.pad_box()
        out: dict[str, list[tuple[str, Box]]] = {}
        for pad, (link, T) in self._pad_mounts.items():
            T_box = T @ make_transform(centre, np.eye(3))
            box = Box(size=tuple(size), xyz=tuple(T_box[:3, 3]), rpy=matrix_to_rpy(T_box[:3, :3]), rgba=PAD_RGBA)
            out.setdefault(link, []).append((pad, box))
        return out

    # -- emitters ------------------------------------------------------------------------------------------------------
    def urdf_xml(self) -> str:
        """Our own URDF (primitive boxes, derived inertials, tactile pads as named boxes). No XML declaration, so the
        string parses directly (pytorch_kinematics, Rerun)."""
        pads = self._pad_boxes_by_link()
        out = [f'<robot name="leap_hand_{self.side}">']
        for link in self.links:
            out.append(f'  <link name="{link.name}">')
            if link.mass > 0:
                com, inertia = _link_inertial(link)
                out.append(f'    <inertial><origin xyz="{_fmt(com)}" rpy="0 0 0"/><mass value="{link.mass:.9g}"/>'
                           f'<inertia ixx="{inertia[0, 0]:.9g}" ixy="{inertia[0, 1]:.9g}" ixz="{inertia[0, 2]:.9g}" '
                           f'iyy="{inertia[1, 1]:.9g}" iyz="{inertia[1, 2]:.9g}" izz="{inertia[2, 2]:.9g}"/></inertial>')
            # (visual/collision elements stay unnamed: pytorch_kinematics' parser warns on every named one)
            for box in list(link.boxes) + [b for _, b in pads.get(link.name, [])]:
                origin = f'<origin xyz="{_fmt(box.xyz)}" rpy="{_fmt(box.rpy)}"/>'
                geometry = f'<geometry><box size="{_fmt(box.size)}"/></geometry>'
                material = f'<material name="{_MATERIAL_NAMES[box.rgba]}"><color rgba="{_fmt(box.rgba)}"/></material>'
                out.append(f"    <visual>{origin}{geometry}{material}</visual>")
                out.append(f"    <collision>{origin}{geometry}</collision>")
            out.append("  </link>")
        for j in self.joints:
            kind = "fixed" if j.is_fixed else "revolute"
            out.append(f'  <joint name="{j.name}" type="{kind}">')
            out.append(f'    <parent link="{j.parent}"/><child link="{j.child}"/>')
            out.append(f'    <origin xyz="{_fmt(j.xyz)}" rpy="{_fmt(j.rpy)}"/>')
            if not j.is_fixed:
                out.append(f'    <axis xyz="{_fmt(JOINT_AXIS)}"/>')
                out.append(f'    <limit lower="{j.lower:.9g}" upper="{j.upper:.9g}" effort="{JOINT_EFFORT_NM}" '
                           f'velocity="{JOINT_VELOCITY_RADPS}"/>')
            out.append("  </joint>")
        out.append("</robot>")
        return "\n".join(out) + "\n"

    def model_hash(self) -> str:
        return hashlib.sha256(self.urdf_xml().encode("utf-8")).hexdigest()

    def mjcf_body(self, name_prefix: str = "", options: MjcfOptions | None = None) -> str:
        """An MJCF <body> subtree rooted at `{prefix}base` for embedding in a scene's worldbody (or in another body).

        Bodies are named `{prefix}{link}`, hinge joints `{prefix}{"0".."15"}`; sites `{prefix}{finger}_tip_head` mark the
        tip frames, `{prefix}{pad}` the pad frames (site frame = pad frame) and `{prefix}{pad}_touch` the volume for
        a touch sensor; pad geoms are `{prefix}{pad}_pad`, the others `{prefix}{link}_box{k}`. Actuators are the scene's business.
        """
        opt = options or MjcfOptions()
        p = name_prefix
        pads = self._pad_boxes_by_link()
        centre, size = self.pad_box()
        children: dict[str, list[JointSpec]] = {}
        for j in self.joints:
            children.setdefault(j.parent, []).append(j)
        geom_common = (f'contype="{opt.contype}" conaffinity="{opt.conaffinity}" condim="{opt.condim}" '
                       f'friction="{_fmt(opt.geom_friction)}"')
        lines: list[str] = []

        def quat_attr(rpy) -> str:
            return _fmt(matrix_to_quat(rpy_to_matrix(rpy)))

        def emit(link_name: str, depth: int, joint: JointSpec | None) -> None:
            ind = "  " * depth
            link = self._link_by_name[link_name]
            if joint is None:
                lines.append(f'{ind}<body name="{p}{link_name}">')
            else:
                lines.append(f'{ind}<body name="{p}{link_name}" pos="{_fmt(joint.xyz)}" quat="{quat_attr(joint.rpy)}">')
            if joint is not None and not joint.is_fixed:
                lines.append(f'{ind}  <joint name="{p}{joint.name}" type="hinge" axis="{_fmt(JOINT_AXIS)}" '
                             f'range="{joint.lower:.9g} {joint.upper:.9g}" limited="true" '
                             f'damping="{opt.joint_damping:.9g}" armature="{opt.joint_armature:.9g}" '
                             f'frictionloss="{opt.joint_frictionloss:.9g}"/>')
            if link.mass > 0:
                com, inertia = _link_inertial(link)
                full = (inertia[0, 0], inertia[1, 1], inertia[2, 2], inertia[0, 1], inertia[0, 2], inertia[1, 2])
                lines.append(f'{ind}  <inertial pos="{_fmt(com)}" mass="{link.mass:.9g}" fullinertia="{_fmt(full)}"/>')
            for k, box in enumerate(link.boxes):
                lines.append(f'{ind}  <geom name="{p}{link_name}_box{k}" type="box" size="{_fmt(np.array(box.size) / 2)}" '
                             f'pos="{_fmt(box.xyz)}" quat="{quat_attr(box.rpy)}" rgba="{_fmt(box.rgba)}" '
                             f'mass="0" {geom_common}/>')
            for pad, box in pads.get(link_name, []):
                lines.append(f'{ind}  <geom name="{p}{pad}_pad" type="box" size="{_fmt(np.array(box.size) / 2)}" '
                             f'pos="{_fmt(box.xyz)}" quat="{quat_attr(box.rpy)}" rgba="{_fmt(box.rgba)}" mass="0" '
                             f'{geom_common} solref="{_fmt(opt.pad_solref)}"/>')
                pad_T = self._pad_mounts[pad][1]
                lines.append(f'{ind}  <site name="{p}{pad}" pos="{_fmt(pad_T[:3, 3])}" '
                             f'quat="{_fmt(matrix_to_quat(pad_T[:3, :3]))}" size="0.002" rgba="1 0 0 0"/>')
                touch_half = size / 2 + PAD_TOUCH_MARGIN_M
                lines.append(f'{ind}  <site name="{p}{pad}_touch" type="box" size="{_fmt(touch_half)}" '
                             f'pos="{_fmt(box.xyz)}" quat="{quat_attr(box.rpy)}" rgba="0 1 0 0"/>')
            for child_joint in children.get(link_name, []):
                child = self._link_by_name[child_joint.child]
                if child.mass == 0 and not child.boxes and child_joint.is_fixed and not children.get(child.name):
                    # massless leaf frame (the *_tip_head links): a site, not a body
                    lines.append(f'{ind}  <site name="{p}{child.name}" pos="{_fmt(child_joint.xyz)}" '
                                 f'quat="{quat_attr(child_joint.rpy)}" size="0.003" rgba="0 0 1 0"/>')
                else:
                    emit(child.name, depth + 1, child_joint)
            lines.append(f"{ind}</body>")

        emit(self.base_link, 0, None)
        return "\n".join(lines) + "\n"

    def mjcf_model(self, name_prefix: str = "", options: MjcfOptions | None = None) -> str:
        """A standalone MJCF document with the hand fixed in the world (for checks and quick looks)."""
        return (f'<mujoco model="leap_hand_{self.side}">\n<compiler angle="radian"/>\n<worldbody>\n'
                f'{self.mjcf_body(name_prefix, options)}</worldbody>\n</mujoco>\n')

