"""Exponential moving average of model weights (Diffusion Policy's schedule) on torch.optim.swa_utils.AveragedModel.

BatchNorm: the sparse encoder normalises with BatchNorm (as RISE). Serving averaged weights with the running
statistics of the live weights mixes two models (Diffusion Policy's note: "EMA destroys performance with
BatchNorm"). Here the running statistics are averaged with the same decay as the weights (``use_buffers``), so the
averaged model's statistics follow its own history; integer buffers (``num_batches_tracked``) are copied. The paper
configs follow RISE / AdapTac's code and train without EMA (``ema_enabled: false``).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn
from torch.optim.swa_utils import AveragedModel


@dataclass(frozen=True)
class EMAConfig:
    power: float = 0.75  # Diffusion Policy's configs
    inv_gamma: float = 1.0
    min_decay: float = 0.0
    max_decay: float = 0.9999
    update_after_step: int = 0


def ema_decay(step: int, cfg: EMAConfig) -> float:
    """decay = 1 - (1 + step / inv_gamma) ** -power, clipped to [min, max]; 0 (copy) during the first steps."""
    step = max(0, step - cfg.update_after_step - 1)
    if step <= 0:
        return 0.0
    value = 1 - (1 + step / cfg.inv_gamma) ** -cfg.power
    return max(cfg.min_decay, min(value, cfg.max_decay))


class EMA:
    """Averaged copy of a model: parameters and floating-point buffers (BatchNorm running statistics) averaged with
    the same decay; integer buffers copied."""

    def __init__(self, model: nn.Module, cfg: EMAConfig = EMAConfig()):
        self.cfg = cfg
        self.averaged = AveragedModel(model, multi_avg_fn=self._average, use_buffers=True)
        self.averaged.requires_grad_(False)

    @property
    def module(self) -> nn.Module:
        """The averaged model (use it for evaluation and checkpoints)."""
        return self.averaged.module

    @property
    def step(self) -> int:
        return int(self.averaged.n_averaged)

    def _average(self, averaged: list[torch.Tensor], current: list[torch.Tensor], num_averaged: torch.Tensor):
        # AveragedModel groups tensors by dtype: a group is all floating point or all integer.
        if not averaged[0].is_floating_point():
            torch._foreach_copy_(averaged, current)
            return
        decay = ema_decay(int(num_averaged), self.cfg)
        torch._foreach_lerp_(averaged, current, 1.0 - decay)

    @torch.no_grad()
    def update(self, model: nn.Module) -> None:
        self.averaged.update_parameters(model)

    def state_dict(self) -> dict:
        return self.averaged.state_dict()

    def load_state_dict(self, state: dict) -> None:
        self.averaged.load_state_dict(state)
