"""3DTacDex-style self-supervised pretraining of the tactile GAT on our own episodes' tactile features.

    adaptac-collect pretrain-tactile --episodes a.mcap b.mcap --cache-dir cache --out runs/tactile/encoder.pt
    adaptac-train --config configs/ours.yaml model.tactile_pretrained=runs/tactile/encoder.pt

Frames come from the dataset cache (``policy.data``: canonical (120, 12) taxel features in the camera frame, the
net force, pad poses and raw readings), so no depth is decoded if the policy's cache exists. The objective is
3DTacDex's (``policy.models.tactile.TactilePretrainer``): masked local-force reconstruction + net-force prediction,
with the net force in the policy's input scale (N / net_force_scale). Augmentation (3DTacDex ``aug_type=rotation``):
a random rotation about the camera origin applied to the pad poses (features recomputed with the dataset's feature
code) and to the net force. A held-out split picks the saved encoder: lowest validation net-force error (3DTacDex's
rule: net-force error first).

Output: ``--out`` holds the ``TactileGAT`` state dict (what ``TactileConfig.pretrained_path`` loads);
``<out>.json`` the GAT widths, data, losses and the step kept.
"""

from __future__ import annotations

import dataclasses
import json
import math
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from policy.data_config import WORKSPACE_PRESETS, DataConfig


@dataclass(frozen=True)
class PretrainConfig:
    episodes: list[Any] = field(default_factory=list)  # paths or {path, trim}; or
    dataset_root: str | None = None  # a curated dataset folder
    cache_dir: str = "cache"
    workspace: str | None = None  # preset of policy.data_config.WORKSPACE_PRESETS
    data: DataConfig = field(default_factory=DataConfig)
    model_size: str = "full"  # GAT widths of policy_config(<variant>, size): must match the policy you train
    steps: int = 10_000
    batch_size: int = 512  # 3DTacDex
    learning_rate: float = 1e-3  # 3DTacDex: Adam lr 1e-3, no weight decay, cosine
    weight_decay: float = 0.0
    min_lr: float = 1e-5  # 3DTacDex stops decaying at 1e-5
    mask_rate: float = 0.01
    rotation_augmentation: bool = True
    validation_fraction: float = 0.1
    eval_every: int = 200
    seed: int = 0
    device: str = "auto"
    out: str = "runs/tactile/encoder.pt"
    # Curated datasets: which episodes (None: every label but discard, failures and play included; the objective
    # needs touch, not success).
    label: str | None = None

    def __post_init__(self):
        if bool(self.episodes) == bool(self.dataset_root):
            raise ValueError("set exactly one of episodes and dataset_root")
        if self.workspace is not None and self.workspace not in WORKSPACE_PRESETS:
            raise ValueError(f"workspace {self.workspace!r} is unknown; choose one of {sorted(WORKSPACE_PRESETS)}")
        if self.model_size not in ("full", "tiny"):
            raise ValueError(f"model_size must be 'full' or 'tiny', got {self.model_size!r}")
        if self.steps < 1 or self.batch_size < 1 or self.eval_every < 1:
            raise ValueError("steps, batch_size and eval_every must be at least 1")
        if not 0.0 < self.validation_fraction < 1.0:
            raise ValueError("validation_fraction must lie strictly between 0 and 1")


@dataclass
class TactileFrames:
    """Pretraining frames: pad poses (N, 8, 4, 4) camera frame, readings (N, 8, 15, 3), features (N, 120, 12),
    net force (N, 3) N."""

    pad_poses: np.ndarray
    readings: np.ndarray
    features: np.ndarray
    net_force: np.ndarray

    def __len__(self) -> int:
        return len(self.net_force)

    def subset(self, index: np.ndarray) -> TactileFrames:
        return TactileFrames(self.pad_poses[index], self.readings[index], self.features[index], self.net_force[index])


def load_frames(config: PretrainConfig, log=print) -> TactileFrames:
    """Every frame (inside the trims) with a defined net force, from the dataset cache (built if missing); a curated
    dataset contributes the episodes of ``config.label`` (default: all but the discarded)."""
    from policy.data.cache import ArrayFile
    from policy.data.dataset import DatasetError, prepare_cache, resolve_episodes
    from policy.training.config import DataSection

    data = config.data.with_workspace(config.workspace) if config.workspace else config.data
    source = DataSection(episodes=config.episodes, dataset_root=config.dataset_root).episode_source()
    entries, report = prepare_cache(resolve_episodes(source, label=config.label), config.cache_dir, data)
    parts = {k: [] for k in ("pad_poses", "taxel_forces", "tactile", "net_force")}
    for entry in entries:
        f = ArrayFile(entry.cache_file)
        t = f["time_ns"]
        keep = (t >= entry.window_ns[0]) & (t <= entry.window_ns[1]) & f["force_valid"]
        for key, values in parts.items():
            values.append(np.asarray(f[key][keep]))
    if not entries or sum(len(p) for p in parts["net_force"]) == 0:
        raise DatasetError("the episodes hold no frame with tactile, hand and arm state; nothing to pretrain on")
    frames = TactileFrames(*(np.concatenate(parts[k]) for k in ("pad_poses", "taxel_forces", "tactile", "net_force")))
    log(f"pretraining frames: {len(frames)} from {len(entries)} episodes ({len(report.built)} extracted)")
    return frames


