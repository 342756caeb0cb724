"""The training loop: AdamW with the model's parameter groups, warmup + cosine, gradient clipping, a NaN guard, EMA,
keyed randomness, exact resume, DDP under torchrun (see the package docstring)."""

from __future__ import annotations

import contextlib
import dataclasses
import json
import math
import re
import time
import warnings
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import torch
from torch import nn
from torch.nn.parallel import DistributedDataParallel
from torch.utils.data import DataLoader

from policy.config import PolicyConfig
from policy.data_config import DataConfig
from policy.models import EMA, AdapTacPolicy
from policy.models.batch import to_device
from policy.training import checkpoint as ckpt
from policy.training.batches import model_batch, split_batch
from policy.training.config import (
    PRETRAIN_AUTO,
    UNTRAINED_TACTILE_MAX_LR,
    TrainConfig,
    build_data_config,
    build_policy_config,
    config_to_dict,
    policy_config_from_dict,
)
from policy.training.distributed import DistContext
from policy.training.metrics import MetricsLog
from policy.training.sampling import KeyedDataset, ResumableDistributedSampler
from policy.training.schedule import warmup_cosine_scheduler
from policy.training.seeding import rng_state, seed_everything, set_rng_state, step_seed

CHECKPOINT_DIR = "checkpoints"


class TrainingDiverged(RuntimeError):
    """The loss or the gradients were non-finite for too many consecutive steps."""


@dataclass
class TrainResult:
    steps: int
    skipped_steps: int
    seconds: float
    output_dir: Path
    checkpoint: Path | None
    last_row: dict


class LossModule(nn.Module):
    """The policy's loss as a module forward, so DistributedDataParallel sees (and synchronises) it."""

    def __init__(self, policy: AdapTacPolicy):
        super().__init__()
        self.policy = policy

    def forward(self, batch: dict, force_loss_scale: float):
        return self.policy.compute_loss(batch, force_loss_scale=force_loss_scale)


def build_dataset(config: TrainConfig, data_config: DataConfig, ctx: DistContext, log: Callable[[str], None]):
    """The PolicyDataset of the run. Under DDP rank 0 extracts missing episodes into the cache first; the other
    ranks then open the cache (no two processes write one cache file)."""
    from policy.data import PolicyDataset

    def make():
        return PolicyDataset(
            config.data.episode_source(),
            config.data.cache_dir,
            data_config,
            train=True,
            seed=config.seed,
            build_workers=config.data.build_workers,
        )

    dataset = make() if ctx.is_main else None
    ctx.barrier()
    if dataset is None:
        dataset = make()
    report = dataset.report
    log(
        f"dataset: {len(dataset)} samples from {len(dataset.episodes)} episodes ({len(report.built)} extracted, "
        f"{len(report.reused)} from cache, {len(report.skipped)} skipped) in {report.seconds:.1f} s"
    )
    return dataset


