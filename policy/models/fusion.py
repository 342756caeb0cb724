"""Visuo-tactile fusion modules. Each returns (fused condition (B, D), info dict of tensors)."""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn

from policy.config import ContactGatingConfig, FusionConfig

VISUAL, TACTILE = 0, 1  # order of the two memory tokens, and of the returned attention weights


class ForceGuidedAttentionFusion(nn.Module):
    """FGAF (paper Sec. III-A/B): query from the guide force, keys/values = [visual token, tactile token].

    Q = g_F(force) W_Q, K = [e_pc, e_tac] W_K, V = [e_pc, e_tac] W_V; alpha = softmax(Q K^T / sqrt(d_k)) per head;
    the head-averaged alpha is (alpha_pc, alpha_tac) and sums to one. As in the released code the attention output
    sits in a post-norm decoder block (residual to the query, LayerNorm, FFN, LayerNorm); the attention is written
    out rather than taken from nn.MultiheadAttention so that the reported weights are the exact softmax even in
    training (MultiheadAttention returns them after dropout).
    """

    def __init__(self, visual_dim: int, tactile_dim: int, force_dim: int, cfg: FusionConfig):
        super().__init__()
        d = cfg.hidden_dim
        if d % cfg.heads:
            raise ValueError(f"fusion hidden_dim {d} must be divisible by heads {cfg.heads}")
        self.heads, self.head_dim = cfg.heads, d // cfg.heads
        self.force_dim = force_dim
        self.visual_proj = nn.Linear(visual_dim, d)  # g_pc
        self.tactile_proj = nn.Linear(tactile_dim, d)  # g_tac
        self.force_proj = nn.Linear(force_dim, d)  # g_F
        self.q = nn.Linear(d, d)
        self.k = nn.Linear(d, d)
        self.v = nn.Linear(d, d)
        self.out = nn.Linear(d, d)
        self.attention_dropout = nn.Dropout(cfg.dropout)
        self.drop1, self.drop2 = nn.Dropout(cfg.dropout), nn.Dropout(cfg.dropout)
        self.norm1, self.norm2 = nn.LayerNorm(d), nn.LayerNorm(d)
        self.ff = nn.Sequential(
            nn.Linear(d, cfg.feedforward_dim), nn.ReLU(), nn.Dropout(cfg.dropout), nn.Linear(cfg.feedforward_dim, d)
        )

    def forward(
        self, visual: torch.Tensor, tactile: torch.Tensor, guide_force: torch.Tensor
    ) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        """visual (B, Dv), tactile (B, Dt), guide_force (B, force_dim) flattened net forces."""
        if guide_force.shape[-1] != self.force_dim:
            raise ValueError(f"guide force has {guide_force.shape[-1]} values, expected {self.force_dim}")
        b = visual.shape[0]
        query = self.force_proj(guide_force)  # e^F: (B, d)
        memory = torch.stack([self.visual_proj(visual), self.tactile_proj(tactile)], dim=1)  # (B, 2, d)
        q = self.q(query).view(b, self.heads, 1, self.head_dim)
        k = self.k(memory).view(b, 2, self.heads, self.head_dim).transpose(1, 2)
        v = self.v(memory).view(b, 2, self.heads, self.head_dim).transpose(1, 2)
        weights = torch.softmax(q @ k.transpose(-1, -2) / math.sqrt(self.head_dim), dim=-1)  # (B, H, 1, 2)
        attended = (self.attention_dropout(weights) @ v).reshape(b, -1)
        fused = self.norm1(query + self.drop1(self.out(attended)))
        fused = self.norm2(fused + self.drop2(self.ff(fused)))
        per_head = weights[:, :, 0]
        return fused, {"attention": per_head.mean(dim=1), "attention_per_head": per_head}


class ConcatFusion(nn.Module):
    """3DTacDex-P: [visual, tactile] concatenation."""

    def forward(self, visual: torch.Tensor, tactile: torch.Tensor) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        return torch.cat([visual, tactile], dim=-1), {}


class ContactGatingFusion(nn.Module):
    """FoAR: p = sigmoid(classifier(features)); tactile' = p * tactile + (1 - p) * learned no-contact token;
    condition = [visual, tactile']."""

    def __init__(self, visual_dim: int, tactile_dim: int, cfg: ContactGatingConfig):
        super().__init__()
        layers: list[nn.Module] = []
        width = visual_dim + tactile_dim
        for hidden in cfg.classifier_hidden:
            layers += [nn.Linear(width, hidden), nn.ReLU()]
            width = hidden
        layers.append(nn.Linear(width, 1))
        self.classifier = nn.Sequential(*layers)
        self.no_contact = nn.Parameter(torch.randn(tactile_dim) * 0.02)
        self.detach_features = cfg.detach_features

    def forward(self, visual: torch.Tensor, tactile: torch.Tensor) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        features = torch.cat([visual, tactile], dim=-1)
        if self.detach_features:
            features = features.detach()
        logit = self.classifier(features)[:, 0]
        p = torch.sigmoid(logit)[:, None]
        gated = p * tactile + (1 - p) * self.no_contact
        return torch.cat([visual, gated], dim=-1), {"contact_logit": logit, "contact_probability": p[:, 0]}

    @staticmethod
    def loss(logit: torch.Tensor, label: torch.Tensor) -> torch.Tensor:
        return F.binary_cross_entropy_with_logits(logit, label.to(logit.dtype))
