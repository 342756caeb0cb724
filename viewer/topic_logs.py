"""The time-varying topics of an episode, each decoded in bulk and sent as whole columns: the hand (forward
kinematics of every link), the arm, the tactile pads (heatmaps, taxel arrows, net force), the action, the operator's
hand, recorder statistics, policy attention, retarget diagnostics, and the info panel."""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np
import rerun as rr

from adaptac_collect.contract import codec
from adaptac_collect.contract import schema
from retarget.tactile_forces import applied_forces, net_force
from retarget.tactile_layout import (
    NUM_PADS,
    PAD_NAMES,
    TAXEL_COLS,
    TAXEL_ROWS,
    TAXELS_PER_PAD,
    taxel_positions,
)
from viewer import entities as E
from viewer.scene_log import OPERATOR_CLASS_ID, quat_xyzw

if TYPE_CHECKING:
    from viewer.episode_log import EpisodeLogger

NUM_KEYPOINTS = 21
# Image pixel (row R from the top, column C) shows taxel (TAXEL_ROWS - 1 - R) * TAXEL_COLS + C: the tip row on top.
HEATMAP_PIXEL_TAXELS = np.array([(TAXEL_ROWS - 1 - r) * TAXEL_COLS + c for r in range(TAXEL_ROWS)
                                 for c in range(TAXEL_COLS)])


def _ramp_lut(ramp) -> np.ndarray:
    anchors = np.asarray(ramp, dtype=float)
    x = np.linspace(0.0, 1.0, len(anchors))
    grid = np.linspace(0.0, 1.0, 256)
    return np.stack([np.interp(grid, x, anchors[:, c]) for c in range(3)], axis=1).astype(np.uint8)


def _joint_matrix(logger: EpisodeLogger, messages) -> tuple[np.ndarray, list[str]]:
    names = logger.prepared.joint_names or list(messages[0].names)
    if all(list(m.names) == names for m in messages):
        return np.array([m.position for m in messages], dtype=float).reshape(len(messages), len(names)), names
    return np.array([codec.joints_from_message(m, names) for m in messages]), names


def hand_kinematics(logger: EpisodeLogger, data, command: bool):
    """The expensive half of `log_hand` (numpy, safe on a worker thread): -> (times, q, joint names, link poses)."""
    if data is None:
        return None
    ns, messages = data
    q, names = _joint_matrix(logger, messages)
    model = logger.prepared.hand.model
    unknown = [j for j in model.moving_joints if j not in names]
    if unknown and not command:
        logger.notes.append(f"/hand/state lacks joints {unknown} of the hand model: drawn at 0")
    return ns, q, names, model.forward_kinematics(names, q)


def log_hand(logger: EpisodeLogger, data, command: bool, kinematics=None):
    """Link transforms (the animated model or its ghost) and the joint plots; returns (times, link poses).
    `kinematics` is `hand_kinematics(logger, data, command)` when it was computed ahead."""
    kinematics = kinematics if kinematics is not None else hand_kinematics(logger, data, command)
    if kinematics is None:
        return None
    ns, q, names, poses = kinematics
    for link in logger.plan.hand_links:
        path = E.link_entity(link, command)
        if logger.plan.has(path):
            logger.send(path, ns, rr.Transform3D.columns(translation=poses[link][:, :3, 3].astype(np.float32),
                                                       quaternion=quat_xyzw(poses[link])))
    kind = "command" if command else "state"
    column = {n: i for i, n in enumerate(names)}
    for group, joints in logger.plan.joint_groups.items():
        path = E.plot_entity("hand", group, kind)
        if logger.plan.has(path):
            logger.scalars(path, ns, q[:, [column[j] for j in joints]], [f"joint {j} {kind}" for j in joints])
    return ns, poses

