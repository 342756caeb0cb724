"""The episode contract: topics, message types and metadata keys every writer and reader imports.

One MCAP file per episode, zstd chunks, protobuf encoding. Foxglove's schemas where one fits (images, calibration,
transforms) so Foxglove and `rerun mcap convert` open the file unchanged; project messages (package `adaptac.v1`)
for the rest. The project messages are built here as protobuf descriptors at import (no generated code, so no
protoc/runtime version coupling); the file's FileDescriptorSet carries them, so any protobuf-aware tool decodes them.

Bump SCHEMA_VERSION's minor for additive changes (new fields/topics: old readers keep working), the major for
anything else; readers refuse a major they don't know.
"""

from __future__ import annotations

from dataclasses import dataclass

from foxglove_schemas_protobuf.CameraCalibration_pb2 import CameraCalibration
from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
from foxglove_schemas_protobuf.FrameTransform_pb2 import FrameTransform
from foxglove_schemas_protobuf.FrameTransforms_pb2 import FrameTransforms
from foxglove_schemas_protobuf.RawImage_pb2 import RawImage
from google.protobuf import descriptor_pb2, descriptor_pool, message_factory, timestamp_pb2

SCHEMA_VERSION = "1.1"  # 1.1: depth may be a 16-bit PNG (foxglove.CompressedImage)
SCHEMA_MAJOR = 1
MCAP_PROFILE = "adaptac"
PROTO_PACKAGE = f"adaptac.v{SCHEMA_MAJOR}"

# ---- topics -------------------------------------------------------------------------------------------------------
TOPIC_TF = "/tf"
TOPIC_TACTILE = "/tactile"
TOPIC_HAND_STATE = "/hand/state"
TOPIC_HAND_COMMAND = "/hand/command"
TOPIC_ARM_STATE = "/arm/state"
TOPIC_ARM_COMMAND = "/arm/command"
TOPIC_OPERATOR_HAND = "/operator/hand"
TOPIC_ACTION = "/action"
TOPIC_RECORDER_STATS = "/recorder/stats"
TOPIC_POLICY_ATTENTION = "/policy/attention"
TOPIC_RETARGET_DIAGNOSTICS = "/retarget/diagnostics"


def camera_color_topic(camera: str) -> str:
    return f"/camera/{camera}/color"


def camera_depth_topic(camera: str) -> str:
    return f"/camera/{camera}/depth"


def camera_calibration_topic(camera: str) -> str:
    return f"/camera/{camera}/calibration"


# ---- frames -------------------------------------------------------------------------------------------------------
FRAME_BASE = "base"  # robot base frame (world in the sim rig)
FRAME_TCP = "tcp"  # arm tool centre point = hand base
FRAME_OPERATOR_WRIST = "operator_wrist"


def camera_frame(camera: str) -> str:
    return f"camera_{camera}"


# ---- metadata records and attachments -----------------------------------------------------------------------------
METADATA_EPISODE = "episode"
METADATA_CALIBRATION = "calibration"
METADATA_ROBOT = "robot"
METADATA_EPISODE_END = "episode_end"
ATTACHMENT_HAND_MODEL = "hand_model.urdf"
ATTACHMENT_HAND_MODEL_MEDIA_TYPE = "application/xml"

# The action vector layout (25-D): TCP xyz + 6-D rotation (first two columns of R) in the base frame + 16 joints.
ACTION_LAYOUT = "tcp_xyz(3),tcp_rot6d(6),hand_joints(16)"
ACTION_DIM = 25
DEPTH_ENCODING = "16UC1"  # foxglove.RawImage depth
DEPTH_PNG_FORMAT = "png"  # foxglove.CompressedImage depth: 16-bit greyscale PNG, same units as 16UC1
COLOR_FORMAT = "jpeg"


@dataclass(frozen=True)
class EpisodeInfo:
    """The `episode` metadata record (all values are strings in MCAP)."""

    episode_id: str
    task: str
    operator: str
    rig: str
    hand_side: str
    start_time_ns: int
    software_version: str
    schema_version: str = SCHEMA_VERSION

    def to_record(self) -> dict[str, str]:
        return {k: str(v) for k, v in self.__dict__.items()}

    @classmethod
    def from_record(cls, record: dict[str, str]) -> EpisodeInfo:
        missing = [k for k in cls.__dataclass_fields__ if k not in record]
        if missing:
            raise KeyError(f"episode metadata lacks {missing}")
        values = {k: record[k] for k in cls.__dataclass_fields__}
        values["start_time_ns"] = int(values["start_time_ns"])
        return cls(**values)


