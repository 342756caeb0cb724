"""The hand model an episode carries (its URDF attachment): link geometry and batched forward kinematics.

The viewer animates the hand from `/hand/state` by computing every link's pose in the hand base for all samples at
once (the project's one forward kinematics, `retarget.optimizers.kinematics.KinematicChain`) and logging one
`Transform3D` column per link. Parsing the attached URDF,
rather than rebuilding the model from code, renders exactly the hand that was recorded.
"""

from __future__ import annotations

import xml.etree.ElementTree as ET
from dataclasses import dataclass, field

import numpy as np

from retarget.optimizers.kinematics import KinematicChain, UrdfJoint
from retarget.rotations import rpy_to_matrix

DEFAULT_RGBA = (0.6, 0.6, 0.6, 1.0)
MOVING_JOINT_TYPES = ("revolute", "continuous", "prismatic")
# Joints the viewer cannot animate from a joint vector are kept rigid at their origin.
RIGID_JOINT_TYPES = ("fixed", "floating", "planar")


class UrdfError(ValueError):
    """The hand model does not parse as a URDF tree."""


@dataclass(frozen=True)
class Visual:
    kind: str  # box | cylinder | sphere | mesh
    origin: np.ndarray  # (4, 4) geometry in the link frame
    size: tuple[float, ...]  # box: full extents; cylinder: (radius, length); sphere: (radius,); mesh: scale
    rgba: tuple[float, float, float, float] = DEFAULT_RGBA
    mesh_filename: str = ""


@dataclass(frozen=True)
class Joint:
    name: str
    kind: str
    parent: str
    child: str
    origin: np.ndarray  # (4, 4) joint frame in the parent link at q = 0
    axis: np.ndarray  # (3,) unit axis in the joint frame


@dataclass
class UrdfModel:
    name: str
    root: str
    links: list[str]
    visuals: dict[str, list[Visual]] = field(default_factory=dict)
    joints: list[Joint] = field(default_factory=list)  # topological order from the root
    _chains: dict[tuple[str, ...], KinematicChain] = field(default_factory=dict, repr=False, compare=False)

    @property
    def moving_joints(self) -> list[str]:
        return [j.name for j in self.joints if j.kind in MOVING_JOINT_TYPES]

    def forward_kinematics(self, names: list[str] | tuple[str, ...], q: np.ndarray) -> dict[str, np.ndarray]:
        """q (N, len(names)) joint values by `names` -> {link: (N, 4, 4) pose in the root link}. Joints of the model
        missing from `names` stay at 0."""
        q = np.atleast_2d(np.asarray(q, dtype=float))
        if q.shape[1] != len(names):
            raise ValueError(f"joint values have {q.shape[1]} columns for {len(names)} joint names")
        names = tuple(names)
        chain = self._chains.get(names)
        if chain is None:
            joints = [UrdfJoint(j.name, j.kind if j.kind in MOVING_JOINT_TYPES else "fixed", j.parent, j.child,
                                j.origin[:3, :3], j.origin[:3, 3], j.axis) for j in self.joints]
            chain = KinematicChain.from_joints(joints, self.root, [j.child for j in self.joints], names,
                                               missing_joints_at_zero=True)
            self._chains[names] = chain
        link_poses = chain.poses(q)
        poses = {self.root: np.broadcast_to(np.eye(4), (q.shape[0], 4, 4)).copy()}
        poses.update({link: link_poses[:, i] for i, link in enumerate(chain.link_names)})
        return poses


def _floats(text: str | None, default: tuple[float, ...]) -> tuple[float, ...]:
    if text is None:
        return default
    try:
        return tuple(float(v) for v in text.split())
    except ValueError as exc:
        raise UrdfError(f"not a list of numbers: {text!r}") from exc


def _origin(element) -> np.ndarray:
    T = np.eye(4)
    if element is not None:
        T[:3, :3] = rpy_to_matrix(_floats(element.get("rpy"), (0.0, 0.0, 0.0)))
        T[:3, 3] = _floats(element.get("xyz"), (0.0, 0.0, 0.0))
    return T


def _visual(element, materials: dict[str, tuple]) -> Visual | None:
    geometry = element.find("geometry")
    if geometry is None or len(geometry) == 0:
        return None
    shape = geometry[0]
    rgba = DEFAULT_RGBA
    material = element.find("material")
    if material is not None:
        color = material.find("color")
        if color is not None and color.get("rgba"):
            rgba = _floats(color.get("rgba"), DEFAULT_RGBA)
        elif material.get("name") in materials:
            rgba = materials[material.get("name")]
    origin = _origin(element.find("origin"))
    if shape.tag == "box":
        return Visual("box", origin, _floats(shape.get("size"), (0.0, 0.0, 0.0)), rgba)
    if shape.tag == "cylinder":
        return Visual("cylinder", origin, (float(shape.get("radius", 0)), float(shape.get("length", 0))), rgba)
    if shape.tag == "sphere":
        return Visual("sphere", origin, (float(shape.get("radius", 0)),), rgba)
    if shape.tag == "mesh":
        return Visual("mesh", origin, _floats(shape.get("scale"), (1.0, 1.0, 1.0)), rgba, shape.get("filename", ""))
    return None


def parse_urdf(xml: str) -> UrdfModel:
    """A URDF document -> links, visuals and the joint tree in topological order. Raises UrdfError."""
    try:
        robot = ET.fromstring(xml)
    except ET.ParseError as exc:
        raise UrdfError(f"the hand model is not well-formed XML ({exc})") from exc
    if robot.tag != "robot":
        raise UrdfError(f"the hand model's root element is <{robot.tag}>, expected <robot>")
    materials = {}
    for material in robot.findall("material"):
        color = material.find("color")
        if color is not None and material.get("name"):
            materials[material.get("name")] = _floats(color.get("rgba"), DEFAULT_RGBA)
    links = [link.get("name") for link in robot.findall("link")]
    visuals = {}
    for link in robot.findall("link"):
        parsed = [_visual(v, materials) for v in link.findall("visual")]
        visuals[link.get("name")] = [v for v in parsed if v is not None]
    joints = []
    for element in robot.findall("joint"):
        parent, child = element.find("parent"), element.find("child")
        if parent is None or child is None:
            raise UrdfError(f"joint {element.get('name')!r} lacks a parent or child link")
        axis = np.array(_floats(element.find("axis").get("xyz") if element.find("axis") is not None else None,
                                (1.0, 0.0, 0.0)))
        norm = np.linalg.norm(axis)
        joints.append(Joint(element.get("name", ""), element.get("type", "fixed"), parent.get("link"),
                            child.get("link"), _origin(element.find("origin")), axis / norm if norm > 0 else axis))
    children = {j.child for j in joints}
    roots = [name for name in links if name not in children]
    if len(roots) != 1:
        raise UrdfError(f"the hand model must be one tree; it has roots {roots}")
    ordered, frontier = [], [roots[0]]
    while frontier:
        parent = frontier.pop(0)
        for joint in joints:
            if joint.parent == parent:
                ordered.append(joint)
                frontier.append(joint.child)
    if len(ordered) != len(joints):
        unreachable = sorted({j.name for j in joints} - {j.name for j in ordered})
        raise UrdfError(f"joints {unreachable} are not reachable from the root link {roots[0]!r}")
    return UrdfModel(robot.get("name", ""), roots[0], links, visuals, ordered)