def rotated_batch(frames: TactileFrames, index: np.ndarray, rng: np.random.Generator | None, data: DataConfig):
    """(features (B, 120, 12), net force (B, 3) N) for frames ``index``; rotated about the camera origin by a
    uniformly random rotation each when ``rng`` is given."""
    from scipy.spatial.transform import Rotation

    from policy.data.tactile_features import tactile_features

    if rng is None:
        return frames.features[index], frames.net_force[index]
    rotation = Rotation.random(len(index), random_state=rng).as_matrix()  # (B, 3, 3)
    poses = frames.pad_poses[index].astype(np.float64)
    lift = np.tile(np.eye(4), (len(index), 1, 1))
    lift[:, :3, :3] = rotation
    poses = lift[:, None] @ poses
    features = tactile_features(poses, frames.readings[index], data.taxel_force_scale_newton, data.euler_convention)
    force = np.einsum("bij,bj->bi", rotation, frames.net_force[index].astype(np.float64))
    return features, force.astype(np.float32)


def pretrain(config: PretrainConfig, log=print) -> dict:
    import torch

    from policy.config import TactilePretrainConfig, policy_config
    from policy.models.tactile import TactileGAT, TactilePretrainer

    torch.manual_seed(config.seed)
    rng = np.random.default_rng(config.seed)
    device = torch.device("cuda" if config.device == "auto" and torch.cuda.is_available() else
                          ("cpu" if config.device == "auto" else config.device))
    frames = load_frames(config, log)
    if len(frames) < 2:
        raise ValueError(f"only {len(frames)} tactile frame(s); record more episodes to pretrain on")
    order = rng.permutation(len(frames))
    n_val = max(1, round(config.validation_fraction * len(frames)))
    val, train = frames.subset(order[:n_val]), frames.subset(order[n_val:])
    data = config.data
    force_scale = data.net_force_scale_newton
    tactile_cfg = policy_config("ours", config.model_size).tactile
    encoder = TactileGAT(tactile_cfg)
    model = TactilePretrainer(encoder, TactilePretrainConfig(mask_rate=config.mask_rate,
                                                             learning_rate=config.learning_rate,
                                                             weight_decay=config.weight_decay)).to(device)
    optimizer = torch.optim.Adam(model.parameters(), lr=config.learning_rate, weight_decay=config.weight_decay)
    floor = config.min_lr / config.learning_rate

    def lr_factor(step: int) -> float:
        return max(floor, 0.5 * (1 + math.cos(math.pi * step / config.steps)))

    scheduler = torch.optim.lr_scheduler.LambdaLR(optimizer, lr_factor)

    def to_torch(features, force):
        return (torch.as_tensor(np.ascontiguousarray(features), dtype=torch.float32, device=device),
                torch.as_tensor(np.asarray(force) / force_scale, dtype=torch.float32, device=device))

    val_generator = torch.Generator("cpu")

    @torch.no_grad()
    def evaluate() -> dict:
        model.eval()
        val_generator.manual_seed(config.seed)  # the same masks at every evaluation
        totals = {"reconstruction": 0.0, "net_force": 0.0}
        for start in range(0, len(val), config.batch_size):
            index = np.arange(start, min(start + config.batch_size, len(val)))
            x, y = to_torch(*rotated_batch(val, index, None, data))
            mask = model.sample_mask(len(index), device, val_generator)
            _, parts = model(x, y, mask)
            for k in totals:
                totals[k] += float(parts[k]) * len(index)
        model.train()
        return {k: v / len(val) for k, v in totals.items()}

    initial = evaluate()  # the untrained encoder's validation errors: the reference the report compares with
    history, best = [{"step": 0, **{f"val_{k}": v for k, v in initial.items()}}], None
    best_state = None
    started = time.perf_counter()
    for step in range(1, config.steps + 1):
        index = rng.integers(0, len(train), size=min(config.batch_size, len(train)))
        x, y = to_torch(*rotated_batch(train, index, rng if config.rotation_augmentation else None, data))
        loss, parts = model(x, y)
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()
        scheduler.step()
        if step % config.eval_every == 0 or step == config.steps:
            scores = evaluate()
            row = {"step": step, "train_loss": float(loss), **{f"train_{k}": float(v) for k, v in parts.items()},
                   **{f"val_{k}": v for k, v in scores.items()}, "lr": optimizer.param_groups[0]["lr"]}
            history.append(row)
            key = (scores["net_force"], scores["reconstruction"])
            if best is None or key < best[0]:
                best = (key, step)
                best_state = {k: v.detach().cpu().clone() for k, v in encoder.state_dict().items()}
            log(f"step {step:>6}/{config.steps}  loss {float(loss):.5f}  val net-force {scores['net_force']:.5f}  "
                f"val reconstruction {scores['reconstruction']:.5f}")
    out = Path(config.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    torch.save(best_state, out)
    report = {
        "encoder": str(out),
        "kept_step": best[1],
        "val_net_force": best[0][0],
        "val_reconstruction": best[0][1],
        "initial_val_net_force": initial["net_force"],
        "initial_val_reconstruction": initial["reconstruction"],
        "tactile_config": dataclasses.asdict(tactile_cfg),
        "model_size": config.model_size,
        "frames": {"train": len(train), "validation": len(val)},
        "seconds": time.perf_counter() - started,
        "history": history,
        "config": dataclasses.asdict(config),
    }
    out.with_suffix(out.suffix + ".json").write_text(json.dumps(report, indent=1))
    log(f"saved the encoder of step {best[1]} to {out} (val net-force {best[0][0]:.5f}); use it with "
        f"model.tactile_pretrained={out}")
    return report
