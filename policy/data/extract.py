"""One episode -> the per-frame arrays of the dataset cache (the expensive part: depth to voxels, FK, forces).

Frames are the episode's 5 Hz grid (``Episode.aligned(rate, mode="previous")``: at each sample time, the newest
message of every topic at or before it, i.e. what a controller running then would have had). The whole episode is
extracted regardless of curation trims; trims select frames at load time, so editing a trim never rebuilds a cache.

Arrays (T = grid frames, M = voxels of all frames):

================ ================ ==============================================================================
name             shape, dtype     content
================ ================ ==============================================================================
time_ns          (T,) int64       sample time on the episode clock
obs_valid        (T,) bool        depth, tactile, hand and arm state present, finite and fresh: usable observation
force_valid      (T,) bool        tactile + hand + arm state present and finite: net force defined
action_valid     (T,) bool        an action (or arm + hand command) exists at this time
cloud_offsets    (T+1,) int64     frame t's voxels are rows cloud_offsets[t]:cloud_offsets[t+1]
cloud_coords     (M, 3) int16     voxel indices floor(p / voxel_size), camera frame, sorted (int32 if too far)
cloud_subvoxel   (M, 3) uint8     mean point per voxel within its voxel, in 1/256 voxel (``decode_cloud_xyz``)
cloud_rgb        (M, 3) uint8     mean colour per voxel
pad_poses        (T, 8, 4, 4) f32 pad frames in the camera frame
taxel_forces     (T, 8, 15, 3) f32 readings, invalid pads zeroed
pad_valid        (T, 8) bool      pad reported valid and finite
tactile          (T, 120, 12) f32 canonical features (``tactile_features``)
net_force        (T, 3) float32   net force on the hand, camera frame, newtons
action           (T, 25) float32  commanded TCP (camera frame) + 16 joint targets, not normalised
state            (T, 25) float32  measured TCP (camera frame) + 16 joint positions
skew_ms          (T, S) float32   sample time - message time per topic of ``meta["skew_topics"]`` (NaN: none)
classifier_image (T, 3, S, S) u8  only with ``DataConfig.classifier_image_size`` = S (FoAR): the colour frame
                                  resized to S x S (``classifier_image``); zeros where obs_valid is False
================ ================ ==============================================================================
"""

from __future__ import annotations

import time
import warnings
from pathlib import Path

import numpy as np

from adaptac_collect.contract import codec
from adaptac_collect.contract import schema
from adaptac_collect.contract.reader import Episode, EpisodeError
from retarget.tactile_layout import NUM_PADS, TAXELS_PER_PAD
from policy.data import forces as force_ops
from policy.data.cloud import PinholeCamera, cloud_from_rgbd
from policy.data.poses import actions_to_camera, rotation_to_6d
from policy.data.tactile_features import pad_poses_in_camera, tactile_features
from policy.data_config import DataConfig
from retarget.hand_model import JOINT_NAMES, LeapHandModel

# Every array a cache file must hold (a file missing one predates a format change and is rebuilt).
CACHE_ARRAYS = ("time_ns", "obs_valid", "force_valid", "action_valid", "cloud_offsets", "cloud_coords",
                "cloud_subvoxel", "cloud_rgb", "pad_poses", "taxel_forces", "pad_valid", "tactile", "net_force",
                "action", "state", "skew_ms")

CLASSIFIER_IMAGE_ARRAY = "classifier_image"


def required_arrays(config: DataConfig) -> tuple[str, ...]:
    """The arrays a current cache file of ``config`` holds."""
    return CACHE_ARRAYS + ((CLASSIFIER_IMAGE_ARRAY,) if config.classifier_image_size is not None else ())


