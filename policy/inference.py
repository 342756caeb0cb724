"""Running a trained policy: ``Policy.load(checkpoint).act(observation)`` -> the next actions, denormalised.

    from policy.inference import Policy
    policy = Policy.load("runs/ours/checkpoints/last.pt", device="cpu")
    decision = policy.act(observation)        # adaptac_collect.session.policy_controller.Observation (device samples)
    decision.actions                          # (k, 25) base frame: TCP xyz, rot6d, 16 joint targets
    decision.attention                        # (2,) visual / tactile weights (force-guided fusion variants)

- Observations become model inputs with the dataset's own feature code (``policy.data``: depth -> cropped voxel
  cloud with the cache's sub-voxel quantisation, pad FK, canonical taxel features, net force), with the data config
  stored in the checkpoint, so a live frame and the same frame from an episode give identical inputs (tested).
- Every ``act`` is one re-plan: the model predicts a chunk of H actions for the next H control steps; the chunk is
  added to an ACT-style temporal ensemble (each step's action is the exp(-k i)-weighted mean over the chunks that
  cover it, oldest first, i = age rank; RISE's ``ensemble_mode act``, k = 0.01) and the ensembled actions of the next
  ``replan_every`` steps are returned. The caller executes them one per control period and calls ``act`` again.
- Actions are clamped before they leave: hand joints to the LEAP model's limits (``retarget.hand_model``), the TCP
  position to a base-frame workspace box: the rig's (``run-policy`` sets it from the rig config, ``set_workspace``),
  the sim rig's arm workspace by default. The session's ``PolicyController`` clamps again and limits the rotation per
  tick; the arm and hand drivers apply their own safety limits on top.
- FoAR (``contact_probability`` in the model's info) switches buffers at evaluation as its eval.py does: p below
  ``eval_probability_threshold`` (0.9) plans into the free-motion buffer; at or above it into the contact buffer, and
  while the measured net force is still below the contact threshold the chunk is pushed ``reactive_step_m`` (6 mm)
  along its planned direction of motion. ``PolicyDecision.info["ensemble_buffer"]`` names the buffer; chunks are
  blended within a buffer only.
"""

from __future__ import annotations

import dataclasses
import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from adaptac_collect.contract import codec
from adaptac_collect.session.action_chunks import EnsembleMode, TemporalEnsembler, action_targets
from adaptac_collect.session.policy_controller import Observation, PolicyDecision
from policy.data import forces as force_ops
from policy.data.cloud import PinholeCamera, cloud_features, cloud_from_rgbd
from policy.data.extract import classifier_image, decode_cloud_xyz, encode_cloud_offset, hand_model
from policy.data.normalize import ActionNormalizer
from policy.data.poses import actions_to_base
from policy.data.tactile_features import pad_poses_in_camera, tactile_features
from policy.data_config import DataConfig
from policy.models import AdapTacPolicy
from policy.models import batch as contract

Vec3 = tuple[float, float, float]
DEFAULT_BUFFER = "default"  # the one ensemble of every variant but FoAR
FREE_BUFFER, CONTACT_BUFFER = "free", "contact"  # FoAR's two (eval.py: the normal and the force buffer)


class ObservationError(ValueError):
    """An observation cannot be turned into model inputs (non-finite state, wrong image size, ...)."""


@dataclass(frozen=True)
class InferenceConfig:
    replan_every: int = 4  # control steps executed per model call (RISE / AdapTac eval: 4)
    ensemble: EnsembleMode = "act"  # "act": exp-weighted over overlapping chunks; "new": latest chunk; "avg"
    ensemble_k: float = 0.01  # ACT / RISE weight decay over the age rank
    # Base-frame TCP position box (m); defaults: the sim rig's arm workspace. Set the real cell's for the real rig.
    tcp_workspace_min_m: Vec3 = (0.10, -0.50, 0.0)
    tcp_workspace_max_m: Vec3 = (0.85, 0.50, 0.70)
    use_ema: bool = True  # EMA weights (Diffusion Policy evaluates with them); False: the raw trained weights
    seed: int | None = 0  # diffusion sampling noise; None: not reproducible

    def __post_init__(self):
        if self.replan_every < 1:
            raise ValueError(f"replan_every must be at least 1, got {self.replan_every}")
        if self.ensemble not in ("act", "new", "avg"):
            raise ValueError(f"ensemble must be 'act', 'new' or 'avg', got {self.ensemble!r}")
        if any(lo >= hi for lo, hi in zip(self.tcp_workspace_min_m, self.tcp_workspace_max_m)):
            raise ValueError("tcp_workspace_min_m must lie below tcp_workspace_max_m on every axis")