# ---- project messages ---------------------------------------------------------------------------------------------
_F = descriptor_pb2.FieldDescriptorProto
_SCALAR = {
    "double": _F.TYPE_DOUBLE,
    "float": _F.TYPE_FLOAT,
    "int64": _F.TYPE_INT64,
    "uint64": _F.TYPE_UINT64,
    "uint32": _F.TYPE_UINT32,
    "int32": _F.TYPE_INT32,
    "bool": _F.TYPE_BOOL,
    "string": _F.TYPE_STRING,
    "bytes": _F.TYPE_BYTES,
}
_TIMESTAMP = ".google.protobuf.Timestamp"

# name -> [(field, type, repeated)], field numbers in list order. Never reorder or renumber; append only.
_MESSAGES: dict[str, list[tuple[str, str, bool]]] = {
    "TactileArray": [
        ("timestamp", _TIMESTAMP, False),
        ("frame_id", "string", False),
        ("pad_names", "string", True),
        ("taxels_per_pad", "uint32", False),
        ("forces", "float", True),  # pad-major (pad, taxel, axis), newtons in each pad's frame
        ("valid", "bool", True),  # per pad
    ],
    "JointArray": [
        ("timestamp", _TIMESTAMP, False),
        ("names", "string", True),
        ("position", "double", True),
        ("velocity", "double", True),
        ("effort", "double", True),
    ],
    "ArmState": [
        ("timestamp", _TIMESTAMP, False),
        ("frame_id", "string", False),
        ("tcp_pose", "double", True),  # x, y, z, qw, qx, qy, qz
        ("joint_positions", "double", True),
        ("external_wrench", "double", True),  # fx, fy, fz, tx, ty, tz
    ],
    "ArmCommand": [
        ("timestamp", _TIMESTAMP, False),
        ("frame_id", "string", False),
        ("tcp_target", "double", True),  # x, y, z, qw, qx, qy, qz
    ],
    "OperatorHand": [
        ("timestamp", _TIMESTAMP, False),
        ("frame_id", "string", False),  # frame of keypoints_3d (MANO wrist frame)
        ("keypoints_3d", "float", True),  # 21 x 3, metres
        ("keypoints_2d", "float", True),  # 21 x 2, pixels
        ("handedness", "string", False),
        ("score", "float", False),
        ("tracked", "bool", False),
        ("wrist_pose_camera", "double", True),  # 4 x 4 row-major
        ("camera", "string", False),
    ],
    "Action": [
        ("timestamp", _TIMESTAMP, False),
        ("layout", "string", False),
        ("values", "double", True),
        ("source", "string", False),  # scripted | teleop | policy | replay
    ],
    "StreamStats": [
        ("topic", "string", False),
        ("received", "uint64", False),
        ("written", "uint64", False),
        ("dropped", "uint64", False),
        ("device_dropped", "uint64", False),
        ("rate_hz", "double", False),
        ("queue_depth", "uint32", False),
        ("max_queue_depth", "uint32", False),
        ("timeouts", "uint64", False),
        ("nan_samples", "uint64", False),  # samples holding NaN (kept as recorded; pads marked invalid)
        ("disconnected", "bool", False),
        ("errors", "uint64", False),  # failed commands / controller steps on this stream
        ("last_error", "string", False),
    ],
    "RecorderStats": [
        ("timestamp", _TIMESTAMP, False),
        ("streams", ".adaptac.v1.StreamStats", True),
        ("elapsed_s", "double", False),
        ("bytes_written", "uint64", False),
        ("process_cpu_s", "double", False),
    ],
    "PolicyAttention": [
        ("timestamp", _TIMESTAMP, False),
        ("labels", "string", True),  # e.g. visual, tactile
        ("weights", "float", True),
        ("observed_force", "float", True),
        ("predicted_force", "float", True),
    ],
    "RetargetDiagnostics": [
        ("timestamp", _TIMESTAMP, False),
        ("tracking_lost", "bool", False),
        ("cost", "double", False),
        ("iterations", "uint32", False),
        ("status", "string", False),
        ("frame_index", "uint64", False),
    ],
}


