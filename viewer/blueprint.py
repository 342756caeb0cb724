"""Our own Rerun layout for an episode: the 3D scene and the camera images on the left; tactile heatmaps, the net
force and tabs of plots (joints, arm, action, tactile, operator, recorder, policy, info) on the right. Views are made
only for entities the episode's plan has."""

from __future__ import annotations

import rerun.blueprint as rrb

from retarget.tactile_layout import FINGERS, PAD_SEGMENTS
from viewer import entities as E
from viewer.config import ViewConfig

SCENE_ROW_SHARES = (3.0, 2.0)
COLUMN_SHARES = (3.0, 2.0)
RIGHT_ROW_SHARES = (1.2, 1.0, 2.2)


def _plots(plan: E.EntityPlan, *parts: str) -> bool:
    prefix = E.plot_entity(*parts)
    return any(path == prefix or path.startswith(prefix + "/") for path in plan.entities)


def build_blueprint(plan: E.EntityPlan, config: ViewConfig = ViewConfig(), eye=None) -> rrb.Blueprint:
    """`eye`: (position, look target) of the 3D view in the base frame, None for Rerun's default framing."""
    eye_controls = None
    if eye is not None:
        eye_controls = rrb.EyeControls3D(position=[float(v) for v in eye[0]], look_target=[float(v) for v in eye[1]],
                                         eye_up=[0.0, 0.0, 1.0])
    scene = rrb.Spatial3DView(origin=E.WORLD, name="scene (robot base frame)", eye_controls=eye_controls)
    images = []
    for camera in plan.cameras:
        operator = plan.is_operator_camera(camera)
        if plan.has(E.color_entity(camera, operator)):
            images.append(rrb.Spatial2DView(origin=E.camera_image_entity(camera, operator),
                                            name=f"{camera} colour" + (" + operator keypoints" if operator else "")))
        if plan.has(E.depth_entity(camera)):
            images.append(rrb.Spatial2DView(origin=E.depth_entity(camera), name=f"{camera} depth"))
    left = [scene]
    if images:
        left.append(rrb.Horizontal(*images))
    left_column = rrb.Vertical(*left, row_shares=list(SCENE_ROW_SHARES[:len(left)]))

    right = []
    if _plots(plan, "tactile"):
        pads = [f"{finger}_{segment}" for segment in PAD_SEGMENTS for finger in FINGERS]  # row per segment
        right.append(rrb.Grid(*[rrb.Spatial2DView(origin=E.heatmap_entity(pad), name=pad) for pad in pads],
                              grid_columns=len(FINGERS), name="tactile heatmaps (tip row on top)"))
        right.append(rrb.TimeSeriesView(origin=E.plot_entity("tactile", "net_force"), name="net force |F| (N)"))
    tabs = []
    if _plots(plan, "hand"):
        tabs.append(rrb.Grid(*[rrb.TimeSeriesView(origin=E.plot_entity("hand", group), name=f"{group} joints")
                               for group in plan.joint_groups], name="hand joints: state vs command"))
    arm = [rrb.TimeSeriesView(origin=E.plot_entity("arm", part), name=title)
           for part, title in (("tcp_position", "TCP position state vs command (m)"), ("wrench", "external wrench"))
           if _plots(plan, "arm", part)]
    if arm:
        tabs.append(rrb.Vertical(*arm, name="arm"))
    action = [rrb.TimeSeriesView(origin=E.plot_entity("action", part), name=f"action {part}")
              for part in ("tcp_xyz", "tcp_rot6d", "hand_joints") if _plots(plan, "action", part)]
    if action:
        tabs.append(rrb.Vertical(*action, name="action"))
    if _plots(plan, "tactile", "pad_normal_force"):
        tabs.append(rrb.TimeSeriesView(origin=E.plot_entity("tactile", "pad_normal_force"),
                                       name="pad normal force (N)"))
    if plan.has(E.OPERATOR_SKELETON):
        operator = [rrb.Spatial3DView(origin=E.OPERATOR_SKELETON, name="operator hand (wrist frame)")]
        if plan.has(E.OPERATOR_IMAGE_KEYPOINTS):
            operator.append(rrb.Spatial2DView(origin=E.OPERATOR_IMAGE_KEYPOINTS, name="operator keypoints (px)"))
        operator.append(rrb.TimeSeriesView(origin=E.plot_entity("operator"), name="tracking"))
        tabs.append(rrb.Vertical(*operator, name="operator"))
    if _plots(plan, "recorder"):
        tabs.append(rrb.Vertical(*[rrb.TimeSeriesView(origin=E.plot_entity("recorder", part), name=title)
                                   for part, title in (("rate_hz", "stream rates (Hz)"), ("dropped", "drops"),
                                                       ("queue_depth", "queue depth"))], name="recorder"))
    if _plots(plan, "policy"):
        tabs.append(rrb.Vertical(rrb.TimeSeriesView(origin=E.plot_entity("policy", "attention"),
                                                    name="attention (visual vs tactile)"),
                                 rrb.TimeSeriesView(origin=E.plot_entity("policy", "force"), name="force"),
                                 name="policy"))
    if _plots(plan, "retarget"):
        tabs.append(rrb.TimeSeriesView(origin=E.plot_entity("retarget"), name="retarget"))
    tabs.append(rrb.TextDocumentView(origin=E.INFO, name="episode"))
    right.append(rrb.Tabs(*tabs))
    right_column = rrb.Vertical(*right, row_shares=list(RIGHT_ROW_SHARES[-len(right):]))
    return rrb.Blueprint(
        rrb.Horizontal(left_column, right_column, column_shares=list(COLUMN_SHARES)),
        rrb.TimePanel(timeline=config.episode_timeline, state="collapsed"),
        rrb.SelectionPanel(state="collapsed"),
        rrb.BlueprintPanel(state="collapsed"),
        collapse_panels=False,
    )
