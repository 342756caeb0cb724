"""Conversions between device samples (numpy) and episode messages (protobuf), both ways.

Writers and readers go through these functions only, so the byte layout of every topic is defined once.
"""

from __future__ import annotations

import cv2
import numpy as np

from adaptac_collect.contract import schema, wire
from adaptac_collect.contract.samples import ArmState, HandState, TactileFrame
from retarget.camera import CameraIntrinsics
from retarget.trackers.types import OperatorHandFrame
from retarget import rotations
from retarget.tactile_layout import FORCE_AXES, NUM_PADS, PAD_NAMES, TAXELS_PER_PAD

DEFAULT_JPEG_QUALITY = 90


class DecodeError(ValueError):
    """A message does not decode to what its topic promises."""


# ---- images -------------------------------------------------------------------------------------------------------
def encode_color(rgb: np.ndarray, time_ns: int, frame_id: str, jpeg_quality: int = DEFAULT_JPEG_QUALITY):
    ok, buffer = cv2.imencode(".jpg", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, jpeg_quality])
    if not ok:
        raise ValueError(f"JPEG encoding failed for an image of shape {rgb.shape}")
    message = schema.CompressedImage(frame_id=frame_id, data=buffer.tobytes(), format=schema.COLOR_FORMAT)
    schema.stamp(message, time_ns)
    return message


def decode_color(message) -> np.ndarray:
    image = cv2.imdecode(np.frombuffer(message.data, np.uint8), cv2.IMREAD_COLOR)
    if image is None:
        raise DecodeError(f"colour image ({message.format}, {len(message.data)} bytes) does not decode")
    return cv2.cvtColor(image, cv2.COLOR_BGR2RGB)


# Depth encodings a recorder can write (RecorderConfig.depth_encoding). Both are lossless and open unchanged in
# Foxglove and in Rerun: "raw" is foxglove.RawImage 16UC1 (the MCAP chunk's zstd is its only compression), "png" a
# 16-bit greyscale PNG in foxglove.CompressedImage (format "png").
DEPTH_RAW = "raw"
DEPTH_PNG = "png"
DEPTH_ENCODINGS = (DEPTH_RAW, DEPTH_PNG)
DEFAULT_DEPTH_ENCODING = DEPTH_RAW
# Fast PNG settings, chosen by measurement on sim and synthetic depth (BENCHMARKS.md, "Depth encoding"): the Sub
# filter predicts each pixel from its left neighbour, Huffman-only deflate codes the residuals without the LZ77 search
# that makes PNG's default settings ~40 ms per 720p frame.
PNG_DEPTH_PARAMS = (cv2.IMWRITE_PNG_COMPRESSION, 1, cv2.IMWRITE_PNG_STRATEGY, cv2.IMWRITE_PNG_STRATEGY_HUFFMAN_ONLY,
                    cv2.IMWRITE_PNG_FILTER, cv2.IMWRITE_PNG_FILTER_SUB)


def check_depth_encoding(encoding: str) -> str:
    if encoding not in DEPTH_ENCODINGS:
        raise ValueError(f"unknown depth encoding {encoding!r}: use one of {', '.join(DEPTH_ENCODINGS)}")
    return encoding


def encode_depth(depth: np.ndarray, time_ns: int, frame_id: str, encoding: str = DEPTH_RAW):
    """16-bit depth (native units, the calibration's depth scale) -> a RawImage 16UC1 or a PNG CompressedImage."""
    depth = np.ascontiguousarray(depth, dtype=np.uint16)
    if depth.ndim != 2:
        raise ValueError(f"a depth image is (height, width), got shape {depth.shape}")
    height, width = depth.shape
    if encoding == DEPTH_PNG:
        ok, buffer = cv2.imencode(".png", depth, list(PNG_DEPTH_PARAMS))
        if not ok:
            raise ValueError(f"PNG encoding failed for a depth image of shape {depth.shape}")
        message = schema.CompressedImage(frame_id=frame_id, data=buffer.tobytes(), format=schema.DEPTH_PNG_FORMAT)
    else:
        check_depth_encoding(encoding)
        message = schema.RawImage(
            frame_id=frame_id,
            width=width,
            height=height,
            encoding=schema.DEPTH_ENCODING,
            step=width * 2,
            data=depth.tobytes(),
        )
    schema.stamp(message, time_ns)
    return message


def encode_depth_for_writing(depth: np.ndarray, time_ns: int, frame_id: str, encoding: str = DEPTH_RAW):
    """`encode_depth` for a writer that only serializes: raw depth comes in wire form (`wire.raw_depth_message`: one
    copy, GIL released, nothing left to serialize), PNG as the message (its encoding already ran without the GIL)."""
    if encoding == DEPTH_RAW:
        return wire.raw_depth_message(np.ascontiguousarray(depth, dtype=np.uint16), time_ns, frame_id)
    return encode_depth(depth, time_ns, frame_id, encoding)