# ---- arm ----------------------------------------------------------------------------------------------------
def log_arm(logger: EpisodeLogger, state, command) -> None:
    cfg = logger.config
    if state is not None:
        ns, messages = state
        pose = np.array([m.tcp_pose for m in messages], dtype=float).reshape(len(ns), 7)
        logger.send(E.TCP, ns, rr.Transform3D.columns(translation=pose[:, :3].astype(np.float32),
                                                    quaternion=pose[:, [4, 5, 6, 3]].astype(np.float32)))
        logger.static(E.TCP_TRAJECTORY, rr.LineStrips3D([pose[:, :3]], colors=[cfg.colors.tcp_trajectory],
                                                      radii=cfg.trajectory_radius_m))
        logger.scalars(E.plot_entity("arm", "tcp_position", "state"), ns, pose[:, :3],
                     ["tcp x state", "tcp y state", "tcp z state"])
        wrench = np.array([list(m.external_wrench) or [np.nan] * 6 for m in messages], dtype=float)
        logger.scalars(E.plot_entity("arm", "wrench"), ns, wrench, ["fx", "fy", "fz", "tx", "ty", "tz"])
    if command is not None:
        ns, messages = command
        target = np.array([m.tcp_target for m in messages], dtype=float).reshape(len(ns), 7)
        logger.static(E.TCP_COMMAND_TRAJECTORY, rr.LineStrips3D(
            [target[:, :3]], colors=[cfg.colors.tcp_command_trajectory], radii=cfg.trajectory_radius_m / 2))
        logger.scalars(E.plot_entity("arm", "tcp_position", "command"), ns, target[:, :3],
                     ["tcp x command", "tcp y command", "tcp z command"])

# ---- tactile ------------------------------------------------------------------------------------------------
def _tactile_arrays(logger: EpisodeLogger, messages) -> tuple[np.ndarray, np.ndarray]:
    canonical = list(PAD_NAMES)
    n = len(messages)
    if all(list(m.pad_names) == canonical and len(m.forces) == NUM_PADS * TAXELS_PER_PAD * 3 for m in messages):
        forces = np.array([m.forces for m in messages], dtype=np.float32).reshape(n, NUM_PADS, TAXELS_PER_PAD, 3)
        valid = np.array([list(m.valid) if len(m.valid) == NUM_PADS else [True] * NUM_PADS for m in messages],
                         dtype=bool)
        return forces, valid
    pairs = [codec.tactile_from_message(m) for m in messages]
    return np.stack([p[0] for p in pairs]), np.stack([p[1] for p in pairs])


