"""What the viewer knows about an episode before reading any data: the entity plan (hence the blueprint), the hand,
the cameras and where the 3D view's eye goes."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from adaptac_collect.contract import codec
from adaptac_collect.contract import schema
from adaptac_collect.contract.reader import Episode
from viewer import entities as E
from viewer.hand import HandView, hand_for_episode

DEFAULT_DEPTH_SCALE_M = 0.001  # the contract's 16UC1 depth is millimetres unless the calibration says otherwise
EYE_DISTANCE_FRACTION = 0.7  # the 3D view's eye: this far from the hand towards the camera
EYE_FALLBACK_OFFSET_M = (0.6, -0.6, 0.5)  # where the eye sits relative to the hand when no camera is placed


@dataclass
class CameraModel:
    name: str
    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    depth_scale_m: float
    base_from_camera: np.ndarray | None  # (4, 4), None when the episode does not say where the camera is


@dataclass
class PreparedEpisode:
    """What the viewer knows before reading any data: the plan (hence the blueprint), the hand and the cameras."""

    episode: Episode
    plan: E.EntityPlan
    hand: HandView
    cameras: dict[str, CameraModel]
    joint_names: list[str]
    notes: list[str] = field(default_factory=list)
    eye: tuple[np.ndarray, np.ndarray] | None = None  # (position, look target) of the 3D view, base frame


def _camera_names(topics) -> list[str]:
    names = set()
    for topic in topics:
        parts = topic.split("/")
        if len(parts) == 4 and parts[1] == "camera" and parts[3] in ("color", "depth"):
            names.add(parts[2])
    return sorted(names)


def _first(episode: Episode, topic: str):
    for sample in episode.messages(topic):
        return sample.message
    return None


def _camera_model(episode: Episode, name: str, notes: list[str]) -> CameraModel | None:
    record = episode.calibration.get(f"camera/{name}")
    if record and all(k in record for k in ("width", "height", "fx", "fy", "cx", "cy")):
        extrinsics = record.get("base_from_camera")
        return CameraModel(name, int(record["width"]), int(record["height"]), float(record["fx"]),
                           float(record["fy"]), float(record["cx"]), float(record["cy"]),
                           float(record.get("depth_scale_m", DEFAULT_DEPTH_SCALE_M)),
                           np.asarray(extrinsics, float) if extrinsics is not None else None)
    message = _first(episode, schema.camera_calibration_topic(name))
    if message is None:
        notes.append(f"camera {name!r} has neither calibration metadata nor a calibration topic: its images are "
                     f"not shown")
        return None
    k = codec.intrinsics_from_calibration(message, DEFAULT_DEPTH_SCALE_M)
    notes.append(f"camera {name!r}: calibration metadata missing; intrinsics from its calibration topic, depth scale "
                 f"assumed 1 mm")
    return CameraModel(name, k.width, k.height, k.fx, k.fy, k.cx, k.cy, k.depth_scale_m, None)


def prepare(episode: Episode) -> PreparedEpisode:
    notes: list[str] = []
    topics = episode.topics()
    hand = hand_for_episode(episode)
    if hand.note:
        notes.append(hand.note)
    cameras = {}
    for name in _camera_names(topics):
        model = _camera_model(episode, name, notes)
        if model is not None:
            cameras[name] = model
            if model.base_from_camera is None:
                notes.append(f"camera {name!r} has no extrinsics: drawn at the robot base")
    joint_names: list[str] = []
    first_state = _first(episode, schema.TOPIC_HAND_STATE) if schema.TOPIC_HAND_STATE in topics else None
    if first_state is not None:
        joint_names = list(first_state.names)
    operator_camera = ""
    if schema.TOPIC_OPERATOR_HAND in topics:
        first_operator = _first(episode, schema.TOPIC_OPERATOR_HAND)
        operator_camera = first_operator.camera if first_operator is not None else ""
    pads = {pad: link for pad, (link, _) in hand.pad_mounts.items()}
    plan = E.plan_entities(topics, list(cameras), list(hand.model.links), pads, joint_names, operator_camera)
    return PreparedEpisode(episode, plan, hand, cameras, joint_names, notes,
                           _eye(episode, cameras, topics, operator_camera))


def _eye(episode: Episode, cameras: dict[str, CameraModel], topics,
         operator_camera: str) -> tuple[np.ndarray, np.ndarray] | None:
    """Look at where the hand starts, from part of the way along the first camera's line of sight (the default
    view fits the whole point cloud, which leaves the hand a few pixels wide)."""
    first_arm = _first(episode, schema.TOPIC_ARM_STATE) if schema.TOPIC_ARM_STATE in topics else None
    if first_arm is None or len(first_arm.tcp_pose) < 3:
        return None
    target = np.asarray(first_arm.tcp_pose[:3], float)
    placed = [c.base_from_camera for name, c in cameras.items() if c.base_from_camera is not None
              and name != operator_camera]
    source = placed[0][:3, 3] if placed else target + np.array(EYE_FALLBACK_OFFSET_M)
    return target + EYE_DISTANCE_FRACTION * (source - target), target