def is_encoded_depth(message) -> bool:
    """Whether a depth message is a compressed image (PNG) rather than a RawImage."""
    return message.DESCRIPTOR.full_name == schema.CompressedImage.DESCRIPTOR.full_name


def decode_depth_png(data: bytes) -> np.ndarray:
    """16-bit greyscale PNG bytes -> (height, width) uint16."""
    image = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
    if image is None:
        raise DecodeError(f"depth PNG ({len(data)} bytes) does not decode")
    if image.dtype != np.uint16 or image.ndim != 2:
        raise DecodeError(f"depth PNG holds {image.dtype} {'x'.join(map(str, image.shape))}, expected 16-bit "
                          f"single-channel")
    return image


def decode_depth(message) -> np.ndarray:
    """A depth message of either encoding -> (height, width) uint16 (read-only for RawImage: a view of its bytes)."""
    if is_encoded_depth(message):
        if message.format.lower() != schema.DEPTH_PNG_FORMAT:
            raise DecodeError(f"depth image format {message.format!r}, expected {schema.DEPTH_PNG_FORMAT}")
        return decode_depth_png(message.data)
    if message.encoding != schema.DEPTH_ENCODING:
        raise DecodeError(f"depth encoding {message.encoding!r}, expected {schema.DEPTH_ENCODING}")
    expected = message.height * message.step
    data = message.data  # protobuf copies a bytes field on every access: take it once
    if len(data) != expected:
        raise DecodeError(f"depth image holds {len(data)} bytes, expected {expected}")
    return np.frombuffer(data, np.uint16).reshape(message.height, message.step // 2)[:, : message.width]


def calibration_message(intrinsics: CameraIntrinsics, time_ns: int, frame_id: str):
    k = intrinsics.matrix()
    p = np.hstack([k, np.zeros((3, 1))])
    message = schema.CameraCalibration(
        frame_id=frame_id,
        width=intrinsics.width,
        height=intrinsics.height,
        distortion_model=intrinsics.distortion_model,
        D=list(intrinsics.distortion),
        K=k.ravel().tolist(),
        R=np.eye(3).ravel().tolist(),
        P=p.ravel().tolist(),
    )
    schema.stamp(message, time_ns)
    return message


def intrinsics_from_calibration(message, depth_scale_m: float) -> CameraIntrinsics:
    k = np.asarray(message.K).reshape(3, 3)
    return CameraIntrinsics(
        width=message.width,
        height=message.height,
        fx=float(k[0, 0]),
        fy=float(k[1, 1]),
        cx=float(k[0, 2]),
        cy=float(k[1, 2]),
        distortion_model=message.distortion_model,
        distortion=tuple(message.D),
        depth_scale_m=depth_scale_m,
    )


# ---- transforms ---------------------------------------------------------------------------------------------------
def matrix_to_pose7(matrix: np.ndarray) -> np.ndarray:
    """4x4 -> (x, y, z, qw, qx, qy, qz)."""
    return rotations.matrix_to_pose7(matrix)


def pose7_to_matrix(pose: np.ndarray) -> np.ndarray:
    """(x, y, z, qw, qx, qy, qz) -> 4x4."""
    return rotations.pose7_to_matrix(pose)


def transforms_message(transforms: list[tuple[str, str, np.ndarray]], time_ns: int):
    """[(parent, child, 4x4 child-in-parent)] -> foxglove.FrameTransforms."""
    message = schema.FrameTransforms()
    for parent, child, matrix in transforms:
        pose = matrix_to_pose7(matrix)
        transform = message.transforms.add(parent_frame_id=parent, child_frame_id=child)
        schema.stamp(transform, time_ns)
        transform.translation.x, transform.translation.y, transform.translation.z = pose[:3]
        transform.rotation.w, transform.rotation.x, transform.rotation.y, transform.rotation.z = pose[3:]
    return message


def transforms_from_message(message) -> dict[tuple[str, str], np.ndarray]:
    out = {}
    for t in message.transforms:
        pose = [t.translation.x, t.translation.y, t.translation.z, t.rotation.w, t.rotation.x, t.rotation.y,
                t.rotation.z]
        out[(t.parent_frame_id, t.child_frame_id)] = pose7_to_matrix(np.array(pose))
    return out


# ---- tactile ------------------------------------------------------------------------------------------------------
def tactile_message(frame: TactileFrame, frame_id: str = "pads"):
    forces = np.asarray(frame.forces, dtype=np.float32)
    message = schema.TactileArray(
        frame_id=frame_id,
        pad_names=list(PAD_NAMES),
        taxels_per_pad=TAXELS_PER_PAD,
        forces=forces.ravel().tolist(),
        valid=[bool(v) for v in frame.valid],
    )
    schema.stamp(message, frame.host_time_ns)
    return message


def tactile_from_message(message) -> tuple[np.ndarray, np.ndarray]:
    """-> forces (8, 15, 3) float32 in the canonical pad order, valid (8,) bool."""
    names = list(message.pad_names)
    if sorted(names) != sorted(PAD_NAMES) or message.taxels_per_pad != TAXELS_PER_PAD:
        raise DecodeError(f"tactile message has pads {names} x {message.taxels_per_pad} taxels; expected "
                          f"{list(PAD_NAMES)} x {TAXELS_PER_PAD}")
    forces = np.asarray(message.forces, dtype=np.float32)
    if forces.size != NUM_PADS * TAXELS_PER_PAD * FORCE_AXES:
        raise DecodeError(f"tactile message holds {forces.size} force values, expected {NUM_PADS * TAXELS_PER_PAD * 3}")
    forces = forces.reshape(NUM_PADS, TAXELS_PER_PAD, FORCE_AXES)
    order = [names.index(name) for name in PAD_NAMES]
    valid = np.asarray(message.valid, dtype=bool) if len(message.valid) == NUM_PADS else np.ones(NUM_PADS, bool)
    return forces[order], valid[order]


# ---- hand and arm -------------------------------------------------------------------------------------------------
def joint_message(names, time_ns: int, position, velocity=(), effort=()):
    message = schema.JointArray(
        names=list(names),
        position=np.asarray(position, float).tolist(),
        velocity=np.asarray(velocity, float).tolist(),
        effort=np.asarray(effort, float).tolist(),
    )
    schema.stamp(message, time_ns)
    return message


def hand_state_message(state: HandState, names):
    return joint_message(names, state.host_time_ns, state.position, state.velocity, state.effort)


def joints_from_message(message, names) -> np.ndarray:
    """Positions reordered into `names` order (map by name: joint order differs across tools)."""
    index = {name: i for i, name in enumerate(message.names)}
    missing = [n for n in names if n not in index]
    if missing:
        raise DecodeError(f"joint message lacks joints {missing}")
    position = np.asarray(message.position)
    return position[[index[n] for n in names]]


def arm_state_message(state: ArmState, frame_id: str = schema.FRAME_BASE):
    message = schema.ArmStateMsg(
        frame_id=frame_id,
        tcp_pose=np.asarray(state.tcp_pose, float).tolist(),
        joint_positions=np.asarray(state.joint_positions, float).tolist(),
        external_wrench=np.asarray(state.external_wrench, float).tolist(),
    )
    schema.stamp(message, state.host_time_ns)
    return message


def arm_command_message(tcp_target: np.ndarray, time_ns: int, frame_id: str = schema.FRAME_BASE):
    message = schema.ArmCommandMsg(frame_id=frame_id, tcp_target=np.asarray(tcp_target, float).tolist())
    schema.stamp(message, time_ns)
    return message


def operator_hand_message(frame: OperatorHandFrame, camera: str = ""):
    message = schema.OperatorHandMsg(
        frame_id=schema.FRAME_OPERATOR_WRIST,
        keypoints_3d=np.asarray(frame.keypoints_3d, np.float32).ravel().tolist(),
        keypoints_2d=np.asarray(frame.keypoints_2d, np.float32).ravel().tolist(),
        handedness=frame.handedness,
        score=float(frame.score),
        tracked=bool(frame.tracked),
        wrist_pose_camera=np.asarray(frame.wrist_pose_camera, float).ravel().tolist(),
        camera=camera,
    )
    schema.stamp(message, frame.host_time_ns)
    return message


def action_message(values: np.ndarray, time_ns: int, source: str):
    values = np.asarray(values, float)
    if values.shape != (schema.ACTION_DIM,):
        raise ValueError(f"an action has {schema.ACTION_DIM} values ({schema.ACTION_LAYOUT}), got {values.shape}")
    message = schema.ActionMsg(layout=schema.ACTION_LAYOUT, values=values.tolist(), source=source)
    schema.stamp(message, time_ns)
    return message


def rotation_6d(matrix3: np.ndarray) -> np.ndarray:
    """First two columns of a rotation matrix, column-major (x-axis then y-axis): the 6-D rotation of the action."""
    return rotations.rotation_to_6d(matrix3)


def action_vector(tcp_pose7: np.ndarray, hand_q: np.ndarray) -> np.ndarray:
    """(25,) action from a TCP pose (base frame) and 16 joint targets."""
    matrix = pose7_to_matrix(tcp_pose7)
    return np.concatenate([matrix[:3, 3], rotation_6d(matrix[:3, :3]), np.asarray(hand_q, float)])
