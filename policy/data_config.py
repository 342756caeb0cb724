"""Every constant of the AdapTac dataset: sampling, point cloud, tactile features, forces, action chunks,
normalisation, augmentation and caching. Load from YAML with ``adaptac_collect.config_io.from_dict(DataConfig, d)``.

Defaults follow AdapTac's released code (POLICY.md section 1) unless a comment says otherwise. Everything is in the
CAMERA frame, as in the paper; the camera pose in the robot base comes from each episode's calibration record.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
from dataclasses import dataclass, field
from typing import Literal

# Bump when the cache layout or anything computed into it changes meaning: old cache files are then rebuilt.
CACHE_FORMAT_VERSION = 2

# AdapTac's camera-frame workspace for its L515 mount (convert_zarr.py), metres.
ADAPTAC_L515_WORKSPACE_MIN_M = (-0.20, -0.20, 0.85)
ADAPTAC_L515_WORKSPACE_MAX_M = (0.45, 0.30, 1.35)
# The simulated rig's camera (adaptac_collect.sim.config: eye (0.95, -0.40, 0.70) looking at (0.45, 0, 0.08)):
# a box around the table region x 0.2..0.75, |y| < 0.35 m of the base frame and the hand's reach above it.
SIM_WORKSPACE_MIN_M = (-0.40, -0.45, 0.55)
SIM_WORKSPACE_MAX_M = (0.45, 0.35, 1.25)
WORKSPACE_PRESETS = {
    "adaptac_l515": (ADAPTAC_L515_WORKSPACE_MIN_M, ADAPTAC_L515_WORKSPACE_MAX_M),
    "sim": (SIM_WORKSPACE_MIN_M, SIM_WORKSPACE_MAX_M),
}

Vec3 = tuple[float, float, float]


@dataclass(frozen=True)
class NormalizationConfig:
    """Action normalisation to [-1, 1] per dimension (``policy.data.normalize.ActionNormalizer``).

    xyz: ``"dataset"`` (default): the per-axis min/max of the dataset's (unaugmented) TCP positions widened by
    ``translation_margin_m`` and, with augmentation on, by its largest translation (Diffusion Policy's 'limits' mode
    plus RISE's advice to extend the range beyond the data for augmentation). ``"workspace"``: AdapTac's fixed
    TRANS_MIN/MAX = the workspace crop widened by the margin; a TCP outside it normalises beyond +-1, which the
    clipped sampler can never output, so building such a normaliser warns. Hand joints by the joint limits, rot6d
    left raw (both as AdapTac)."""

    translation_bounds: Literal["workspace", "dataset"] = "dataset"
    translation_margin_m: float = 0.05  # TRANS range = crop +- 5 cm in AdapTac
    joint_bounds: Literal["limits", "dataset"] = "limits"
    range_eps: float = 1e-4  # dimensions whose range is below this are centred, not scaled (DP)

    def __post_init__(self):
        if self.translation_bounds not in ("workspace", "dataset"):
            raise ValueError(f"translation_bounds must be 'workspace' or 'dataset', got {self.translation_bounds!r}")
        if self.joint_bounds not in ("limits", "dataset"):
            raise ValueError(f"joint_bounds must be 'limits' or 'dataset', got {self.joint_bounds!r}")
        if self.translation_margin_m < 0 or self.range_eps <= 0:
            raise ValueError("translation_margin_m must be >= 0 and range_eps > 0")


@dataclass(frozen=True)
class AugmentationConfig:
    """Random SE(3) applied consistently to the cloud, the action's TCP poses, the pad poses and every force vector
    (RISE/AdapTac ``_augmentation``). R = Rz @ Ry @ Rx with each angle uniform in its range, then translation.

    AdapTac's task configs ship with augmentation off; the ranges are theirs (trans +-0.2 m, rot +-30 deg).
    ``rotation_center="camera"`` rotates about the camera origin (AdapTac, pre-RISE-PR#3); ``"centroid"`` about the
    cloud centroid (RISE after PR #3), which keeps the scene in view for large angles."""

    enabled: bool = False
    translation_min_m: Vec3 = (-0.2, -0.2, -0.2)
    translation_max_m: Vec3 = (0.2, 0.2, 0.2)
    rotation_min_deg: Vec3 = (-30.0, -30.0, -30.0)
    rotation_max_deg: Vec3 = (30.0, 30.0, 30.0)
    rotation_center: Literal["camera", "centroid"] = "camera"
    # Colour jitter on the per-voxel colours (RISE: brightness 0.4, contrast 0.4, saturation 0.2, probability 0.2;
    # RISE's hue 0.1 is not applied: hue shifts need per-point HSV round trips for little gain with use_color off).
    color_jitter_probability: float = 0.0
    brightness: float = 0.4
    contrast: float = 0.4
    saturation: float = 0.2

    def __post_init__(self):
        for lo, hi, name in (
            (self.translation_min_m, self.translation_max_m, "translation"),
            (self.rotation_min_deg, self.rotation_max_deg, "rotation"),
        ):
            if len(lo) != 3 or len(hi) != 3 or any(a > b for a, b in zip(lo, hi)):
                raise ValueError(f"augmentation {name} range must be three (min <= max) pairs, got {lo} .. {hi}")
        if self.rotation_center not in ("camera", "centroid"):
            raise ValueError(f"rotation_center must be 'camera' or 'centroid', got {self.rotation_center!r}")
        if not 0.0 <= self.color_jitter_probability <= 1.0:
            raise ValueError("color_jitter_probability must lie in [0, 1]")


@dataclass(frozen=True)
class DataConfig:
    # ---- sampling (paper: collection and inference at 5 Hz) ----
    rate_hz: float = 5.0
    camera: str | None = None  # None: the episode's only camera
    # Observations older than this at a sample time (a stalled stream) drop the sample rather than pair stale data.
    max_observation_skew_s: float = 0.25
    # ---- point cloud ----
    workspace_min_m: Vec3 = ADAPTAC_L515_WORKSPACE_MIN_M  # camera-frame crop box
    workspace_max_m: Vec3 = ADAPTAC_L515_WORKSPACE_MAX_M
    voxel_size_m: float = 0.005
    min_cloud_voxels: int = 1  # frames whose cropped cloud has fewer voxels are not sampled (camera blocked, bad crop)
    use_color: bool = False  # AdapTac task configs: use_color false -> 3 features (xyz); true -> 6 (xyz + rgb)
    color_mean: Vec3 = (0.485, 0.456, 0.406)  # ImageNet normalisation of rgb in [0, 1]
    color_std: Vec3 = (0.229, 0.224, 0.225)
    # ---- FoAR's classifier image ----
    # Side of the square RGB image each sample carries for FoAR's ResNet18 branch (``classifier_image``, (3, S, S)
    # uint8: the whole colour frame resized as FoAR does, ``policy.data.extract.classifier_image``); None: no image
    # (every variant but FoAR). Taken from the model (``PolicyConfig.classifier_image_size``); the cache stores one
    # image per 5 Hz frame only when it is set.
    classifier_image_size: int | None = None
    # ---- tactile (3DTacDex canonical features) ----
    taxel_force_scale_newton: float = 50.0  # force channels = reading / 50
    euler_convention: str = "xyz"  # scipy as_euler("xyz") of the pad rotation, / pi
    # Reading (fx, fy, fz) -> force the object applies on the pad, in the pad frame. tactile_layout reports fz >= 0
    # as the normal force pressing INTO the pad, i.e. a force along -z; shear is already along +x/+y.
    force_reading_signs: Vec3 = (1.0, 1.0, -1.0)
    # The policy divides batch net forces by this (PolicyConfig.net_force_scale_newton); samples carry newtons.
    net_force_scale_newton: float = 5.0
    # ---- targets ----
    action_horizon: int = 20  # next k actions at 5 Hz (RISE/AdapTac num_action)
    future_force_horizon: int = 10  # next n net forces (PolicyConfig.force_head.future_horizon)
    action_source: Literal["auto", "action", "commands"] = "auto"  # "auto": /action, else /arm+/hand/command
    normalization: NormalizationConfig = field(default_factory=NormalizationConfig)
    augmentation: AugmentationConfig = field(default_factory=AugmentationConfig)
    # ---- input handling and cache ----
    on_error: Literal["raise", "skip"] = "raise"  # a bad episode: raise naming the file, or warn and leave it out
    episode_identity: Literal["stat", "sha256"] = "stat"  # cache key: episode_id + size + mtime, or file sha256

    def __post_init__(self):
        if self.rate_hz <= 0:
            raise ValueError(f"rate_hz must be positive, got {self.rate_hz}")
        if self.voxel_size_m <= 0:
            raise ValueError(f"voxel_size_m must be positive, got {self.voxel_size_m}")
        if any(lo >= hi for lo, hi in zip(self.workspace_min_m, self.workspace_max_m)):
            raise ValueError(
                f"workspace_min_m {self.workspace_min_m} must lie below workspace_max_m "
                f"{self.workspace_max_m} on every axis"
            )
        if self.action_horizon < 1 or self.future_force_horizon < 0:
            raise ValueError("action_horizon must be >= 1 and future_force_horizon >= 0")
        if self.on_error not in ("raise", "skip"):
            raise ValueError(f"on_error must be 'raise' or 'skip', got {self.on_error!r}")
        if self.action_source not in ("auto", "action", "commands"):
            raise ValueError(f"action_source must be 'auto', 'action' or 'commands', got {self.action_source!r}")
        if self.episode_identity not in ("stat", "sha256"):
            raise ValueError(f"episode_identity must be 'stat' or 'sha256', got {self.episode_identity!r}")
        if self.taxel_force_scale_newton <= 0 or self.net_force_scale_newton <= 0:
            raise ValueError("force scales must be positive")
        if self.classifier_image_size is not None and self.classifier_image_size < 1:
            raise ValueError(f"classifier_image_size must be positive or null, got {self.classifier_image_size}")

    # ---- derived ----
    @property
    def cloud_channels(self) -> int:
        return 6 if self.use_color else 3

    @property
    def translation_bounds_m(self) -> tuple[Vec3, Vec3]:
        """AdapTac's TRANS_MIN/MAX: the crop box widened by the normalisation margin."""
        m = self.normalization.translation_margin_m
        return (tuple(v - m for v in self.workspace_min_m), tuple(v + m for v in self.workspace_max_m))

    def with_workspace(self, preset: str) -> DataConfig:
        if preset not in WORKSPACE_PRESETS:
            raise ValueError(f"unknown workspace preset {preset!r}; choose one of {sorted(WORKSPACE_PRESETS)}")
        lo, hi = WORKSPACE_PRESETS[preset]
        return dataclasses.replace(self, workspace_min_m=lo, workspace_max_m=hi)

    @classmethod
    def matching(cls, policy_config, **overrides) -> DataConfig:
        """A config whose horizons, colour channels and force scale match a ``policy.config.PolicyConfig``."""
        values = dict(
            action_horizon=policy_config.action_head.horizon,
            future_force_horizon=policy_config.force_head.future_horizon,
            use_color=policy_config.vision.encoder.input_dim == 6,
            net_force_scale_newton=policy_config.net_force_scale_newton,
            classifier_image_size=policy_config.classifier_image_size,
        )
        values.update(overrides)
        return cls(**values)

    # ---- cache identity ----
    def cache_fields(self) -> dict:
        """The fields computed into the per-episode cache; changing any of them rebuilds it. Horizons,
        normalisation, colour use and augmentation act at load time and keep the cache. The classifier image is
        listed only when it is on, so caches without images keep their hash (and files)."""
        fields = {
            "format": CACHE_FORMAT_VERSION,
            "rate_hz": self.rate_hz,
            "camera": self.camera,
            "max_observation_skew_s": self.max_observation_skew_s,
            "workspace_min_m": list(self.workspace_min_m),
            "workspace_max_m": list(self.workspace_max_m),
            "voxel_size_m": self.voxel_size_m,
            "taxel_force_scale_newton": self.taxel_force_scale_newton,
            "euler_convention": self.euler_convention,
            "force_reading_signs": list(self.force_reading_signs),
            "action_source": self.action_source,
        }
        if self.classifier_image_size is not None:
            fields["classifier_image_size"] = self.classifier_image_size
        return fields

    def cache_hash(self) -> str:
        return hashlib.sha256(json.dumps(self.cache_fields(), sort_keys=True).encode()).hexdigest()[:16]
