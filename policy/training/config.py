"""Configuration of one training run (``adaptac-train --config FILE key=value ...``).

A YAML/TOML file maps onto ``TrainConfig``; ``key.sub=value`` overrides are applied on top (values parsed as YAML).
Defaults follow AdapTac's / RISE's released training scripts (POLICY.md): AdamW (0.95, 0.999), lr 3e-4, weight decay
1e-6, cosine schedule with 1000 warmup steps, gradient value clipping at 5, seed 233; EMA as Diffusion Policy.

The model comes from ``policy.config.policy_config(variant, size)`` plus nested ``model.overrides``; the dataset from
``policy.data_config.DataConfig`` whose horizons, colour use and force scale are always taken from the model (setting
them in ``data.config`` is an error, so the two cannot disagree).
"""

from __future__ import annotations

import copy
import dataclasses
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from adaptac_collect import config_io
from policy.config import VARIANTS, ForceLossSchedule, PolicyConfig, policy_config
from policy.data_config import WORKSPACE_PRESETS, DataConfig
from policy.models.ema import EMAConfig

# DataConfig fields that are derived from the model (DataConfig.matching) and may not be set by hand.
MODEL_DERIVED_DATA_FIELDS = ("action_horizon", "future_force_horizon", "use_color", "net_force_scale_newton",
                             "classifier_image_size")
DEVICES = ("auto", "cpu", "cuda")
PRETRAIN_AUTO = "auto"  # model.tactile_pretrained: pretrain the tactile encoder as the run's first step
# PyYAML (YAML 1.1) reads 3e-4 as a string (it wants 3.0e-4); such strings are read as the numbers they spell.
_SCIENTIFIC = re.compile(r"^[-+]?(\d+\.?\d*|\.\d+)[eE][-+]?\d+$")


@dataclass(frozen=True)
class ModelSection:
    variant: str = "ours"  # a key of policy.config.VARIANTS (one paper row)
    size: str = "full"  # "full" (paper sizes) or "tiny" (tests, CPU smoke runs)
    # The tactile GAT's initial weights: "auto" = pretrain it (3DTacDex objective) on every episode of the dataset,
    # failed and unlabelled ones included, as the first step of the run (``tactile_pretraining``); a path = an encoder
    # saved by `adaptac-collect pretrain-tactile`; null = random (then the tactile lr must not be AdapTac's 1e-5).
    tactile_pretrained: str | None = None
    # Newtons per model unit of the net forces; null: from the dataset's largest net force (force_scale_from_data).
    net_force_scale_newton: float | None = None
    # FoAR's RGB ResNet18 starts from this torchvision ImageNet state dict (resnet18-f37072fd.pth, IMAGENET1K_V1), as
    # FoAR's does; null = random weights (warned at the start of training). Sets contact_gating.image_encoder_weights.
    image_encoder_weights: str | None = None
    # Nested PolicyConfig fields replaced after the variant is built, e.g. {"force_head": {"future_horizon": 10}}.
    overrides: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self):
        if self.variant not in VARIANTS:
            raise ValueError(f"model.variant {self.variant!r} is unknown; choose one of {sorted(VARIANTS)}")
        if self.size not in ("full", "tiny"):
            raise ValueError(f"model.size must be 'full' or 'tiny', got {self.size!r}")
        if self.net_force_scale_newton is not None and not self.net_force_scale_newton > 0:
            raise ValueError(f"model.net_force_scale_newton must be positive or null, got {self.net_force_scale_newton}")


@dataclass(frozen=True)
class DataSection:
    # Episode files: paths, or {path: ..., trim: [start_s, end_s]} mappings. Or a curated dataset folder instead.
    episodes: list[Any] = field(default_factory=list)
    dataset_root: str | None = None
    cache_dir: str = "cache"
    workspace: str | None = None  # a preset of policy.data_config.WORKSPACE_PRESETS replacing the crop box
    config: DataConfig = field(default_factory=DataConfig)
    num_workers: int = 2  # DataLoader worker processes per rank
    build_workers: int = 1  # processes extracting episodes into the cache (first run only)

    def __post_init__(self):
        if bool(self.episodes) == bool(self.dataset_root):
            raise ValueError(
                "set exactly one of data.episodes (a list of .mcap files) and data.dataset_root (a curated folder)"
            )
        if self.workspace is not None and self.workspace not in WORKSPACE_PRESETS:
            raise ValueError(f"data.workspace {self.workspace!r} is unknown; choose one of {sorted(WORKSPACE_PRESETS)}")
        if self.num_workers < 0 or self.build_workers < 1:
            raise ValueError("data.num_workers must be >= 0 and data.build_workers >= 1")

    def episode_source(self):
        """What ``policy.data.resolve_episodes`` takes: the dataset folder, or [(path, trim or None)]."""
        if self.dataset_root:
            return self.dataset_root
        out = []
        for item in self.episodes:
            if isinstance(item, str):
                out.append((item, None))
            elif isinstance(item, dict) and set(item) <= {"path", "trim"} and "path" in item:
                trim = item.get("trim")
                out.append((str(item["path"]), tuple(trim) if trim is not None else None))
            else:
                raise ValueError(f"data.episodes entry {item!r} must be a path or {{path: ..., trim: [start, end]}}")
        return out