def log_tactile(logger: EpisodeLogger, data, hand_state) -> None:
    if data is None:
        return
    cfg = logger.config
    ns, messages = data
    forces, valid = _tactile_arrays(logger, messages)
    nan = ~np.isfinite(forces)
    clean = np.where(nan, 0.0, forces)
    clean[~valid] = 0.0
    n = len(ns)
    # heatmaps of the normal force
    lut = _ramp_lut(cfg.colors.heatmap_ramp)
    level = np.clip(clean[..., 2] / cfg.heatmap_full_scale_n, 0.0, 1.0)
    rgb = lut[(level * 255).astype(np.int64)]  # (n, pads, taxels, 3)
    rgb[nan.any(axis=-1)] = cfg.colors.heatmap_nan
    rgb[~valid] = cfg.colors.heatmap_invalid_pad
    for p, pad in enumerate(PAD_NAMES):
        pixels = np.ascontiguousarray(rgb[:, p, HEATMAP_PIXEL_TAXELS]).reshape(n, -1)
        logger.send(E.heatmap_entity(pad), ns, rr.Image.columns(buffer=pixels))
    # per-taxel arrows in each pad frame: the force the object applies, ending at the taxel
    taxels = taxel_positions().astype(np.float32)
    applied = applied_forces(clean)  # (n, pads, taxels, 3) in pad frame
    vectors = applied * cfg.taxel_arrow_m_per_n
    for p, pad in enumerate(PAD_NAMES):
        link = logger.plan.pads.get(pad)
        if link is None:
            continue
        v = vectors[:, p].reshape(-1, 3)
        origins = (taxels[None] - vectors[:, p]).reshape(-1, 3)
        columns = rr.Arrows3D.columns(vectors=v, origins=origins).partition([TAXELS_PER_PAD] * n)
        logger.send(E.pad_entity(link, pad), ns, columns)
    normal = clean[..., 2].sum(axis=2)  # (n, pads)
    logger.scalars(E.plot_entity("tactile", "pad_normal_force"), ns, normal, [f"{pad} normal N" for pad in PAD_NAMES])
    # the net force on the hand, in the hand base frame, at the normal-force-weighted contact centroid
    net = np.full((n, 3), np.nan)
    if hand_state is not None and logger.plan.has(E.NET_FORCE):
        hand_ns, poses = hand_state
        index = np.clip(np.searchsorted(hand_ns, ns, side="right") - 1, 0, len(hand_ns) - 1)
        pad_list = [pad for pad in PAD_NAMES if pad in logger.prepared.hand.pad_mounts]
        pad_index = [PAD_NAMES.index(pad) for pad in pad_list]
        pad_poses = np.stack([poses[logger.prepared.hand.pad_mounts[pad][0]][index]
                              @ logger.prepared.hand.pad_mounts[pad][1] for pad in pad_list], axis=1)  # (n, k, 4, 4)
        R, t = pad_poses[..., :3, :3], pad_poses[..., :3, 3]
        net = net_force(R, clean[:, pad_index])
        taxel_base = R @ taxels.T + t[..., None]  # (n, k, 3, taxels)
        weights = clean[:, pad_index][..., 2]  # (n, k, taxels)
        total = weights.sum(axis=(1, 2))
        weighted = (taxel_base * weights[:, :, None, :]).sum(axis=(1, 3)) / np.maximum(total, 1e-12)[:, None]
        centroid = np.where(total[:, None] > 0, weighted, t.mean(axis=1))
        vec = net * cfg.net_force_arrow_m_per_n
        logger.send(E.NET_FORCE, ns, rr.Arrows3D.columns(vectors=vec.astype(np.float32),
                                                       origins=(centroid - vec).astype(np.float32)))
    else:
        net = applied.sum(axis=(1, 2))  # no hand pose: pad frames differ, so this is only a magnitude proxy
    logger.scalars(E.plot_entity("tactile", "net_force"), ns, np.linalg.norm(net, axis=1)[:, None], ["|net force| N"])

# ---- the rest -----------------------------------------------------------------------------------------------
def log_action(logger: EpisodeLogger, data) -> None:
    if data is None:
        return
    ns, messages = data
    width = max(len(m.values) for m in messages)
    values = np.full((len(ns), width), np.nan)
    for i, m in enumerate(messages):
        values[i, :len(m.values)] = m.values
    if messages[0].layout and messages[0].layout != schema.ACTION_LAYOUT:
        logger.notes.append(f"/action layout {messages[0].layout!r} is not {schema.ACTION_LAYOUT!r}; plotted as if")
    parts = {"tcp_xyz": (0, 3, ["x", "y", "z"]), "tcp_rot6d": (3, 9, [f"r{k}" for k in range(6)]),
             "hand_joints": (9, 25, [f"joint {k}" for k in range(16)])}
    for part, (lo, hi, names) in parts.items():
        block = values[:, lo:hi]
        if block.shape[1] < hi - lo:
            block = np.pad(block, ((0, 0), (0, hi - lo - block.shape[1])), constant_values=np.nan)
        logger.scalars(E.plot_entity("action", part), ns, block, [f"action {n}" for n in names])


def log_operator(logger: EpisodeLogger, data) -> None:
    if data is None:
        return
    ns, messages = data

    def keypoints(field: str, dims: int, path: str, archetype) -> None:
        """One row per message: the 21 keypoints when tracked, an empty batch (nothing drawn) when not."""
        rows = [np.asarray(getattr(m, field), np.float32).reshape(-1, dims) if m.tracked else None
                for m in messages]
        rows = [r if r is not None and len(r) == NUM_KEYPOINTS else None for r in rows]
        kept = [r for r in rows if r is not None]
        positions = np.concatenate(kept) if kept else np.zeros((0, dims), np.float32)
        ids = np.tile(np.arange(NUM_KEYPOINTS), len(kept))
        columns = archetype.columns(positions=positions, keypoint_ids=ids,
                                    class_ids=np.full(len(ids), OPERATOR_CLASS_ID, np.uint16))
        logger.send(path, ns, columns.partition([NUM_KEYPOINTS if r is not None else 0 for r in rows]))

    keypoints("keypoints_3d", 3, E.OPERATOR_SKELETON, rr.Points3D)
    overlay = (E.operator_overlay_entity(logger.plan.operator_camera) if logger.plan.operator_camera
               else E.OPERATOR_IMAGE_KEYPOINTS)
    keypoints("keypoints_2d", 2, overlay, rr.Points2D)
    score = np.array([[m.score, 1.0 if m.tracked else 0.0] for m in messages], dtype=float)
    logger.scalars(E.plot_entity("operator", "score"), ns, score, ["tracker score", "tracked"])


