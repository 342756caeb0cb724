"""What the viewer puts into Rerun: every entity path, the archetype column that carries its data and the topic it
comes from. The blueprint shows these entities and the tests read them back from a saved .rrd; both use this one
list, built per episode from its topics (an entity is promised only when its source topic exists)."""

from __future__ import annotations

from dataclasses import dataclass, field

from adaptac_collect.contract import schema
from retarget.tactile_layout import FINGERS, PAD_NAMES
from retarget.hand_model import FINGER_JOINTS

WORLD = "world"  # the robot base frame
TCP = f"{WORLD}/tcp"
HAND = f"{TCP}/hand"
HAND_COMMAND = f"{TCP}/hand_command"
NET_FORCE = f"{HAND}/net_force"
TCP_TRAJECTORY = f"{WORLD}/tcp_trajectory"
TCP_COMMAND_TRAJECTORY = f"{WORLD}/tcp_command_trajectory"
OPERATOR = "operator"
OPERATOR_SKELETON = f"{OPERATOR}/skeleton"
OPERATOR_IMAGE_KEYPOINTS = f"{OPERATOR}/image/keypoints"  # when the tracking camera is not in the episode
HEATMAPS = "tactile/heatmap"
PLOTS = "plots"
INFO = "episode/info"

OTHER_JOINTS = "joints"  # the plot group of joints outside the LEAP finger groups


def camera_entity(camera: str, operator: bool = False) -> str:
    """A robot camera sits in the robot base frame; the operator's tracking camera is not part of that scene."""
    return f"{OPERATOR if operator else WORLD}/camera/{camera}"


def camera_image_entity(camera: str, operator: bool = False) -> str:
    """The pinhole (frustum in 3D, 2D image space below it)."""
    return f"{camera_entity(camera, operator)}/image"


def color_entity(camera: str, operator: bool = False) -> str:
    return f"{camera_image_entity(camera, operator)}/color"


def operator_overlay_entity(camera: str) -> str:
    return f"{camera_image_entity(camera, operator=True)}/operator_hand"


def pointcloud_entity(camera: str) -> str:
    return f"{camera_entity(camera)}/points"


def depth_entity(camera: str) -> str:
    return f"cameras/{camera}/depth"


def link_entity(link: str, command: bool = False) -> str:
    return f"{HAND_COMMAND if command else HAND}/{link}"


def pad_entity(link: str, pad: str) -> str:
    return f"{link_entity(link)}/tactile_{pad}"


def heatmap_entity(pad: str) -> str:
    return f"{HEATMAPS}/{pad}"


def plot_entity(*parts: str) -> str:
    return "/".join((PLOTS, *parts))


@dataclass(frozen=True)
class EntitySpec:
    path: str
    column: str  # the Rerun component column holding the data, as an .rrd names it ("Archetype:field")
    topic: str = ""  # source topic; "" for static entities
    static: bool = False


@dataclass
class EntityPlan:
    """The entities one episode gets, in blueprint order."""

    cameras: list[str] = field(default_factory=list)
    hand_links: list[str] = field(default_factory=list)
    pads: dict[str, str] = field(default_factory=dict)  # pad -> link it is mounted on
    joint_groups: dict[str, list[str]] = field(default_factory=dict)  # plot group -> joint names
    operator_camera: str = ""  # camera the 2D keypoints overlay, "" when it is not in the episode
    entities: dict[str, EntitySpec] = field(default_factory=dict)

    def add(self, path: str, column: str, topic: str = "", static: bool = False) -> None:
        self.entities[path] = EntitySpec(path, column, topic, static)

    def has(self, path: str) -> bool:
        return path in self.entities

    def is_operator_camera(self, camera: str) -> bool:
        return bool(self.operator_camera) and camera == self.operator_camera

    def temporal(self) -> list[EntitySpec]:
        return [e for e in self.entities.values() if not e.static]


def joint_groups_for(joint_names) -> dict[str, list[str]]:
    """Plot groups: one per LEAP finger (thumb first), the remaining joints in one more group."""
    names = list(joint_names)
    groups = {f: [j for j in FINGER_JOINTS[f] if j in names] for f in FINGERS}
    groups = {f: joints for f, joints in groups.items() if joints}
    grouped = {j for joints in groups.values() for j in joints}
    rest = [j for j in names if j not in grouped]
    if rest:
        groups[OTHER_JOINTS] = rest
    return groups