@dataclass(frozen=True)
class OptimizerSection:
    lr: float = 3e-4  # everything but the tactile encoder
    tactile_lr: float = 1e-5  # the (pretrained) tactile encoder + reducer (AdapTac)
    betas: tuple[float, float] = (0.95, 0.999)
    weight_decay: float = 1e-6
    eps: float = 1e-8


@dataclass(frozen=True)
class ScheduleSection:
    """Linear warmup from 0, then half a cosine down to ``min_lr_ratio`` x lr (diffusers' cosine schedule)."""

    warmup_steps: int = 1000
    min_lr_ratio: float = 0.0

    def __post_init__(self):
        if self.warmup_steps < 0 or not 0.0 <= self.min_lr_ratio <= 1.0:
            raise ValueError("schedule.warmup_steps must be >= 0 and schedule.min_lr_ratio in [0, 1]")


@dataclass(frozen=True)
class TactilePretrainingSection:
    """The pretraining step of ``model.tactile_pretrained: auto`` (``policy.pretrain_tactile``; 3DTacDex's recipe)."""

    steps: int = 10_000
    batch_size: int = 512
    eval_every: int = 200
    # Curated datasets: pretrain on every episode that is not discarded (failures and unlabelled play included;
    # the objective needs touch, not success); "success" restricts it to the training episodes.
    label: str | None = None

    def __post_init__(self):
        if self.steps < 1 or self.batch_size < 1 or self.eval_every < 1:
            raise ValueError("tactile_pretraining.steps, batch_size and eval_every must be at least 1")


UNTRAINED_TACTILE_MAX_LR = 1e-4  # a random tactile encoder trained below this rate stays close to random