def classifier_image(color: np.ndarray, size: int) -> np.ndarray:
    """(H, W, 3) uint8 RGB frame -> (3, size, size) uint8: the image FoAR's ResNet18 sees, before normalisation.

    FoAR (dataset/realworld.py and eval.py ``img_process``): ``T.ToTensor()`` (uint8 HWC -> float CHW in [0, 1]),
    ``T.Resize((224, 224), antialias=True)`` (the whole frame squashed to a square: no crop, aspect ratio not kept;
    bilinear with antialiasing, which for tensors is ``F.interpolate(..., "bilinear", antialias=True)``), then
    ``T.Normalize(IMG_MEAN, IMG_STD)``. The same resize here, rounded back to uint8 (at most half a grey level from
    FoAR's float image) so the cache and the wire stay 4x smaller; the model normalises. Training (the cache) and
    inference (``policy.inference.ObservationBuilder``) both call this function."""
    import torch
    import torch.nn.functional as F

    color = np.asarray(color)
    if color.ndim != 3 or color.shape[2] != 3 or color.dtype != np.uint8:
        raise ValueError(f"the colour frame must be (H, W, 3) uint8 RGB; got {color.shape} {color.dtype}")
    pixels = torch.from_numpy(np.ascontiguousarray(color)).permute(2, 0, 1)[None].to(torch.float32) / 255.0
    resized = F.interpolate(pixels, size=(size, size), mode="bilinear", align_corners=False, antialias=True)
    return (resized[0] * 255.0).round_().clamp_(0, 255).to(torch.uint8).numpy()


# A voxel's mean point is stored as its offset inside the voxel in 1/256 steps (0.02 mm at 5 mm voxels) and
# decoded at the step's centre, so it always floors back to its voxel: 12 bytes a voxel instead of 27.
OFFSET_STEPS = 256


def compact_coords(coords: np.ndarray) -> np.ndarray:
    if len(coords) == 0 or np.abs(coords).max() < np.iinfo(np.int16).max:
        return coords.astype(np.int16)
    return coords.astype(np.int32)


def encode_cloud_offset(xyz: np.ndarray, coords: np.ndarray, voxel_size: float) -> np.ndarray:
    fraction = xyz.astype(np.float64) / voxel_size - coords
    return np.clip(np.floor(fraction * OFFSET_STEPS), 0, OFFSET_STEPS - 1).astype(np.uint8)


def decode_cloud_xyz(coords: np.ndarray, offset: np.ndarray, voxel_size: float) -> np.ndarray:
    """(M, 3) float32 mean points from the cached coords + in-voxel offsets."""
    scale = np.float32(voxel_size)
    step = np.float32(1.0 / OFFSET_STEPS)
    return (coords.astype(np.float32) + (offset.astype(np.float32) + np.float32(0.5)) * step) * scale


# Depth frames decoded by this process (tests and benchmarks read it to prove a cache hit does no depth work).
DEPTH_FRAMES_DECODED = 0


class EpisodeDataError(ValueError):
    """An episode cannot become training samples. The message names the file, the problem and the fix."""

    def __init__(self, path, problem: str, fix: str = ""):
        self.path = Path(path)
        self.problem = problem
        self.fix = fix
        super().__init__(f"{self.path}: {problem}" + (f" — {fix}" if fix else ""))

    def __reduce__(self):  # rebuild from the parts, so the error survives a process-pool boundary
        return (self.__class__, (self.path, self.problem, self.fix))


_MODEL_CACHE: dict = {}


def hand_model(side: str):
    if side not in _MODEL_CACHE:
        _MODEL_CACHE[side] = LeapHandModel(side)
    return _MODEL_CACHE[side]


def select_camera(episode: Episode, requested: str | None) -> tuple[str, dict]:
    cameras = {k.split("/", 1)[1]: v for k, v in episode.calibration.items() if k.startswith("camera/")}
    if not cameras:
        raise EpisodeDataError(
            episode.path,
            "the episode has no camera calibration record",
            "record with a calibrated RGB-D camera (the calibration metadata holds intrinsics and base_from_camera)",
        )
    if requested is None:
        if len(cameras) > 1:
            raise EpisodeDataError(
                episode.path,
                f"the episode has cameras {sorted(cameras)}",
                "set DataConfig.camera to the one the policy sees",
            )
        requested = next(iter(cameras))
    if requested not in cameras:
        raise EpisodeDataError(
            episode.path,
            f"no calibration for camera {requested!r} (has {sorted(cameras)})",
            "set DataConfig.camera to one of those",
        )
    return requested, cameras[requested]


