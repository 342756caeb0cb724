"""Visuo-tactile fusion modules. Each returns (fused condition (B, D), info dict of tensors)."""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn

from policy.config import FORCE_DIM, ContactGatingConfig, FusionConfig
from policy.models.image import IMAGE_FEATURE_DIM, ResNet18Features

VISUAL, TACTILE = 0, 1  # order of the two memory tokens, and of the returned attention weights


def mlp(in_dim: int, out_dim: int) -> nn.Sequential:
    """The paper's g_F / g_pc / g_tac: Linear -> ReLU -> Linear, hidden width = output width."""
    return nn.Sequential(nn.Linear(in_dim, out_dim), nn.ReLU(), nn.Linear(out_dim, out_dim))


class ForceGuidedAttentionFusion(nn.Module):
    """FGAF (paper Sec. III-A/B): query from the guide force, keys/values = [visual token, tactile token].

    Q = g_F(force) W_Q, K = [e_pc, e_tac] W_K, V = [e_pc, e_tac] W_V; alpha = softmax(Q K^T / sqrt(d_k)) per head;
    the head-averaged alpha is (alpha_pc, alpha_tac) and sums to one. ``cfg.variant`` picks the output:

    - ``paper``: f_fuse = alpha_pc V_pc + alpha_tac V_tac (heads concatenated); g_* are MLPs and W_Q/W_K/W_V plain
      matrices. The force reaches the action head only through the weights alpha.
    - ``released``: AdapTac's code: g_* single Linears, the attention output projected (W_o) and placed in a post-norm
      decoder block (residual to the query, LayerNorm, FFN, LayerNorm, dropout).

    The attention is written out rather than taken from nn.MultiheadAttention so that the reported weights are the
    exact softmax even in training (MultiheadAttention returns them after dropout).
    """

    def __init__(self, visual_dim: int, tactile_dim: int, force_dim: int, cfg: FusionConfig):
        super().__init__()
        d = cfg.hidden_dim
        if d % cfg.heads:
            raise ValueError(f"fusion hidden_dim {d} must be divisible by heads {cfg.heads}")
        self.variant = cfg.variant
        self.heads, self.head_dim = cfg.heads, d // cfg.heads
        self.force_dim = force_dim
        paper = cfg.variant == "paper"
        project = mlp if paper else nn.Linear
        self.visual_proj = project(visual_dim, d)  # g_pc
        self.tactile_proj = project(tactile_dim, d)  # g_tac
        self.force_proj = project(force_dim, d)  # g_F
        self.q = nn.Linear(d, d, bias=not paper)  # W_Q
        self.k = nn.Linear(d, d, bias=not paper)  # W_K
        self.v = nn.Linear(d, d, bias=not paper)  # W_V
        if not paper:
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
        per_head = weights[:, :, 0]
        info = {"attention": per_head.mean(dim=1), "attention_per_head": per_head}
        if self.variant == "paper":
            return (weights @ v).reshape(b, -1), info
        attended = (self.attention_dropout(weights) @ v).reshape(b, -1)
        fused = self.norm1(query + self.drop1(self.out(attended)))
        fused = self.norm2(fused + self.drop2(self.ff(fused)))
        return fused, info


class ConcatFusion(nn.Module):
    """3DTacDex-P: [visual, tactile] concatenation."""

    def forward(self, visual: torch.Tensor, tactile: torch.Tensor) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        return torch.cat([visual, tactile], dim=-1), {}


def _mlp_stack(in_dim: int, widths: tuple[int, ...]) -> tuple[nn.Sequential, int]:
    layers: list[nn.Module] = []
    for width in widths:
        layers += [nn.Linear(in_dim, width), nn.ReLU()]
        in_dim = width
    return nn.Sequential(*layers), in_dim


class ContactGatingFusion(nn.Module):
    """FoAR: p = sigmoid(classifier(raw observed signals)); tactile' = p * tactile + (1 - p) * a learned no-contact
    token; condition = [visual, tactile'].

    The classifier is its own network, as FoAR's ``MultimodalResNetBinaryClassifier`` is: FoAR's ImageNet ResNet18 on
    the RGB image (512-D, ``policy.models.image``; ``cfg.image_size`` None leaves it out), an MLP on the observed taxel
    forces (the tactile counterpart of FoAR's MLP on the flattened F/T window) and one on the observed net force,
    concatenated -> Linear -> logit (FoAR: [ResNet 512, F/T MLP 256] -> Linear(768, 1)). It reads no shared encoder,
    so its BCE trains it alone (the ResNet included, as in FoAR); p is not detached in the gating (nor in FoAR), so the
    policy loss reaches it too."""

    def __init__(self, tactile_dim: int, taxel_force_dim: int, cfg: ContactGatingConfig):
        super().__init__()
        self.image_size = cfg.image_size
        self.image_encoder = ResNet18Features(cfg.image_encoder_weights) if cfg.image_size is not None else None
        image_width = IMAGE_FEATURE_DIM if self.image_encoder is not None else 0
        self.taxel_branch, taxel_width = _mlp_stack(taxel_force_dim, cfg.taxel_force_hidden)
        self.force_branch, force_width = _mlp_stack(FORCE_DIM, cfg.net_force_hidden)
        self.head = nn.Linear(image_width + taxel_width + force_width, 1)
        self.no_contact = nn.Parameter(torch.randn(tactile_dim) * 0.02)  # FoAR's flat_embed

    def contact_logit(
        self, taxel_forces: torch.Tensor, net_force: torch.Tensor, image: torch.Tensor | None = None
    ) -> torch.Tensor:
        """taxel_forces (B, 120, 3) as the tactile input holds them, net_force (B, 3) in the model's scale, image
        (B, 3, S, S) uint8 RGB (the RGB branch only) -> (B,)."""
        features = [self.taxel_branch(taxel_forces.flatten(1)), self.force_branch(net_force)]
        if self.image_encoder is not None:
            if image is None:
                raise ValueError("FoAR's classifier has its RGB branch (contact_gating.image_size) but got no image")
            features.insert(0, self.image_encoder(image))
        return self.head(torch.cat(features, dim=-1))[:, 0]

    def forward(
        self, visual: torch.Tensor, tactile: torch.Tensor, taxel_forces: torch.Tensor, net_force: torch.Tensor,
        image: torch.Tensor | None = None,
    ) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        logit = self.contact_logit(taxel_forces, net_force, image)
        p = torch.sigmoid(logit)[:, None]
        gated = p * tactile + (1 - p) * self.no_contact
        return torch.cat([visual, gated], dim=-1), {"contact_logit": logit, "contact_probability": p[:, 0]}

    @staticmethod
    def loss(logit: torch.Tensor, label: torch.Tensor) -> torch.Tensor:
        return F.binary_cross_entropy_with_logits(logit, label.to(logit.dtype))
