"""The static part of an episode's recording: world axes, camera frusta, the hand's link geometry (solid for the
state, a wireframe ghost for the command), the tactile pads, the heatmap formats and the operator skeleton."""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np
import rerun as rr

from adaptac_collect.contract import schema
from retarget.rotations import matrix_to_quat_xyzw
from retarget.tactile_layout import PAD_NAMES, TAXEL_COLS, TAXEL_ROWS
from viewer import entities as E
from viewer.hand import HandView

if TYPE_CHECKING:
    from viewer.episode_log import EpisodeLogger

# MediaPipe's 21-landmark hand topology (wrist 0; thumb 1-4, index 5-8, middle 9-12, ring 13-16, little 17-20).
HAND_SKELETON = ((0, 1), (1, 2), (2, 3), (3, 4), (0, 5), (5, 6), (6, 7), (7, 8), (5, 9), (9, 10), (10, 11), (11, 12),
                 (9, 13), (13, 14), (14, 15), (15, 16), (13, 17), (0, 17), (17, 18), (18, 19), (19, 20))
OPERATOR_CLASS_ID = 0


def quat_xyzw(matrices: np.ndarray) -> np.ndarray:
    """(..., 3+, 3+) rotation matrices -> (..., 4) unit quaternions (x, y, z, w), float32, Rerun's layout."""
    return matrix_to_quat_xyzw(matrices).astype(np.float32)


def log_static(logger: EpisodeLogger) -> None:
    cfg = logger.config
    logger.static(E.WORLD, rr.ViewCoordinates.RIGHT_HAND_Z_UP, rr.TransformAxes3D(cfg.base_axes_length_m))
    for name, model in logger.prepared.cameras.items():
        operator = logger.plan.is_operator_camera(name)
        # the operator's camera is drawn in its own space: its pose is not in the robot base frame
        pose = model.base_from_camera if model.base_from_camera is not None and not operator else np.eye(4)
        logger.static(E.camera_entity(name, operator), rr.Transform3D(translation=pose[:3, 3],
                                                                    quaternion=quat_xyzw(pose[None])[0]))
        k = np.array([[model.fx, 0.0, model.cx], [0.0, model.fy, model.cy], [0.0, 0.0, 1.0]])
        logger.static(E.camera_image_entity(name, operator), rr.Pinhole(
            image_from_camera=k, resolution=[model.width, model.height], camera_xyz=rr.ViewCoordinates.RDF,
            image_plane_distance=cfg.frustum_image_plane_m, color=cfg.colors.frustum))
        if logger.plan.has(E.pointcloud_entity(name)):
            logger.static(E.pointcloud_entity(name), rr.Points3D.from_fields(radii=cfg.pointcloud_radius_m))
    if logger.plan.has(E.TCP):
        logger.static(E.TCP, rr.TransformAxes3D(cfg.tcp_axes_length_m))
    hand = logger.prepared.hand
    for link in logger.plan.hand_links:
        for command in (False, True):
            path = E.link_entity(link, command)
            if logger.plan.has(path):
                for archetype in _link_geometry(logger, hand, link, ghost=command):
                    logger.static(path, archetype)
    for pad, (link, mount) in hand.pad_mounts.items():
        path = E.pad_entity(link, pad)
        if logger.plan.has(path):
            logger.static(path, rr.Transform3D(translation=mount[:3, 3], quaternion=quat_xyzw(mount[None])[0]),
                        rr.Arrows3D.from_fields(colors=[cfg.colors.taxel_force], radii=cfg.taxel_arrow_radius_m))
    if logger.plan.has(E.NET_FORCE):
        logger.static(E.NET_FORCE, rr.Arrows3D.from_fields(colors=[cfg.colors.net_force],
                                                         radii=cfg.net_force_arrow_radius_m))
    if any(e.topic == schema.TOPIC_TACTILE for e in logger.plan.temporal()):
        fmt = rr.components.ImageFormat(width=TAXEL_COLS, height=TAXEL_ROWS, color_model="RGB",
                                        channel_datatype="U8")
        for pad in PAD_NAMES:
            logger.static(E.heatmap_entity(pad), rr.Image.from_fields(format=fmt, magnification_filter="Nearest"))
    if logger.plan.has(E.OPERATOR_SKELETON):
        context = rr.AnnotationContext([rr.ClassDescription(
            info=rr.AnnotationInfo(id=OPERATOR_CLASS_ID, label="operator hand",
                                   color=cfg.colors.operator_skeleton),
            keypoint_connections=HAND_SKELETON)])
        logger.static(E.OPERATOR, context)
        overlay = (E.operator_overlay_entity(logger.plan.operator_camera) if logger.plan.operator_camera
                   else E.OPERATOR_IMAGE_KEYPOINTS)
        logger.static(overlay, context, rr.Points2D.from_fields(radii=cfg.keypoint_radius_px, show_labels=False))
        logger.static(E.OPERATOR_SKELETON, rr.Points3D.from_fields(radii=cfg.keypoint_radius_m, show_labels=False))


def _link_geometry(logger: EpisodeLogger, hand: HandView, link: str, ghost: bool) -> list:
    boxes, cylinders, spheres, meshes = [], [], [], 0
    for visual in hand.model.visuals.get(link, []):
        if visual.kind == "box":
            boxes.append(visual)
        elif visual.kind == "cylinder":
            cylinders.append(visual)
        elif visual.kind == "sphere":
            spheres.append(visual)
        else:
            meshes += 1
    if meshes and not ghost:
        logger.notes.append(f"link {link}: {meshes} mesh visual(s) not drawn (the episode carries no mesh files)")
    ghost_color = logger.config.colors.hand_command_ghost
    fill = "MajorWireframe" if ghost else "Solid"

    def colors(visuals):
        if ghost:
            return [ghost_color] * len(visuals)
        return [tuple(round(255 * c) for c in v.rgba) for v in visuals]

    def placement(visuals):
        origins = np.stack([v.origin for v in visuals])
        return origins[:, :3, 3], quat_xyzw(origins)

    out = []
    if boxes:
        centers, quats = placement(boxes)
        out.append(rr.Boxes3D(half_sizes=[np.asarray(v.size) / 2 for v in boxes], centers=centers,
                              quaternions=quats, colors=colors(boxes), fill_mode=fill))
    if cylinders:
        centers, quats = placement(cylinders)
        out.append(rr.Cylinders3D(lengths=[v.size[1] for v in cylinders], radii=[v.size[0] for v in cylinders],
                                  centers=centers, quaternions=quats, colors=colors(cylinders), fill_mode=fill))
    if spheres:
        centers, quats = placement(spheres)
        out.append(rr.Ellipsoids3D(half_sizes=[[v.size[0]] * 3 for v in spheres], centers=centers,
                                   quaternions=quats, colors=colors(spheres), fill_mode=fill))
    return out