def _base_from_camera(path, record) -> np.ndarray:
    matrix = np.asarray(record.get("base_from_camera", []), dtype=np.float64)
    if matrix.shape != (4, 4):
        raise EpisodeDataError(
            path,
            "the camera calibration has no 4x4 base_from_camera extrinsics",
            "calibrate the camera in the robot base (hand-eye) and record again",
        )
    r = matrix[:3, :3]
    if not np.allclose(r @ r.T, np.eye(3), atol=1e-4) or not np.isclose(np.linalg.det(r), 1.0, atol=1e-4):
        raise EpisodeDataError(
            path,
            "base_from_camera's rotation is not a rotation matrix",
            "fix the calibration (it must be a rigid transform)",
        )
    return matrix


def _action_topics(path, counts: dict[str, int], source: str) -> list[str]:
    has_action = counts.get(schema.TOPIC_ACTION, 0) > 0
    has_commands = counts.get(schema.TOPIC_ARM_COMMAND, 0) > 0 and counts.get(schema.TOPIC_HAND_COMMAND, 0) > 0
    if source in ("auto", "action") and has_action:
        return [schema.TOPIC_ACTION]
    if source in ("auto", "commands") and has_commands:
        return [schema.TOPIC_ARM_COMMAND, schema.TOPIC_HAND_COMMAND]
    wanted = {
        "auto": f"{schema.TOPIC_ACTION} or {schema.TOPIC_ARM_COMMAND} + {schema.TOPIC_HAND_COMMAND}",
        "action": schema.TOPIC_ACTION,
        "commands": f"{schema.TOPIC_ARM_COMMAND} + {schema.TOPIC_HAND_COMMAND}",
    }[source]
    raise EpisodeDataError(
        path,
        f"the episode has no action messages ({wanted})",
        "train only on teleoperated or scripted episodes, which record the commands sent",
    )


def _action_base(messages, topics, joint_names) -> np.ndarray | None:
    """Base-frame 25-D action at one sample, or None when no command exists yet."""
    if topics == [schema.TOPIC_ACTION]:
        sample = messages.get(schema.TOPIC_ACTION)
        if sample is None:
            return None
        values = np.asarray(sample.message.values, dtype=np.float64)
        if values.shape != (schema.ACTION_DIM,):
            raise codec.DecodeError(
                f"/action holds {values.size} values, expected {schema.ACTION_DIM} ({schema.ACTION_LAYOUT})"
            )
        return values
    arm, hand = messages.get(schema.TOPIC_ARM_COMMAND), messages.get(schema.TOPIC_HAND_COMMAND)
    if arm is None or hand is None:
        return None
    return codec.action_vector(
        np.asarray(arm.message.tcp_target, dtype=np.float64), codec.joints_from_message(hand.message, joint_names)
    )