def plan_entities(topics: dict, cameras: list[str], hand_links: list[str], pads: dict[str, str],
                  joint_names=(), operator_camera: str = "") -> EntityPlan:
    """The entity list for an episode with these topics (topic -> TopicInfo), cameras, hand links, pad mounts and
    hand joint names."""
    plan = EntityPlan(cameras=list(cameras), hand_links=list(hand_links), pads=dict(pads),
                      joint_groups=joint_groups_for(joint_names),
                      operator_camera=operator_camera if operator_camera in cameras else "")
    present = {t for t, info in topics.items() if info.count > 0}
    plan.add(INFO, "TextDocument:text", static=True)
    plan.add(WORLD, "TransformAxes3D:axis_length", static=True)
    for camera in cameras:
        color, depth = schema.camera_color_topic(camera), schema.camera_depth_topic(camera)
        operator = plan.is_operator_camera(camera)
        plan.add(camera_entity(camera, operator), "Transform3D:translation", static=True)
        plan.add(camera_image_entity(camera, operator), "Pinhole:image_from_camera", static=True)
        if color in present:
            plan.add(color_entity(camera, operator), "EncodedImage:blob", color)
        if depth in present:
            # 16-bit PNG depth passes through as an encoded depth image; raw 16UC1 is decimated into a DepthImage
            png = getattr(topics[depth], "schema_name", "") == schema.CompressedImage.DESCRIPTOR.full_name
            plan.add(depth_entity(camera), "EncodedDepthImage:blob" if png else "DepthImage:buffer", depth)
            if not operator:
                plan.add(pointcloud_entity(camera), "Points3D:positions", depth)
    if schema.TOPIC_ARM_STATE in present:
        plan.add(TCP, "Transform3D:translation", schema.TOPIC_ARM_STATE)
        plan.add(TCP_TRAJECTORY, "LineStrips3D:strips", static=True)
        plan.add(plot_entity("arm", "tcp_position", "state"), "Scalars:scalars", schema.TOPIC_ARM_STATE)
        plan.add(plot_entity("arm", "wrench"), "Scalars:scalars", schema.TOPIC_ARM_STATE)
    if schema.TOPIC_ARM_COMMAND in present:
        plan.add(TCP_COMMAND_TRAJECTORY, "LineStrips3D:strips", static=True)
        plan.add(plot_entity("arm", "tcp_position", "command"), "Scalars:scalars", schema.TOPIC_ARM_COMMAND)
    for link in hand_links:
        if schema.TOPIC_HAND_STATE in present:
            plan.add(link_entity(link), "Transform3D:translation", schema.TOPIC_HAND_STATE)
        if schema.TOPIC_HAND_COMMAND in present:
            plan.add(link_entity(link, command=True), "Transform3D:translation", schema.TOPIC_HAND_COMMAND)
    for group in plan.joint_groups:
        if schema.TOPIC_HAND_STATE in present:
            plan.add(plot_entity("hand", group, "state"), "Scalars:scalars", schema.TOPIC_HAND_STATE)
        if schema.TOPIC_HAND_COMMAND in present:
            plan.add(plot_entity("hand", group, "command"), "Scalars:scalars", schema.TOPIC_HAND_COMMAND)
    if schema.TOPIC_TACTILE in present:
        for pad in PAD_NAMES:
            plan.add(heatmap_entity(pad), "Image:buffer", schema.TOPIC_TACTILE)
            if pad in pads:
                plan.add(pad_entity(pads[pad], pad), "Arrows3D:vectors", schema.TOPIC_TACTILE)
        plan.add(plot_entity("tactile", "net_force"), "Scalars:scalars", schema.TOPIC_TACTILE)
        plan.add(plot_entity("tactile", "pad_normal_force"), "Scalars:scalars", schema.TOPIC_TACTILE)
        if pads and schema.TOPIC_HAND_STATE in present:
            plan.add(NET_FORCE, "Arrows3D:vectors", schema.TOPIC_TACTILE)
    if schema.TOPIC_ACTION in present:
        for part in ("tcp_xyz", "tcp_rot6d", "hand_joints"):
            plan.add(plot_entity("action", part), "Scalars:scalars", schema.TOPIC_ACTION)
    if schema.TOPIC_OPERATOR_HAND in present:
        plan.add(OPERATOR_SKELETON, "Points3D:positions", schema.TOPIC_OPERATOR_HAND)
        overlay = operator_overlay_entity(plan.operator_camera) if plan.operator_camera else OPERATOR_IMAGE_KEYPOINTS
        plan.add(overlay, "Points2D:positions", schema.TOPIC_OPERATOR_HAND)
        plan.add(plot_entity("operator", "score"), "Scalars:scalars", schema.TOPIC_OPERATOR_HAND)
    if schema.TOPIC_RECORDER_STATS in present:
        for part in ("rate_hz", "dropped", "queue_depth"):
            plan.add(plot_entity("recorder", part), "Scalars:scalars", schema.TOPIC_RECORDER_STATS)
    if schema.TOPIC_POLICY_ATTENTION in present:
        plan.add(plot_entity("policy", "attention"), "Scalars:scalars", schema.TOPIC_POLICY_ATTENTION)
        plan.add(plot_entity("policy", "force"), "Scalars:scalars", schema.TOPIC_POLICY_ATTENTION)
    if schema.TOPIC_RETARGET_DIAGNOSTICS in present:
        plan.add(plot_entity("retarget", "cost"), "Scalars:scalars", schema.TOPIC_RETARGET_DIAGNOSTICS)
    return plan