def _build_file() -> descriptor_pb2.FileDescriptorProto:
    fdp = descriptor_pb2.FileDescriptorProto(
        name=f"adaptac/v{SCHEMA_MAJOR}/episode.proto", package=PROTO_PACKAGE, syntax="proto3"
    )
    fdp.dependency.append(timestamp_pb2.DESCRIPTOR.name)
    for message_name, fields in _MESSAGES.items():
        message = fdp.message_type.add(name=message_name)
        for number, (field_name, type_name, repeated) in enumerate(fields, start=1):
            field = message.field.add(name=field_name, number=number)
            field.label = _F.LABEL_REPEATED if repeated else _F.LABEL_OPTIONAL
            if type_name in _SCALAR:
                field.type = _SCALAR[type_name]
            else:
                field.type = _F.TYPE_MESSAGE
                field.type_name = type_name
    return fdp


def _register() -> dict[str, type]:
    pool = descriptor_pool.Default()
    fdp = _build_file()
    try:
        file_descriptor = pool.FindFileByName(fdp.name)
    except KeyError:
        file_descriptor = pool.Add(fdp)
        file_descriptor = pool.FindFileByName(fdp.name)
    return {
        name: message_factory.GetMessageClass(file_descriptor.message_types_by_name[name]) for name in _MESSAGES
    }


_CLASSES = _register()
TactileArray = _CLASSES["TactileArray"]
JointArray = _CLASSES["JointArray"]
ArmStateMsg = _CLASSES["ArmState"]
ArmCommandMsg = _CLASSES["ArmCommand"]
OperatorHandMsg = _CLASSES["OperatorHand"]
ActionMsg = _CLASSES["Action"]
StreamStatsMsg = _CLASSES["StreamStats"]
RecorderStatsMsg = _CLASSES["RecorderStats"]
PolicyAttentionMsg = _CLASSES["PolicyAttention"]
RetargetDiagnosticsMsg = _CLASSES["RetargetDiagnostics"]

# Every message type an episode may hold, by protobuf full name (what MCAP stores as the schema name).
MESSAGE_TYPES: dict[str, type] = {
    cls.DESCRIPTOR.full_name: cls
    for cls in (
        *_CLASSES.values(),
        CompressedImage,
        RawImage,
        CameraCalibration,
        FrameTransforms,
        FrameTransform,
    )
}

# Fixed topic -> message type (camera topics are matched by prefix in `message_type_for_topic`).
TOPIC_TYPES: dict[str, type] = {
    TOPIC_TF: FrameTransforms,
    TOPIC_TACTILE: TactileArray,
    TOPIC_HAND_STATE: JointArray,
    TOPIC_HAND_COMMAND: JointArray,
    TOPIC_ARM_STATE: ArmStateMsg,
    TOPIC_ARM_COMMAND: ArmCommandMsg,
    TOPIC_OPERATOR_HAND: OperatorHandMsg,
    TOPIC_ACTION: ActionMsg,
    TOPIC_RECORDER_STATS: RecorderStatsMsg,
    TOPIC_POLICY_ATTENTION: PolicyAttentionMsg,
    TOPIC_RETARGET_DIAGNOSTICS: RetargetDiagnosticsMsg,
}


# Camera topics by their last path part -> the message types allowed there, the first one the default.
_CAMERA_TYPES: dict[str, tuple[type, ...]] = {
    "color": (CompressedImage,),
    "depth": (RawImage, CompressedImage),  # 16UC1, or a 16-bit PNG (v1.1)
    "calibration": (CameraCalibration,),
}


def message_types_for_topic(topic: str) -> tuple[type, ...]:
    """Every message type the contract allows on a topic (the first is the default); KeyError outside the contract."""
    if topic in TOPIC_TYPES:
        return (TOPIC_TYPES[topic],)
    if topic.startswith("/camera/"):
        kind = topic.rsplit("/", 1)[-1]
        if kind in _CAMERA_TYPES:
            return _CAMERA_TYPES[kind]
    raise KeyError(f"topic {topic!r} is not part of the adaptac episode contract v{SCHEMA_VERSION}")


def message_type_for_topic(topic: str) -> type:
    """The default message type of a topic; KeyError for a topic outside the contract."""
    return message_types_for_topic(topic)[0]


def stamp(message, time_ns: int) -> None:
    """Set `message.timestamp` (google.protobuf.Timestamp) from nanoseconds."""
    message.timestamp.seconds, message.timestamp.nanos = divmod(int(time_ns), 1_000_000_000)