@dataclass(frozen=True)
class TrainConfig:
    model: ModelSection = field(default_factory=ModelSection)
    data: DataSection = field(default_factory=lambda: DataSection(dataset_root="episodes"))
    optimizer: OptimizerSection = field(default_factory=OptimizerSection)
    schedule: ScheduleSection = field(default_factory=ScheduleSection)
    batch_size: int = 16  # per rank; the global batch is batch_size x world size
    grad_accum_steps: int = 1  # micro-batches per rank per optimizer step (batch_size must divide by it)
    steps: int | None = None  # optimizer steps; or
    epochs: int | None = None  # passes over the dataset (exactly one of steps / epochs)
    grad_clip_value: float | None = 5.0  # AdapTac: clip_grad_value_(5.0)
    grad_clip_norm: float | None = None  # optional global-norm clipping on top
    ema_enabled: bool = True
    ema: EMAConfig = field(default_factory=EMAConfig)
    tactile_pretraining: TactilePretrainingSection = field(default_factory=TactilePretrainingSection)
    force_loss_schedule: ForceLossSchedule = field(default_factory=ForceLossSchedule)
    nan_guard_max_consecutive: int = 10  # abort after this many non-finite steps in a row
    seed: int = 233  # RISE's
    checkpoint_every: int = 1000  # steps; the last step always saves
    keep_checkpoints: int = 3  # step_*.pt files kept besides last.pt
    log_every: int = 10  # steps between metric rows
    plot_every: int = 500  # steps between redraws of loss.png (rank 0)
    output_dir: str = "runs/adaptac"
    device: str = "auto"  # auto: cuda when available
    find_unused_parameters: bool = True  # AdapTac's DDP setting; every variant has modules some batches skip
    deterministic: bool = False  # torch.use_deterministic_algorithms (slower on GPU)

    def __post_init__(self):
        if (self.steps is None) == (self.epochs is None):
            raise ValueError("set exactly one of steps and epochs (e.g. steps=20000 or epochs=1000)")
        if (self.steps is not None and self.steps < 1) or (self.epochs is not None and self.epochs < 1):
            raise ValueError("steps / epochs must be at least 1")
        if self.batch_size < 1 or self.grad_accum_steps < 1 or self.batch_size % self.grad_accum_steps:
            raise ValueError(
                f"batch_size ({self.batch_size}) must be a positive multiple of grad_accum_steps "
                f"({self.grad_accum_steps})"
            )
        for name in ("checkpoint_every", "log_every", "plot_every", "nan_guard_max_consecutive", "keep_checkpoints"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be at least 1, got {getattr(self, name)}")
        if self.device not in DEVICES and not self.device.startswith("cuda:"):
            raise ValueError(f"device must be one of {DEVICES} (or cuda:N), got {self.device!r}")
        for name in ("grad_clip_value", "grad_clip_norm"):
            value = getattr(self, name)
            if value is not None and value <= 0:
                raise ValueError(f"{name} must be positive or null, got {value}")

    @property
    def micro_batch_size(self) -> int:
        return self.batch_size // self.grad_accum_steps


# ---------------------------------------------------------------------------------------------------- loading
def load_train_config(path: str | Path | None = None, overrides: list[str] | None = None) -> TrainConfig:
    """File (YAML/TOML) + ``key.sub=value`` overrides -> TrainConfig (errors name the bad key)."""
    data = config_io.load_file(path) if path is not None else {}
    data = coerce_scientific(config_io.apply_overrides(data, overrides or []))
    derived = sorted(set((data.get("data") or {}).get("config") or {}) & set(MODEL_DERIVED_DATA_FIELDS))
    if derived:
        raise config_io.ConfigError(
            f"data.config.{derived[0]} is taken from the model (horizons, colour, force scale, FoAR's image size); "
            "remove it and set the model instead (model.overrides, e.g. action_head.horizon or "
            "contact_gating.image_size)"
        )
    try:
        return config_io.from_dict(TrainConfig, data)
    except (TypeError, ValueError) as exc:
        if isinstance(exc, config_io.ConfigError):
            raise
        raise config_io.ConfigError(str(exc)) from exc


def coerce_scientific(value):
    """Strings like '1e-5' (PyYAML leaves them unparsed) -> float, recursively."""
    if isinstance(value, dict):
        return {k: coerce_scientific(v) for k, v in value.items()}
    if isinstance(value, list):
        return [coerce_scientific(v) for v in value]
    if isinstance(value, str) and _SCIENTIFIC.match(value):
        return float(value)
    return value


def config_to_dict(config) -> dict:
    return dataclasses.asdict(config)


def _merge(base: dict, update: dict, where: str) -> dict:
    out = copy.deepcopy(base)
    for key, value in update.items():
        if key not in out:
            raise config_io.ConfigError(f"model.overrides{where}: unknown PolicyConfig field {key!r}")
        if isinstance(value, dict) and isinstance(out[key], dict):
            out[key] = _merge(out[key], value, f"{where}.{key}")
        else:
            out[key] = value
    return out


def policy_config_from_dict(values: dict) -> PolicyConfig:
    """The inverse of dataclasses.asdict(PolicyConfig) (checkpoints store the model config this way). Configs saved
    before the fusion had variants are the released variant; their retired flags are dropped."""
    values = copy.deepcopy(values)
    fusion = values.get("fusion_attention")
    if isinstance(fusion, dict) and "variant" not in fusion:
        fusion["variant"] = "released"
    for section, retired in (("force_head", "detach_guide"), ("contact_gating", "detach_features"),
                             ("contact_gating", "classifier_hidden")):
        if isinstance(values.get(section), dict):
            values[section].pop(retired, None)
    gating = values.get("contact_gating")
    if isinstance(gating, dict) and "image_size" not in gating:
        gating["image_size"] = None  # saved before FoAR's RGB branch existed: a classifier on forces alone
    return config_io.from_dict(PolicyConfig, values)


def build_policy_config(config: TrainConfig, with_pretrained: bool = True) -> PolicyConfig:
    """The model of the run: the variant, its overrides, the optimiser's learning rates and the pretrained encoder."""
    m = config.model
    base = policy_config(m.variant, m.size)
    cfg = policy_config_from_dict(_merge(dataclasses.asdict(base), m.overrides, "")) if m.overrides else base
    pretrained = m.tactile_pretrained if with_pretrained and m.tactile_pretrained != PRETRAIN_AUTO else None
    tactile = dataclasses.replace(cfg.tactile, learning_rate=config.optimizer.tactile_lr, pretrained_path=pretrained)
    cfg = dataclasses.replace(cfg, learning_rate=config.optimizer.lr, tactile=tactile)
    if m.image_encoder_weights is not None or not with_pretrained:
        # A resumed run takes every weight from its checkpoint, the RGB trunk's too.
        weights = m.image_encoder_weights if with_pretrained else None
        cfg = dataclasses.replace(cfg, contact_gating=dataclasses.replace(cfg.contact_gating,
                                                                          image_encoder_weights=weights))
    if m.net_force_scale_newton is not None:
        cfg = dataclasses.replace(cfg, net_force_scale_newton=float(m.net_force_scale_newton))
    return cfg


def build_data_config(config: TrainConfig, model: PolicyConfig) -> DataConfig:
    data = config.data.config
    if config.data.workspace is not None:
        data = data.with_workspace(config.data.workspace)
    fields = {f.name: getattr(data, f.name) for f in dataclasses.fields(DataConfig)}
    for name in MODEL_DERIVED_DATA_FIELDS:
        fields.pop(name)
    return DataConfig.matching(model, **fields)