# ------------------------------------------------------------------------------------------------ features
class ObservationBuilder:
    """Device samples -> one model sample (``policy.models.batch`` contract), exactly as the dataset computes it."""

    def __init__(self, camera_record: dict, data_config: DataConfig, hand_side: str):
        self.data = data_config
        self.camera = PinholeCamera.from_calibration(camera_record)
        base_from_camera = np.asarray(camera_record.get("base_from_camera", []), dtype=np.float64)
        if base_from_camera.shape != (4, 4):
            raise ObservationError("the camera calibration needs a 4x4 base_from_camera (hand-eye calibration)")
        self.base_from_camera = base_from_camera
        self.camera_from_base = np.linalg.inv(base_from_camera)
        self.model = hand_model(hand_side)

    @staticmethod
    def camera_record(intrinsics, base_from_camera: np.ndarray) -> dict:
        """The calibration record (as episodes store it) of a camera's intrinsics + extrinsics."""
        k = intrinsics
        return {"width": k.width, "height": k.height, "fx": k.fx, "fy": k.fy, "cx": k.cx, "cy": k.cy,
                "distortion_model": k.distortion_model, "distortion": list(k.distortion),
                "depth_scale_m": k.depth_scale_m, "base_from_camera": np.asarray(base_from_camera).tolist()}

    def build(self, obs: Observation) -> dict:
        cfg = self.data
        if obs.rgbd.depth is None:
            raise ObservationError("the camera frame has no depth image; the policy needs an RGB-D camera")
        hand_q = np.asarray(obs.hand.position, dtype=np.float64)
        pose7 = np.asarray(obs.arm.tcp_pose, dtype=np.float64)
        if hand_q.shape != (16,) or pose7.shape != (7,) or not (np.isfinite(hand_q).all() and np.isfinite(pose7).all()):
            raise ObservationError("hand joint state or arm TCP pose is missing or non-finite")
        color = obs.rgbd.color if cfg.use_color else None
        try:
            cloud = cloud_from_rgbd(obs.rgbd.depth, color, self.camera, cfg.workspace_min_m, cfg.workspace_max_m,
                                    cfg.voxel_size_m)
        except ValueError as exc:
            raise ObservationError(str(exc)) from exc
        if len(cloud) < cfg.min_cloud_voxels:
            raise ObservationError(
                f"the cropped cloud has {len(cloud)} voxels (< {cfg.min_cloud_voxels}); is the camera blocked or "
                "the workspace crop wrong for this camera?"
            )
        # The cache stores each voxel's mean point quantised inside its voxel; do the same so inputs match exactly.
        xyz = decode_cloud_xyz(cloud.coords, encode_cloud_offset(cloud.xyz, cloud.coords, cfg.voxel_size_m),
                               cfg.voxel_size_m)
        readings, _ = force_ops.clean_tactile(obs.tactile.forces, obs.tactile.valid)
        base_from_tcp = codec.pose7_to_matrix(pose7)
        pads = pad_poses_in_camera(self.model, hand_q[None], base_from_tcp[None], self.camera_from_base)[0]
        net = force_ops.net_force(pads[..., :3, :3], readings, cfg.force_reading_signs)
        features = tactile_features(pads, readings, cfg.taxel_force_scale_newton, cfg.euler_convention)
        sample = {
            contract.CLOUD_COORDS: np.ascontiguousarray(cloud.coords, dtype=np.int32),
            contract.CLOUD_FEATS: cloud_features(xyz, cloud.rgb, cfg.use_color, cfg.color_mean, cfg.color_std),
            contract.TACTILE: features.astype(np.float32, copy=False),
            contract.OBS_NET_FORCE: net.astype(np.float32),
        }
        if cfg.classifier_image_size is not None:  # FoAR's classifier: the colour frame, resized as the cache does
            if obs.rgbd.color is None:
                raise ObservationError("FoAR's contact classifier needs the camera's colour image and the frame has "
                                       "none; stream colour from the camera")
            try:
                sample[contract.CLASSIFIER_IMAGE] = classifier_image(obs.rgbd.color, cfg.classifier_image_size)
            except ValueError as exc:
                raise ObservationError(str(exc)) from exc
        return sample