class Trainer:
    """``Trainer(config).run()``. ``dataset`` replaces the one the config names (any map-style dataset whose samples
    follow ``policy.data``'s layout and that has ``normalizer``, ``stats`` and ``hand_side``)."""

    def __init__(
        self,
        config: TrainConfig,
        *,
        dataset=None,
        resume: str | Path | None = None,
        ctx: DistContext | None = None,
        quiet: bool = False,
    ):
        self.config = config
        self.ctx = ctx or DistContext.from_env(config.device)
        self.quiet = quiet
        self.output_dir = Path(config.output_dir)
        self.checkpoint_dir = self.output_dir / CHECKPOINT_DIR
        if config.deterministic:
            torch.use_deterministic_algorithms(True)
        resume_state = ckpt.load_checkpoint(resume) if resume is not None else None

        seed_everything(config.seed)  # identical initial weights on every rank
        self.policy_config: PolicyConfig = build_policy_config(config, with_pretrained=resume_state is None)
        self.data_config = build_data_config(config, self.policy_config)
        self.dataset = dataset if dataset is not None else build_dataset(config, self.data_config, self.ctx, self.log)
        for attribute in ("normalizer", "stats", "hand_side"):
            if not hasattr(self.dataset, attribute):
                raise TypeError(f"the training dataset must have a {attribute!r} attribute (as PolicyDataset has)")
        self.policy_config = self._from_data(self.policy_config, resume_state)
        self.data_config = build_data_config(config, self.policy_config)
        if resume_state is None and config.model.tactile_pretrained == PRETRAIN_AUTO and self.policy_config.uses_tactile:
            self.policy_config = self._pretrain_tactile(self.policy_config)
        self._warn_if_tactile_untrained()
        if resume_state is None:
            self._warn_if_image_encoder_untrained()

        w, b = self.ctx.world_size, config.batch_size
        self.global_batch = w * b
        self.sampler = ResumableDistributedSampler(
            KeyedDataset(self.dataset, config.seed), num_replicas=w, rank=self.ctx.rank, seed=config.seed
        )
        self.steps_per_epoch = self.sampler.num_samples // b
        if self.steps_per_epoch == 0:
            raise ValueError(
                f"the dataset has {len(self.dataset)} samples, fewer than one global batch of {self.global_batch} "
                f"({w} rank(s) x batch_size {b}); lower batch_size or add episodes"
            )
        self.total_steps = config.steps if config.steps is not None else config.epochs * self.steps_per_epoch
        self.loader = self._loader()

        self.policy = AdapTacPolicy(self.policy_config).to(self.ctx.device)
        self.loss_module: nn.Module = LossModule(self.policy)
        self.ddp: DistributedDataParallel | None = None
        if self.ctx.distributed:
            device_ids = [self.ctx.device.index] if self.ctx.device.type == "cuda" else None
            self.ddp = DistributedDataParallel(
                self.loss_module, device_ids=device_ids, find_unused_parameters=config.find_unused_parameters
            )
            self.loss_module = self.ddp
        opt = config.optimizer
        self.optimizer = torch.optim.AdamW(
            self.policy.optimizer_param_groups(), betas=tuple(opt.betas), weight_decay=opt.weight_decay, eps=opt.eps
        )
        self.scheduler = warmup_cosine_scheduler(
            self.optimizer, config.schedule.warmup_steps, self.total_steps, config.schedule.min_lr_ratio
        )
        self.ema = EMA(self.policy, config.ema) if config.ema_enabled else None
        self.params = [p for p in self.policy.parameters() if p.requires_grad]

        self.step = 0
        self.epoch = 0
        self.batch_in_epoch = 0
        self.skipped_steps = 0
        self.consecutive_skips = 0
        if resume_state is not None:
            self._restore(resume_state)
        self.metrics = MetricsLog(self.output_dir, resume_step=self.step if resume_state is not None else None) \
            if self.ctx.is_main else None

    # ------------------------------------------------------------------------------------------------ setup
    def log(self, message: str) -> None:
        if self.ctx.is_main and not self.quiet:
            print(message, flush=True)

    def _loader(self) -> DataLoader:
        from policy.data import collate

        workers = self.config.data.num_workers
        return DataLoader(
            self.sampler.dataset,
            batch_size=self.config.batch_size,
            sampler=self.sampler,
            num_workers=workers,
            collate_fn=collate,
            drop_last=True,
            pin_memory=self.ctx.device.type == "cuda",
            persistent_workers=workers > 0,
            # Its own generator: creating an iterator must not consume the global RNG (exact resume).
            generator=torch.Generator().manual_seed(self.config.seed),
        )

    # --------------------------------------------------------------------------------------- from the data
    def _from_data(self, cfg: PolicyConfig, resume_state: dict | None) -> PolicyConfig:
        """The force scale (and FoAR's contact threshold) the data call for, or the resumed run's."""
        from policy.data.forces import force_scale_from_data

        if resume_state is not None:
            saved = policy_config_from_dict(resume_state["policy_config"])
            return dataclasses.replace(cfg, net_force_scale_newton=saved.net_force_scale_newton,
                                       contact_gating=dataclasses.replace(
                                           cfg.contact_gating,
                                           force_threshold_newton=saved.contact_gating.force_threshold_newton))
        stats = self.dataset.stats
        largest = float(stats.get("net_force_max_newton", 0.0))
        clip = cfg.force_head.diffusion.clip_sample_range
        if self.config.model.net_force_scale_newton is None:
            cfg = dataclasses.replace(cfg, net_force_scale_newton=force_scale_from_data(largest, clip))
            self.log(f"net forces: largest {largest:.2f} N in the data -> scale {cfg.net_force_scale_newton:.2f} N "
                     f"per unit (the force head's range +-{clip:g} covers +-{clip * cfg.net_force_scale_newton:.1f} N)")
        elif largest > clip * cfg.net_force_scale_newton:
            message = (f"the data hold net forces up to {largest:.1f} N but model.net_force_scale_newton "
                       f"{cfg.net_force_scale_newton:g} N with the force head's clip range +-{clip:g} covers only "
                       f"+-{clip * cfg.net_force_scale_newton:.1f} N: predicted forces saturate during contact; "
                       "set model.net_force_scale_newton: null to take the scale from the data")
            warnings.warn(message, stacklevel=2)
            self.log(f"WARNING: {message}")
        gating = cfg.contact_gating
        if cfg.fusion == "contact_gating" and gating.force_threshold_newton is None:
            threshold = float(stats.get("contact_threshold_newton", float("nan")))
            if not math.isfinite(threshold):
                raise ValueError("FoAR needs a contact threshold and the data hold no force spread to choose one "
                                 "from (no contact recorded?); set model.overrides.contact_gating."
                                 "force_threshold_newton for the task")
            cfg = dataclasses.replace(cfg, contact_gating=dataclasses.replace(gating, force_threshold_newton=threshold))
            self.log(f"FoAR contact threshold from the data: {threshold:.2f} N (net-force magnitude)")
        return cfg

    def _pretrain_tactile(self, cfg: PolicyConfig) -> PolicyConfig:
        """model.tactile_pretrained: auto: the 3DTacDex pretraining step on every episode of the dataset (reused
        when this run's output folder already holds one made with the same settings)."""
        from policy.pretrain_tactile import PretrainConfig, pretrain

        section, data = self.config.tactile_pretraining, self.config.data
        out = self.output_dir / "tactile" / "encoder.pt"
        pre = PretrainConfig(episodes=list(data.episodes), dataset_root=data.dataset_root, cache_dir=data.cache_dir,
                             data=self.data_config, model_size=self.config.model.size, steps=section.steps,
                             batch_size=section.batch_size, eval_every=section.eval_every, seed=self.config.seed,
                             device=str(self.ctx.device), out=str(out), label=section.label)
        report = out.with_suffix(out.suffix + ".json")
        wanted = json.loads(json.dumps(dataclasses.asdict(pre)))
        if self.ctx.is_main:
            previous = json.loads(report.read_text()).get("config") if report.is_file() and out.is_file() else None
            if previous == wanted:
                self.log(f"tactile pretraining: reusing {out}")
            else:
                self.log(f"tactile pretraining ({section.steps} steps) on every episode of the dataset -> {out}")
                pretrain(pre, log=self.log if not self.quiet else (lambda *_: None))
        self.ctx.barrier()
        return dataclasses.replace(cfg, tactile=dataclasses.replace(cfg.tactile, pretrained_path=str(out)))

    def _warn_if_tactile_untrained(self) -> None:
        cfg = self.policy_config
        if not cfg.uses_tactile or cfg.tactile.pretrained_path or self.config.model.tactile_pretrained:
            return
        if cfg.tactile.learning_rate < UNTRAINED_TACTILE_MAX_LR:
            message = (f"the tactile encoder is random (model.tactile_pretrained: null) and trains at "
                       f"optimizer.tactile_lr {cfg.tactile.learning_rate:g}, AdapTac's rate for fine-tuning a "
                       "PRETRAINED encoder: it stays nearly random and the tactile input is close to noise. Set "
                       "model.tactile_pretrained: auto (pretrain on the dataset first) or raise optimizer.tactile_lr")
            warnings.warn(message, stacklevel=2)
            self.log("WARNING: " + message)

    def _warn_if_image_encoder_untrained(self) -> None:
        """FoAR's RGB ResNet18 starts from ImageNet weights; a run without them is not FoAR as published."""
        from policy.models.image import TORCHVISION_WEIGHTS_FILE, TORCHVISION_WEIGHTS_URL

        cfg = self.policy_config
        if cfg.classifier_image_size is None or cfg.contact_gating.image_encoder_weights:
            return
        message = (f"FoAR's contact classifier uses an ImageNet-pretrained ResNet18 on the RGB image; this run starts "
                   f"that RGB branch from RANDOM weights. Set model.image_encoder_weights to torchvision's resnet18 "
                   f"IMAGENET1K_V1 state dict, {TORCHVISION_WEIGHTS_FILE} ({TORCHVISION_WEIGHTS_URL}), to train "
                   f"FoAR as published")
        warnings.warn(message, stacklevel=2)
        self.log("WARNING: " + message)

    def _restore(self, state: dict) -> None:
        # Pretrained-weight files only initialise a fresh run; a resumed one takes every weight from its checkpoint.
        built = dataclasses.asdict(dataclasses.replace(
            self.policy_config, tactile=dataclasses.replace(self.policy_config.tactile, pretrained_path=None)))
        saved = dataclasses.asdict(policy_config_from_dict(state["policy_config"]))
        saved["tactile"]["pretrained_path"] = None
        for values in (built, saved):
            values["contact_gating"]["image_encoder_weights"] = None
        if built != saved:
            raise ckpt.CheckpointError(
                f"{state['path']} holds a different model than this config builds; resume with the config it was "
                "trained with (it is stored in the checkpoint's train_config)"
            )
        if state.get("global_batch") != self.global_batch:
            raise ckpt.CheckpointError(
                f"{state['path']} was trained with a global batch of {state.get('global_batch')}, this run has "
                f"{self.global_batch}; keep world size x batch_size equal when resuming"
            )
        self.policy.load_state_dict(state["model"])
        self.optimizer.load_state_dict(state["optimizer"])
        self.scheduler.load_state_dict(state["scheduler"])
        # A longer run (more steps than the checkpoint's) stretches the cosine over the new total.
        self.scheduler.lr_lambdas[0].total_steps = self.total_steps
        if self.ema is not None:
            if state.get("ema") is None:
                raise ckpt.CheckpointError(f"{state['path']} has no EMA state; set ema_enabled: false to resume it")
            self.ema.load_state_dict(state["ema"])
        self.step, self.epoch, self.batch_in_epoch = state["step"], state["epoch"], state["batch_in_epoch"]
        self.skipped_steps = state.get("skipped_steps", 0)
        self.consecutive_skips = state.get("consecutive_skips", 0)
        set_rng_state(state["rng"])
        self.log(f"resumed {state['path']} at step {self.step} (epoch {self.epoch}, batch {self.batch_in_epoch})")

    # ------------------------------------------------------------------------------------------- checkpoints
    def checkpoint_state(self) -> dict:
        ema_model = self.ema.module.state_dict() if self.ema is not None else self.policy.state_dict()
        return {
            "step": self.step,
            "epoch": self.epoch,
            "batch_in_epoch": self.batch_in_epoch,
            "total_steps": self.total_steps,
            "model": self.policy.state_dict(),
            "ema_model": ema_model,
            "ema": self.ema.state_dict() if self.ema is not None else None,
            "optimizer": self.optimizer.state_dict(),
            "scheduler": self.scheduler.state_dict(),
            "rng": rng_state(),
            "sampler": {"seed": self.sampler.seed, "epoch": self.epoch, "samples_consumed": self.batch_in_epoch
                        * self.config.batch_size, "world_size": self.ctx.world_size},
            "skipped_steps": self.skipped_steps,
            "consecutive_skips": self.consecutive_skips,
            "global_batch": self.global_batch,
            "world_size": self.ctx.world_size,
            "normalizer": self.dataset.normalizer.state_dict(),
            "dataset_stats": dict(self.dataset.stats),
            "hand_side": self.dataset.hand_side,
            "train_config": config_to_dict(self.config),
            "policy_config": dataclasses.asdict(self.policy_config),
            "data_config": dataclasses.asdict(self.data_config),
            "torch_version": str(torch.__version__),
        }

    def save(self) -> Path | None:
        path = None
        if self.ctx.is_main:
            path = ckpt.save_checkpoint(self.checkpoint_state(), self.checkpoint_dir, self.step,
                                        self.config.keep_checkpoints)
        self.ctx.barrier()
        return path

    # ------------------------------------------------------------------------------------------------- steps
    def train_step(self, batch: dict) -> dict:
        cfg, ctx = self.config, self.ctx
        started = time.perf_counter()
        self.loss_module.train()
        parts = split_batch(to_device(model_batch(batch), ctx.device), cfg.grad_accum_steps)
        scale = cfg.force_loss_schedule.weight(self.step / self.total_steps)
        self.optimizer.zero_grad(set_to_none=True)
        sums: dict[str, torch.Tensor] = {}
        nonfinite = torch.zeros((), device=ctx.device)
        for m, micro in enumerate(parts):
            # Every random draw of this micro-batch (diffusion noise and steps, dropout) is keyed by its position
            # in the global batch, so the split over ranks / micro-batches does not change the step.
            torch.manual_seed(step_seed(cfg.seed, self.step, m * ctx.world_size + ctx.rank))
            last = m == len(parts) - 1
            sync = contextlib.nullcontext() if (self.ddp is None or last) else self.ddp.no_sync()
            with sync:
                loss, metrics = self.loss_module(micro, scale)
                (loss / len(parts)).backward()
            nonfinite = nonfinite + (~torch.isfinite(loss.detach())).float()
            for key, value in metrics.items():
                sums[key] = sums.get(key, 0.0) + value.detach().float()
        keys = sorted(sums)
        reduced = ctx.all_reduce_sum(torch.stack([sums[k] for k in keys] + [nonfinite]))
        shards = len(parts) * ctx.world_size
        values = {k: float(v) / shards for k, v in zip(keys, reduced[:-1].tolist())}
        grads = [p.grad for p in self.params if p.grad is not None]
        grad_norm = float(torch.nn.utils.get_total_norm(grads)) if grads else 0.0
        finite = reduced[-1].item() == 0 and math.isfinite(grad_norm)
        if finite:
            if cfg.grad_clip_value is not None:
                torch.nn.utils.clip_grad_value_(self.params, cfg.grad_clip_value)
            if cfg.grad_clip_norm is not None:
                torch.nn.utils.clip_grad_norm_(self.params, cfg.grad_clip_norm)
            self.optimizer.step()
            if self.ema is not None:
                self.ema.update(self.policy)
            self.consecutive_skips = 0
        else:
            # Skipped on every rank alike: the loss flags and the gradients were reduced across ranks.
            self.optimizer.zero_grad(set_to_none=True)
            self.skipped_steps += 1
            self.consecutive_skips += 1
        lr = self.optimizer.param_groups[0]["lr"]
        with warnings.catch_warnings():  # a skipped first step steps the schedule without an optimizer step
            warnings.filterwarnings("ignore", message=re.escape("Detected call of `lr_scheduler.step()` before"))
            self.scheduler.step()
        if ctx.device.type == "cuda":
            torch.cuda.synchronize(ctx.device)
        return {
            "lr": lr,
            **values,
            "force_loss_scale": scale,
            "grad_norm": grad_norm,
            "finite": finite,
            "skipped_steps": self.skipped_steps,
            "step_time_s": time.perf_counter() - started,
        }

    # --------------------------------------------------------------------------------------------------- run
    def run(self, until_step: int | None = None) -> TrainResult:
        """Train to the configured total (or stop after ``until_step``, e.g. a time-sliced cluster job; a later
        ``--resume`` continues exactly). The final step of a run always checkpoints."""
        cfg = self.config
        stop_at = self.total_steps if until_step is None else min(until_step, self.total_steps)
        started = time.perf_counter()
        self.log(
            f"training {self.policy_config.name} ({cfg.model.size}) on {self.ctx.device} x{self.ctx.world_size}: "
            f"{self.total_steps} steps, global batch {self.global_batch} "
            f"({self.ctx.world_size} x {cfg.batch_size}), {self.steps_per_epoch} steps/epoch, "
            f"{sum(p.numel() for p in self.params) / 1e6:.2f} M parameters"
        )
        row: dict = {}
        path = None
        while self.step < stop_at:
            if self.batch_in_epoch >= self.steps_per_epoch:
                self.epoch, self.batch_in_epoch = self.epoch + 1, 0
            self.sampler.set_position(self.epoch, self.batch_in_epoch * cfg.batch_size)
            waited = time.perf_counter()
            for batch in self.loader:
                data_time = time.perf_counter() - waited
                result = self.train_step(batch)
                self.step += 1
                self.batch_in_epoch += 1
                if self.consecutive_skips >= cfg.nan_guard_max_consecutive:
                    raise TrainingDiverged(
                        f"the loss or gradients were non-finite for {self.consecutive_skips} consecutive steps (up "
                        f"to step {self.step}); lower optimizer.lr, check the data for NaN/inf, or resume from "
                        f"{self.checkpoint_dir / ckpt.LAST_NAME}"
                    )
                if self.step % cfg.log_every == 0 or self.step == self.total_steps:
                    row = {"step": self.step, "epoch": self.epoch, **result, "data_time_s": data_time,
                           "samples_per_s": self.global_batch / max(1e-9, result["step_time_s"] + data_time)}
                    self._log_row(row)
                if self.step % cfg.checkpoint_every == 0 or self.step == stop_at:
                    path = self.save()
                if self.metrics is not None and (self.step % cfg.plot_every == 0 or self.step == stop_at):
                    self.metrics.plot(f"{self.policy_config.name} ({cfg.model.size})")
                if self.step >= stop_at:
                    break
                waited = time.perf_counter()
        seconds = time.perf_counter() - started
        if self.ctx.is_main:
            summary = {"steps": self.step, "skipped_steps": self.skipped_steps, "seconds": seconds,
                       "global_batch": self.global_batch, "world_size": self.ctx.world_size, "last": row,
                       "checkpoint": str(self.checkpoint_dir / ckpt.LAST_NAME)}
            (self.output_dir / "summary.json").write_text(json.dumps(summary, indent=1))
        self.log(f"done: {self.step} steps in {seconds:.1f} s; checkpoint {self.checkpoint_dir / ckpt.LAST_NAME}")
        return TrainResult(self.step, self.skipped_steps, seconds, self.output_dir, path, row)

    def _log_row(self, row: dict) -> None:
        if self.metrics is None:
            return
        self.metrics.append(row)
        losses = "  ".join(f"{k} {row[k]:.4f}" for k in ("loss", "action_loss", "force_loss", "contact_loss")
                           if k in row)
        self.log(f"step {row['step']:>7}/{self.total_steps}  {losses}  lr {row['lr']:.2e}  "
                 f"{row['samples_per_s']:.1f} samples/s" + (f"  skipped {row['skipped_steps']}"
                                                            if row["skipped_steps"] else ""))

    def close(self) -> None:
        self.ctx.close()


def train(config: TrainConfig, *, dataset=None, resume=None, quiet: bool = False) -> TrainResult:
    trainer = Trainer(config, dataset=dataset, resume=resume, quiet=quiet)
    try:
        return trainer.run()
    finally:
        trainer.close()