def extract_episode(path, config: DataConfig) -> tuple[dict[str, np.ndarray], dict]:
    """Decode one episode into the cache arrays (module docstring) and metadata. Raises EpisodeDataError."""
    global DEPTH_FRAMES_DECODED
    path = Path(path)
    started = time.monotonic()
    try:
        episode = Episode(path)
    except EpisodeError as exc:
        raise EpisodeDataError(path, exc.problem, exc.fix) from exc
    with episode:
        camera_name, record = select_camera(episode, config.camera)
        try:
            camera = PinholeCamera.from_calibration(record)
        except ValueError as exc:
            raise EpisodeDataError(path, str(exc), "record with a calibrated camera") from exc
        base_from_camera = _base_from_camera(path, record)
        camera_from_base = np.linalg.inv(base_from_camera)
        counts = {t: info.count for t, info in episode.topics().items()}
        depth_topic = schema.camera_depth_topic(camera_name)
        color_topic = schema.camera_color_topic(camera_name)
        for topic, what in (
            (depth_topic, "depth images"),
            (schema.TOPIC_TACTILE, "tactile frames"),
            (schema.TOPIC_HAND_STATE, "hand joint states"),
            (schema.TOPIC_ARM_STATE, "arm states"),
        ):
            if counts.get(topic, 0) == 0:
                raise EpisodeDataError(
                    path,
                    f"the episode has no {what} ({topic})",
                    "the policy needs depth, tactile, hand and arm state; record with all devices",
                )
        action_topics = _action_topics(path, counts, config.action_source)
        has_color = counts.get(color_topic, 0) > 0
        image_size = config.classifier_image_size
        if image_size is not None and not has_color:
            raise EpisodeDataError(
                path,
                f"FoAR's classifier needs the camera's colour images ({color_topic}) and the episode has none",
                "record with the RGB stream on, or train FoAR without its RGB branch (contact_gating.image_size: null)",
            )
        side = episode.info.hand_side
        try:
            model = hand_model(side)
        except ValueError as exc:
            raise EpisodeDataError(path, f"unknown hand side {side!r} in the episode metadata") from exc
        recorded_hash = episode.metadata.get(schema.METADATA_ROBOT, {}).get("hand_model_sha256")
        if recorded_hash and recorded_hash != model.model_hash():
            warnings.warn(
                f"{path}: recorded with a different LEAP hand model (sha256 {recorded_hash[:12]}) than this "
                f"adaptac's ({model.model_hash()[:12]}); pad poses use the current model",
                stacklevel=2,
            )

        obs_topics = [depth_topic, schema.TOPIC_TACTILE, schema.TOPIC_HAND_STATE, schema.TOPIC_ARM_STATE]
        topics = obs_topics + ([color_topic] if has_color else []) + action_topics
        # The classifier reads the colour frame itself: it must be as fresh as the depth it is paired with.
        fresh_topics = obs_topics + ([color_topic] if image_size is not None else [])
        try:
            samples = episode.aligned(config.rate_hz, topics, mode="previous")
        except EpisodeError as exc:
            raise EpisodeDataError(path, exc.problem, exc.fix) from exc

        n = len(samples)
        time_ns = np.array([s.time_ns for s in samples], dtype=np.int64)
        obs_valid = np.zeros(n, bool)
        force_valid = np.zeros(n, bool)
        action_valid = np.zeros(n, bool)
        hand_q = np.zeros((n, 16))
        base_from_tcp = np.tile(np.eye(4), (n, 1, 1))
        readings = np.zeros((n, NUM_PADS, TAXELS_PER_PAD, 3), np.float32)
        pad_valid = np.zeros((n, NUM_PADS), bool)
        action_base = np.zeros((n, schema.ACTION_DIM))
        action_base[:, 3] = action_base[:, 7] = 1.0  # identity rotation where no action exists (kept invalid)
        skew_ms = np.full((n, len(topics)), np.nan, np.float32)
        clouds = []
        images = np.zeros((n, 3, image_size, image_size), np.uint8) if image_size is not None else None
        reasons = {"missing_topic": 0, "stale": 0, "non_finite_state": 0}
        max_skew_ns = config.max_observation_skew_s * 1e9
        for j, sample in enumerate(samples):
            m = sample.messages
            for k, topic in enumerate(topics):
                if topic in sample.skew_ns:
                    skew_ms[j, k] = sample.skew_ns[topic] / 1e6
            try:
                action = _action_base(m, action_topics, JOINT_NAMES)
                if action is not None and np.isfinite(action).all():
                    action_base[j], action_valid[j] = action, True
                state_ok = schema.TOPIC_HAND_STATE in m and schema.TOPIC_ARM_STATE in m
                if state_ok:
                    hand_q[j] = codec.joints_from_message(m[schema.TOPIC_HAND_STATE].message, JOINT_NAMES)
                    pose7 = np.asarray(m[schema.TOPIC_ARM_STATE].message.tcp_pose, dtype=np.float64)
                    if pose7.shape != (7,) or not np.isfinite(pose7).all() or not np.isfinite(hand_q[j]).all():
                        state_ok = False
                        reasons["non_finite_state"] += 1
                    else:
                        base_from_tcp[j] = codec.pose7_to_matrix(pose7)
                tactile_ok = schema.TOPIC_TACTILE in m
                if tactile_ok:
                    raw, valid = codec.tactile_from_message(m[schema.TOPIC_TACTILE].message)
                    readings[j], pad_valid[j] = force_ops.clean_tactile(raw, valid)
                force_valid[j] = state_ok and tactile_ok
                present = all(t in m for t in obs_topics) and (not has_color or color_topic in m)
                fresh = present and all(sample.skew_ns[t] <= max_skew_ns for t in fresh_topics)
                if not present:
                    reasons["missing_topic"] += 1
                elif not fresh:
                    reasons["stale"] += 1
                obs_valid[j] = force_valid[j] and fresh
                if obs_valid[j]:
                    depth = codec.decode_depth(m[depth_topic].message)
                    DEPTH_FRAMES_DECODED += 1
                    color = codec.decode_color(m[color_topic].message) if has_color else None
                    if images is not None:
                        images[j] = classifier_image(color, image_size)
                    clouds.append(
                        cloud_from_rgbd(
                            depth, color, camera, config.workspace_min_m, config.workspace_max_m, config.voxel_size_m
                        )
                    )
                else:
                    clouds.append(None)
            except (codec.DecodeError, ValueError) as exc:
                raise EpisodeDataError(
                    path,
                    f"frame at {(sample.time_ns - episode.start_ns) / 1e9:.2f} s does not decode ({exc})",
                    "repair or re-record the episode",
                ) from exc

        pad_poses = pad_poses_in_camera(model, hand_q, base_from_tcp, camera_from_base)
        pad_poses[~force_valid] = np.eye(4)
        net = force_ops.net_force(pad_poses[..., :3, :3], readings, config.force_reading_signs)
        net[~force_valid] = 0.0
        features = tactile_features(pad_poses, readings, config.taxel_force_scale_newton, config.euler_convention)
        action_camera = actions_to_camera(action_base, base_from_camera)
        camera_from_tcp = camera_from_base @ base_from_tcp
        state = np.concatenate([camera_from_tcp[:, :3, 3], rotation_to_6d(camera_from_tcp[:, :3, :3]), hand_q], 1)

        sizes = np.array([0 if c is None else len(c) for c in clouds], dtype=np.int64)
        offsets = np.concatenate([[0], np.cumsum(sizes)])
        kept = [c for c in clouds if c is not None and len(c)]

        coords = np.concatenate([c.coords for c in kept]) if kept else np.zeros((0, 3), np.int32)
        xyz = np.concatenate([c.xyz for c in kept]) if kept else np.zeros((0, 3), np.float32)
        rgb = np.concatenate([c.rgb for c in kept]) if kept else np.zeros((0, 3), np.uint8)
        arrays = {
            "time_ns": time_ns, "obs_valid": obs_valid, "force_valid": force_valid, "action_valid": action_valid,
            "cloud_offsets": offsets, "cloud_coords": compact_coords(coords),
            "cloud_subvoxel": encode_cloud_offset(xyz, coords, config.voxel_size_m), "cloud_rgb": rgb,
            "pad_poses": pad_poses.astype(np.float32),
            "taxel_forces": readings,
            "pad_valid": pad_valid,
            "tactile": features,
            "net_force": net.astype(np.float32),
            "action": action_camera.astype(np.float32),
            "state": state.astype(np.float32),
            "skew_ms": skew_ms,
        }
        if images is not None:
            arrays[CLASSIFIER_IMAGE_ARRAY] = images
        valid_actions = action_camera[action_valid]
        meta = {
            "episode_id": episode.info.episode_id,
            "episode_path": str(path),
            "task": episode.info.task,
            "hand_side": side,
            "camera": camera_name,
            "camera_record": record,
            "has_color": has_color,
            "action_topics": action_topics,
            "skew_topics": topics,
            "start_ns": episode.start_ns,
            "end_ns": episode.end_ns,
            "frames": n,
            "obs_frames": int(obs_valid.sum()),
            "dropped": reasons,
            "invalid_pad_frames": int((~pad_valid[force_valid]).sum()),
            "voxels_per_frame_mean": float(sizes[obs_valid].mean()) if obs_valid.any() else 0.0,
            "action_min": valid_actions.min(0).tolist() if len(valid_actions) else None,
            "action_max": valid_actions.max(0).tolist() if len(valid_actions) else None,
            "config": config.cache_fields(),
            "build_seconds": time.monotonic() - started,
        }
        return arrays, meta