# -------------------------------------------------------------------------------------------------- policy
def _load_configs(state: dict):
    from adaptac_collect.config_io import from_dict
    from policy.training.config import policy_config_from_dict

    policy_cfg = policy_config_from_dict(state["policy_config"])
    # The checkpoint holds the trained tactile and RGB-trunk weights; the pretrained files are not needed (or present)
    # any more.
    policy_cfg = dataclasses.replace(
        policy_cfg, tactile=dataclasses.replace(policy_cfg.tactile, pretrained_path=None),
        contact_gating=dataclasses.replace(policy_cfg.contact_gating, image_encoder_weights=None))
    return policy_cfg, from_dict(DataConfig, state["data_config"])


class Policy:
    """A trained policy with its normalisation and feature config, ready to act on device observations."""

    def __init__(self, model: AdapTacPolicy, data_config: DataConfig, normalizer: ActionNormalizer, hand_side: str,
                 device: torch.device | str = "cpu", config: InferenceConfig = InferenceConfig(), source: str = ""):
        self.model = model.to(device).eval()
        self.device = torch.device(device)
        self.data_config = data_config
        self.normalizer = normalizer
        self.hand_side = hand_side
        self.config = config
        self.source = source
        self._force_range_warned = False
        self.horizon = model.cfg.action_head.horizon
        if config.replan_every > self.horizon:
            raise ValueError(f"replan_every ({config.replan_every}) exceeds the action horizon ({self.horizon})")
        hand = hand_model(hand_side)
        self.joint_lower, self.joint_upper = np.asarray(hand.lower), np.asarray(hand.upper)
        self._ensemblers: dict[str, TemporalEnsembler] = {}
        self._buffer = DEFAULT_BUFFER
        self._builders: dict[bytes, ObservationBuilder] = {}
        self._generator: torch.Generator | None = None
        self.reset()

    @classmethod
    def load(cls, checkpoint: str | Path, device: str = "cpu", config: InferenceConfig = InferenceConfig()) -> Policy:
        from policy.training.checkpoint import load_checkpoint

        state = load_checkpoint(checkpoint)
        policy_cfg, data_cfg = _load_configs(state)
        model = AdapTacPolicy(policy_cfg)
        model.load_state_dict(state["ema_model"] if config.use_ema else state["model"])
        normalizer = ActionNormalizer.from_state_dict(state["normalizer"])
        return cls(model, data_cfg, normalizer, state["hand_side"], device, config, source=state["path"])

    @property
    def name(self) -> str:
        return self.model.cfg.name

    @property
    def ensembler(self) -> TemporalEnsembler:
        """The ensemble of the buffer the newest plan went to (FoAR has two; every other variant one)."""
        if self._buffer not in self._ensemblers:
            self._ensemblers[self._buffer] = TemporalEnsembler(self.config.ensemble, self.config.ensemble_k)
        return self._ensemblers[self._buffer]

    def camera_on(self, rig) -> str:
        """The rig's camera this policy reads (the one it was trained on, or the rig's only one); a rig whose hand
        side or cameras do not fit the policy is a `UsageError` naming both."""
        from adaptac_collect.errors import UsageError

        if rig.hand_side != self.hand_side:
            raise UsageError(f"the policy drives a {self.hand_side} hand but the rig has a {rig.hand_side} hand")
        cameras = rig.devices.cameras
        name = self.data_config.camera or (next(iter(cameras)) if len(cameras) == 1 else None)
        if name not in cameras:
            raise UsageError(f"the policy was trained on camera {self.data_config.camera!r}; the rig has "
                             f"{sorted(cameras)}")
        return name

    def set_workspace(self, lower_m, upper_m) -> None:
        """Clamp TCP targets into this base-frame box (the rig's, e.g. RigConfig.arm.workspace_lower_m/upper_m)."""
        self.config = dataclasses.replace(self.config, tcp_workspace_min_m=tuple(float(v) for v in lower_m),
                                          tcp_workspace_max_m=tuple(float(v) for v in upper_m))

    def reset(self) -> None:
        """Start a new episode: empty ensembles, step 0, sampling noise re-seeded."""
        self._ensemblers.clear()
        self._buffer = DEFAULT_BUFFER
        self.step = 0
        if self.config.seed is not None:
            self._generator = torch.Generator(self.device).manual_seed(self.config.seed)

    # ---- one model call ----------------------------------------------------------------------------------
    def builder(self, intrinsics, base_from_camera: np.ndarray) -> ObservationBuilder:
        key = repr(intrinsics).encode() + np.asarray(base_from_camera, dtype=np.float64).tobytes()
        if key not in self._builders:
            record = ObservationBuilder.camera_record(intrinsics, base_from_camera)
            self._builders[key] = ObservationBuilder(record, self.data_config, self.hand_side)
        return self._builders[key]

    def model_inputs(self, obs: Observation) -> dict:
        """The model sample of an observation (the dataset's features; see ``ObservationBuilder``)."""
        return self.builder(obs.intrinsics, obs.base_from_camera).build(obs)

    def _check_force_range(self, samples: list[dict]) -> None:
        cfg = self.model.cfg
        covered = cfg.net_force_scale_newton * cfg.force_head.diffusion.clip_sample_range
        largest = max(float(np.linalg.norm(s[contract.OBS_NET_FORCE])) for s in samples)
        if largest > covered and not self._force_range_warned:
            self._force_range_warned = True
            warnings.warn(f"the observed net force {largest:.1f} N exceeds the +-{covered:.1f} N the policy's force "
                          "scale covers (the training data's range): its force predictions saturate", stacklevel=3)

    @torch.no_grad()
    def predict(self, samples: list[dict]) -> tuple[np.ndarray, dict]:
        """Model samples -> (normalised camera-frame chunks (B, H, 25), info with numpy values)."""
        self._check_force_range(samples)
        batch = contract.collate(samples)
        batch = {k: v.to(self.device) if isinstance(v, torch.Tensor) else v for k, v in batch.items()}
        action, info = self.model.predict_action(batch, generator=self._generator)
        return action.cpu().numpy(), {k: None if v is None else v.cpu().numpy() for k, v in info.items()}

    def to_base_actions(self, normalized: np.ndarray, base_from_camera: np.ndarray) -> np.ndarray:
        """(..., 25) normalised camera-frame actions -> clamped base-frame actions."""
        camera = self.normalizer.denormalize(np.asarray(normalized, dtype=np.float64))
        base = actions_to_base(camera, base_from_camera)
        base[..., 0:3] = np.clip(base[..., 0:3], self.config.tcp_workspace_min_m, self.config.tcp_workspace_max_m)
        base[..., 9:25] = np.clip(base[..., 9:25], self.joint_lower, self.joint_upper)
        return base

    # ---- the closed loop ---------------------------------------------------------------------------------
    def plan(self, obs: Observation) -> PolicyDecision:
        """One model call on ``obs``: the whole chunk of H base-frame actions for the ticks from the observation's
        on (the session's ``PolicyController`` blends chunks and aligns them to its ticks)."""
        sample = self.model_inputs(obs)
        normalized, info = self.predict([sample])
        actions = self._held_where_degenerate(self.to_base_actions(normalized[0], obs.base_from_camera), obs)
        actions, self._buffer = self._contact_gated(actions, sample, info, obs)
        return self._decision(actions, sample, info, normalized[0], obs)

    def act(self, obs: Observation) -> PolicyDecision:
        """Synchronous use without a controller: re-plan on ``obs`` and return the ensembled actions of the next
        ``replan_every`` steps (the caller executes them one per control period and calls ``act`` again)."""
        sample = self.model_inputs(obs)
        normalized, info = self.predict([sample])
        plan = self._held_where_degenerate(self.to_base_actions(normalized[0], obs.base_from_camera), obs)
        plan, self._buffer = self._contact_gated(plan, sample, info, obs)
        self.ensembler.add(self.step, plan)
        steps = range(self.step, self.step + self.config.replan_every)
        actions = np.stack([self.ensembler.action(s) for s in steps])
        self.step += self.config.replan_every
        self.ensembler.prune(self.step)
        return self._decision(actions, sample, info, normalized[0], obs)

    def _contact_gated(self, actions: np.ndarray, sample: dict, info: dict, obs: Observation) -> tuple[np.ndarray, str]:
        """FoAR's evaluation-time switch (module docstring) -> (actions, buffer name); other variants pass through."""
        probability = info.get("contact_probability")
        if probability is None:
            return actions, DEFAULT_BUFFER
        gating = self.model.cfg.contact_gating
        if float(probability[0]) < gating.eval_probability_threshold:
            return actions, FREE_BUFFER
        if float(np.linalg.norm(sample[contract.OBS_NET_FORCE])) < gating.force_threshold_newton:
            # Contact predicted but not yet felt: push the chunk along its planned direction of motion.
            direction = actions[: gating.reactive_lookahead, 0:3].mean(axis=0) - np.asarray(obs.arm.tcp_pose[:3])
            norm = float(np.linalg.norm(direction))
            if norm > 1e-9:
                actions = actions.copy()
                actions[:, 0:3] += gating.reactive_step_m * direction / norm
                actions[:, 0:3] = np.clip(actions[:, 0:3], self.config.tcp_workspace_min_m,
                                          self.config.tcp_workspace_max_m)
        return actions, CONTACT_BUFFER

    @staticmethod
    def _held_where_degenerate(actions: np.ndarray, obs: Observation) -> np.ndarray:
        """A degenerate 6-D rotation (parallel columns) has no rotation: hold the measured TCP pose there."""
        bad = ~np.isfinite(actions).all(axis=-1)
        if bad.any():
            held = codec.action_vector(np.asarray(obs.arm.tcp_pose, float), np.asarray(obs.hand.position, float))
            actions = actions.copy()
            actions[bad, 0:9] = held[0:9]
            actions[bad, 9:25] = np.where(np.isfinite(actions[bad, 9:25]), actions[bad, 9:25], held[9:25])
        return actions

    def _decision(self, actions: np.ndarray, sample: dict, info: dict, normalized: np.ndarray,
                  obs: Observation) -> PolicyDecision:
        targets = [action_targets(a) for a in actions]
        attention = info.get("attention")
        predicted = info.get("predicted_force")
        return PolicyDecision(
            actions=actions,
            tcp_targets=np.stack([t for t, _ in targets]),
            hand_targets=np.stack([h for _, h in targets]),
            attention=None if attention is None else attention[0].astype(np.float64),
            observed_force=sample[contract.OBS_NET_FORCE].astype(np.float64),
            predicted_force=None if predicted is None else predicted[0].astype(np.float64),
            info={"plan": self.to_base_actions(normalized, obs.base_from_camera),
                  "voxels": len(sample[contract.CLOUD_COORDS]), "ensemble_buffer": self._buffer,
                  **({"contact_probability": float(info["contact_probability"][0])}
                     if info.get("contact_probability") is not None else {})},
        )
