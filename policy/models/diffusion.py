"""Diffusion heads: Diffusion Policy's conditional 1D U-Net (actions), a transformer denoiser (future forces), and
the DDIM training/sampling wrapper around diffusers' scheduler."""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from diffusers import DDIMScheduler
from torch import nn

from policy.config import ActionHeadConfig, DiffusionConfig, ForceHeadConfig
from policy.sparse import fast_ops


class SinusoidalPosEmb(nn.Module):
    """Diffusion-step embedding: [sin(t w_i), cos(t w_i)], w_i log-spaced from 1 to 1/10000."""

    def __init__(self, dim: int):
        super().__init__()
        if dim % 2:
            raise ValueError(f"sinusoidal embedding dim must be even, got {dim}")
        half = dim // 2
        self.register_buffer("freqs", torch.exp(-math.log(10000) * torch.arange(half) / (half - 1)), persistent=False)

    def forward(self, t: torch.Tensor, dtype: torch.dtype = torch.float32) -> torch.Tensor:
        # Angles reach ~100 rad: compute in float32 whatever the model's dtype, then cast.
        angle = t.float()[:, None] * self.freqs.float()[None]
        return torch.cat([angle.sin(), angle.cos()], dim=-1).to(dtype)


# ------------------------------------------------------------------------------------------------- 1D U-Net
class Conv1dBlock(nn.Module):
    """Conv1d -> GroupNorm -> Mish."""

    def __init__(self, in_ch: int, out_ch: int, kernel_size: int, groups: int):
        super().__init__()
        self.block = nn.Sequential(
            fast_ops.Conv1d(in_ch, out_ch, kernel_size, padding=kernel_size // 2),
            nn.GroupNorm(groups, out_ch),
            nn.Mish(),
        )

    def forward(self, x):
        if self.training:
            return self.block(x)
        conv, norm, _ = self.block  # the same three modules, called directly (module-call overhead at batch 1)
        return F.mish(F.group_norm(conv(x), norm.num_groups, norm.weight, norm.bias, norm.eps))


class ConditionalResidualBlock1D(nn.Module):
    """Two Conv1dBlocks with FiLM between them (per-channel scale and bias from the condition) + 1x1 residual."""

    def __init__(self, in_ch: int, out_ch: int, cond_dim: int, kernel_size: int, groups: int, predict_scale: bool):
        super().__init__()
        self.block1 = Conv1dBlock(in_ch, out_ch, kernel_size, groups)
        self.block2 = Conv1dBlock(out_ch, out_ch, kernel_size, groups)
        self.predict_scale = predict_scale
        self.out_ch = out_ch
        self.film = nn.Sequential(nn.Mish(), fast_ops.Linear(cond_dim, 2 * out_ch if predict_scale else out_ch))
        self.residual = fast_ops.Conv1d(in_ch, out_ch, 1) if in_ch != out_ch else nn.Identity()

    def forward(self, x: torch.Tensor, film: torch.Tensor) -> torch.Tensor:
        """x (B, C_in, T); film = self.film(condition feature), (B, 2 C_out) or (B, C_out)."""
        out = self.block1(x)
        film = film[..., None]
        if self.predict_scale:
            out = torch.addcmul(film[:, self.out_ch :], film[:, : self.out_ch], out)
        else:
            out = out + film
        return self.block2(out) + self.residual(x)


class ConditionalUnet1D(nn.Module):
    """Diffusion Policy's U-Net over (B, T, D) sequences, globally conditioned via FiLM on [step embedding, cond].

    The FiLM parameters depend only on (step, condition), so sampling computes them for all DDIM steps in one batch
    before the loop (``prepare``): the FiLM weights are read once per inference instead of once per step.
    """

    def __init__(self, input_dim: int, global_cond_dim: int, cfg: ActionHeadConfig):
        super().__init__()
        dsed = cfg.step_embed_dim
        self.step_embedding = SinusoidalPosEmb(dsed)
        self.step_encoder = nn.Sequential(fast_ops.Linear(dsed, 4 * dsed), nn.Mish(), fast_ops.Linear(4 * dsed, dsed))
        cond_dim = dsed + global_cond_dim
        dims = [input_dim, *cfg.down_dims]
        k, g, s = cfg.kernel_size, cfg.groups, cfg.film_predicts_scale

        def block(i, o):
            return ConditionalResidualBlock1D(i, o, cond_dim, k, g, s)

        levels = list(zip(dims[:-1], dims[1:]))
        self.down = nn.ModuleList()
        for index, (i, o) in enumerate(levels):
            last = index == len(levels) - 1
            self.down.append(
                nn.ModuleList([block(i, o), block(o, o), nn.Identity() if last else fast_ops.Conv1d(o, o, 3, 2, 1)])
            )
        mid = dims[-1]
        self.mid = nn.ModuleList([block(mid, mid), block(mid, mid)])
        self.up = nn.ModuleList()
        # Every up level upsamples: together they undo the len(levels) - 1 downsamplings.
        for i, o in reversed(levels[1:]):
            self.up.append(nn.ModuleList([block(2 * o, i), block(i, i), fast_ops.ConvTranspose1d(i, i, 4, 2, 1)]))
        width = cfg.down_dims[0]
        self.final = nn.Sequential(Conv1dBlock(width, width, k, g), fast_ops.Conv1d(width, input_dim, 1))
        self.blocks = [m for m in self.modules() if isinstance(m, ConditionalResidualBlock1D)]

    def films(self, timestep: torch.Tensor, cond: torch.Tensor) -> list[torch.Tensor]:
        """FiLM outputs of every residual block (module order) for rows (timestep (N,), cond (N, D))."""
        feature = torch.cat([self.step_encoder(self.step_embedding(timestep, cond.dtype)), cond], dim=-1)
        return [block.film(feature) for block in self.blocks]

    def prepare(self, cond: torch.Tensor, timesteps: torch.Tensor) -> list[list[torch.Tensor]]:
        """Per sampling step i, the FiLM outputs for the batch: all steps in one batched pass."""
        b, steps = cond.shape[0], timesteps.shape[0]
        films = self.films(timesteps.repeat_interleave(b), cond.repeat(steps, 1))
        return [[f[i * b : (i + 1) * b] for f in films] for i in range(steps)]

    def denoise(self, sample: torch.Tensor, films: list[torch.Tensor]) -> torch.Tensor:
        x = sample.transpose(1, 2)
        film = iter(films)
        skips = []
        for res1, res2, downsample in self.down:
            x = res2(res1(x, next(film)), next(film))
            skips.append(x)
            x = downsample(x)
        for res in self.mid:
            x = res(x, next(film))
        for res1, res2, upsample in self.up:
            x = torch.cat([x, skips.pop()], dim=1)
            x = upsample(res2(res1(x, next(film)), next(film)))
        return self.final(x).transpose(1, 2)

    def forward(self, sample: torch.Tensor, timestep: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
        """sample (B, T, D), timestep (B,), cond (B, global_cond_dim) -> (B, T, D)."""
        return self.denoise(sample, self.films(timestep, cond))


# ------------------------------------------------------------------------------------ transformer denoiser
class _PreNormDecoderLayer(nn.Module):
    """nn.TransformerDecoderLayer(norm_first=True, activation=gelu) written out so that sampling can compute the
    cross-attention keys/values of the memory for every DDIM step up front."""

    def __init__(self, d: int, heads: int, dropout: float):
        super().__init__()
        self.heads = heads
        self.qkv = fast_ops.Linear(d, 3 * d)
        self.self_out = fast_ops.Linear(d, d)
        self.cross_q = fast_ops.Linear(d, d)
        self.cross_kv = fast_ops.Linear(d, 2 * d)
        self.cross_out = fast_ops.Linear(d, d)
        self.ff = nn.Sequential(fast_ops.Linear(d, 4 * d), nn.GELU(), nn.Dropout(dropout), fast_ops.Linear(4 * d, d))
        self.norm1, self.norm2, self.norm3 = nn.LayerNorm(d), nn.LayerNorm(d), nn.LayerNorm(d)
        self.drop1, self.drop2, self.drop3 = nn.Dropout(dropout), nn.Dropout(dropout), nn.Dropout(dropout)
        self.dropout = dropout

    def _split(self, x: torch.Tensor) -> torch.Tensor:
        b, n, d = x.shape
        return x.view(b, n, self.heads, d // self.heads).transpose(1, 2)

    def memory_kv(self, memory: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        k, v = self.cross_kv(memory).chunk(2, dim=-1)
        return self._split(k), self._split(v)

    def _attend(self, q, k, v, mask):
        p = self.dropout if self.training else 0.0
        out = F.scaled_dot_product_attention(q, k, v, attn_mask=mask, dropout_p=p)
        b, h, n, hd = out.shape
        return out.transpose(1, 2).reshape(b, n, h * hd)

    def forward(self, x, memory_kv, self_mask, memory_mask):
        """Masks: boolean (True = may attend) or additive float. In eval the dropouts are skipped (this runs 20
        times per head per control step, where each module call counts)."""
        q, k, v = self.qkv(self.norm1(x)).chunk(3, dim=-1)
        attended = self.self_out(self._attend(self._split(q), self._split(k), self._split(v), self_mask))
        x = x + (self.drop1(attended) if self.training else attended)
        q = self._split(self.cross_q(self.norm2(x)))
        attended = self.cross_out(self._attend(q, *memory_kv, memory_mask))
        x = x + (self.drop2(attended) if self.training else attended)
        if self.training:
            return x + self.drop3(self.ff(self.norm3(x)))
        return x + fast_ops.feed_forward(self.ff, self.norm3(x), "gelu")


def _additive(allowed: torch.Tensor, dtype: torch.dtype) -> torch.Tensor:
    """Boolean "may attend" mask -> 0 / -inf additive mask."""
    return torch.zeros(allowed.shape, dtype=dtype, device=allowed.device).masked_fill_(~allowed, float("-inf"))


class TransformerDenoiser(nn.Module):
    """Diffusion Policy's TransformerForDiffusion: the noisy sequence attends (causally) to a memory of
    [diffusion-step token, observation tokens]; pre-norm decoder layers; sample or epsilon output."""

    def __init__(self, input_dim: int, horizon: int, cond_dim: int, cond_steps: int, cfg: ForceHeadConfig):
        super().__init__()
        d = cfg.embed_dim
        if d % cfg.heads:
            raise ValueError(f"force head embed_dim {d} must be divisible by heads {cfg.heads}")
        self.input_emb = fast_ops.Linear(input_dim, d)
        self.pos_emb = nn.Parameter(torch.zeros(1, horizon, d))
        self.time_emb = SinusoidalPosEmb(d)
        self.cond_emb = fast_ops.Linear(cond_dim, d)
        memory_len = 1 + cond_steps  # [time token, observation tokens]
        self.cond_pos_emb = nn.Parameter(torch.zeros(1, memory_len, d))
        self.drop = nn.Dropout(cfg.embed_dropout)
        self.cond_encoder = nn.Sequential(fast_ops.Linear(d, 4 * d), nn.Mish(), fast_ops.Linear(4 * d, d))
        self.layers = nn.ModuleList(
            _PreNormDecoderLayer(d, cfg.heads, cfg.attention_dropout) for _ in range(cfg.layers)
        )
        self.norm = nn.LayerNorm(d)
        self.head = fast_ops.Linear(d, input_dim)
        if cfg.causal:
            # Boolean masks mark allowed pairs (scaled_dot_product_attention's convention).
            self_mask = torch.tril(torch.ones(horizon, horizon, dtype=torch.bool))
            t, s = torch.meshgrid(torch.arange(horizon), torch.arange(memory_len), indexing="ij")
            # Output step t may read the time token and observations up to step t (Diffusion Policy's memory mask).
            memory_mask = t >= (s - 1)
        else:
            self_mask = memory_mask = None
        self.register_buffer("self_mask", self_mask, persistent=False)
        self.register_buffer("memory_mask", memory_mask, persistent=False)
        self.horizon = horizon
        nn.init.normal_(self.pos_emb, std=0.02)
        nn.init.normal_(self.cond_pos_emb, std=0.02)

    def memory(self, timestep: torch.Tensor, cond: torch.Tensor) -> list[tuple[torch.Tensor, torch.Tensor]]:
        """Per layer, the cross-attention (keys, values) of [time token, cond tokens] for rows (N,) / (N, To, D)."""
        time_token = self.time_emb(timestep, cond.dtype)[:, None]
        memory = torch.cat([time_token, self.cond_emb(cond)], dim=1)
        memory = self.cond_encoder(self.drop(memory + self.cond_pos_emb))
        return [layer.memory_kv(memory) for layer in self.layers]

    def prepare(self, cond: torch.Tensor, timesteps: torch.Tensor) -> list[list[tuple[torch.Tensor, torch.Tensor]]]:
        b, steps = cond.shape[0], timesteps.shape[0]
        kv = self.memory(timesteps.repeat_interleave(b), cond.repeat(steps, 1, 1))
        return [[(k[i * b : (i + 1) * b], v[i * b : (i + 1) * b]) for k, v in kv] for i in range(steps)]

    def denoise(self, sample: torch.Tensor, memory_kv: list[tuple[torch.Tensor, torch.Tensor]]) -> torch.Tensor:
        n = sample.shape[1]
        # Additive float masks, built once per call: boolean masks make every attention call convert them.
        self_mask = None if self.self_mask is None else _additive(self.self_mask[:n, :n], sample.dtype)
        memory_mask = None if self.memory_mask is None else _additive(self.memory_mask[:n], sample.dtype)
        x = self.drop(self.input_emb(sample) + self.pos_emb[:, :n])
        for layer, kv in zip(self.layers, memory_kv):
            x = layer(x, kv, self_mask, memory_mask)
        return self.head(self.norm(x))

    def forward(self, sample: torch.Tensor, timestep: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
        """sample (B, T, D), timestep (B,), cond (B, To, cond_dim) -> (B, T, D)."""
        return self.denoise(sample, self.memory(timestep, cond))


# --------------------------------------------------------------------------------------------- DDIM wrapper
def make_scheduler(cfg: DiffusionConfig) -> DDIMScheduler:
    return DDIMScheduler(
        num_train_timesteps=cfg.train_timesteps,
        beta_start=cfg.beta_start,
        beta_end=cfg.beta_end,
        beta_schedule=cfg.beta_schedule,
        clip_sample=cfg.clip_sample,
        clip_sample_range=cfg.clip_sample_range,
        set_alpha_to_one=cfg.set_alpha_to_one,
        steps_offset=cfg.steps_offset,
        prediction_type=cfg.prediction_type,
    )


class DiffusionHead(nn.Module):
    """DDPM training loss and DDIM sampling of (B, horizon, dim) sequences with a conditional denoiser.

    ``generator`` arguments must live on the model's device. Sampling sets the shared scheduler's timesteps, so one
    head must not sample from two threads at once."""

    def __init__(self, denoiser: nn.Module, horizon: int, dim: int, cfg: DiffusionConfig):
        super().__init__()
        self.denoiser = denoiser
        self.horizon, self.dim = horizon, dim
        self.cfg = cfg
        self.scheduler = make_scheduler(cfg)
        alphas = self.scheduler.alphas_cumprod.to(torch.float32)
        self.register_buffer("alphas_cumprod", alphas, persistent=False)

    def loss(
        self,
        target: torch.Tensor,
        cond: torch.Tensor,
        generator: torch.Generator | None = None,
        is_pad: torch.Tensor | None = None,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Denoising MSE at a random step over the frames that are not padding (``is_pad`` (B, T), True = a frame
        past the episode end or without a valid value: it contributes nothing); also returns the one-step clean-sample
        estimate x0 (B, T, D)."""
        if target.shape[1:] != (self.horizon, self.dim):
            raise ValueError(f"diffusion target must be (B, {self.horizon}, {self.dim}); got {tuple(target.shape)}")
        b = target.shape[0]
        noise = torch.randn(target.shape, device=target.device, dtype=target.dtype, generator=generator)
        t = torch.randint(0, self.cfg.train_timesteps, (b,), device=target.device, generator=generator)
        abar = self.alphas_cumprod[t].to(target.dtype)[:, None, None]
        noisy = abar.sqrt() * target + (1 - abar).sqrt() * noise
        pred = self.denoiser(noisy, t, cond)
        if self.cfg.prediction_type == "epsilon":
            error = (pred - noise) ** 2
            x0 = (noisy - (1 - abar).sqrt() * pred) / abar.sqrt()
        else:
            error = (pred - target) ** 2
            x0 = pred
        if is_pad is None:
            return error.mean(), x0
        if tuple(is_pad.shape) != (b, self.horizon):
            raise ValueError(f"padding flags must be ({b}, {self.horizon}); got {tuple(is_pad.shape)}")
        real = (~is_pad.bool()).to(error.dtype)[..., None]
        # Mean over the real frames' values; a batch without any real frame contributes zero (not NaN).
        return (error * real).sum() / (real.sum() * self.dim).clamp_min(1.0), x0

    @torch.no_grad()
    def sample(
        self,
        cond: torch.Tensor,
        generator: torch.Generator | None = None,
        inference_steps: int | None = None,
    ) -> torch.Tensor:
        """DDIM sampling from Gaussian noise; ``inference_steps`` defaults to the config (20)."""
        b = cond.shape[0]
        steps = self.cfg.inference_steps if inference_steps is None else inference_steps
        scheduler = self.scheduler
        scheduler.set_timesteps(steps, device=cond.device)
        x = torch.randn((b, self.horizon, self.dim), device=cond.device, dtype=cond.dtype, generator=generator)
        # Everything that depends only on (step, condition) is computed for all steps before the loop.
        prepared = self.denoiser.prepare(cond, scheduler.timesteps)
        for t, step_context in zip(scheduler.timesteps, prepared):
            model_output = self.denoiser.denoise(x, step_context)
            x = scheduler.step(model_output, t, x, generator=generator).prev_sample
        return x