def log_recorder(logger: EpisodeLogger, data) -> None:
    if data is None:
        return
    ns, messages = data
    topics: list[str] = []
    for m in messages:
        for stream in m.streams:
            if stream.topic not in topics:
                topics.append(stream.topic)
    column = {t: i for i, t in enumerate(topics)}
    rate, dropped, depth = (np.full((len(ns), len(topics)), np.nan) for _ in range(3))
    for i, m in enumerate(messages):
        for stream in m.streams:
            j = column[stream.topic]
            rate[i, j] = stream.rate_hz
            dropped[i, j] = stream.dropped + stream.device_dropped
            depth[i, j] = stream.queue_depth
    logger.scalars(E.plot_entity("recorder", "rate_hz"), ns, rate, [f"{t} Hz" for t in topics])
    logger.scalars(E.plot_entity("recorder", "dropped"), ns, dropped, [f"{t} dropped" for t in topics])
    logger.scalars(E.plot_entity("recorder", "queue_depth"), ns, depth, [f"{t} queue" for t in topics])


def log_policy(logger: EpisodeLogger, data) -> None:
    if data is None:
        return
    ns, messages = data
    labels = list(messages[0].labels) or [f"weight {k}" for k in range(len(messages[0].weights))]
    weights = np.full((len(ns), len(labels)), np.nan)
    for i, m in enumerate(messages):
        k = min(len(m.weights), len(labels))
        weights[i, :k] = list(m.weights)[:k]
    logger.scalars(E.plot_entity("policy", "attention"), ns, weights, [f"attention {label}" for label in labels])
    force = np.array([[np.linalg.norm(m.observed_force) if len(m.observed_force) else np.nan,
                       np.linalg.norm(m.predicted_force) if len(m.predicted_force) else np.nan]
                      for m in messages], dtype=float)
    logger.scalars(E.plot_entity("policy", "force"), ns, force, ["|observed force|", "|predicted force|"])


def log_retarget(logger: EpisodeLogger, data) -> None:
    if data is None:
        return
    ns, messages = data
    values = np.array([[m.cost, 1.0 if m.tracking_lost else 0.0] for m in messages], dtype=float)
    logger.scalars(E.plot_entity("retarget", "cost"), ns, values, ["retarget cost", "tracking lost"])


def log_info(logger: EpisodeLogger) -> None:
    episode, info = logger.episode, logger.episode.info
    topics = episode.topics()
    lines = [f"# {episode.path.name}", "",
             (f"- **task** {info.task} — **operator** {info.operator} — **rig** {info.rig} — "
              f"**hand** {info.hand_side}"),
             f"- **duration** {episode.duration_s:.2f} s — **episode id** `{info.episode_id}`",
             f"- **schema** v{info.schema_version}, software {info.software_version}",
             f"- **hand model** {logger.prepared.hand.source}"]
    if episode.trim_s is not None:
        lines.append(f"- **trim** {episode.trim_s[0]} s .. {episode.trim_s[1]} s (curation index)")
    if episode.end_record is None:
        lines.append("- **no clean end record** (a repaired recording?)")
    lines += ["", "| topic | messages | rate Hz |", "|---|---:|---:|"]
    lines += [f"| `{t}` | {i.count} | {i.rate_hz:.1f} |" for t, i in sorted(topics.items())]
    if logger.notes:
        lines += ["", "## Notes", *[f"- {note}" for note in logger.notes]]
    logger.static(E.INFO, rr.TextDocument("\n".join(lines), media_type=rr.MediaType.MARKDOWN))
