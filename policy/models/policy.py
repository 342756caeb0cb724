"""AdapTacPolicy: one model class for AdapTac, its baselines and its ablations (chosen by PolicyConfig)."""

from __future__ import annotations

from typing import Any, Mapping

import torch
from torch import nn

from policy.config import FORCE_DIM, NUM_TAXELS, TAXEL_FORCE_CHANNELS, PolicyConfig
from policy.models import batch as keys
from policy.models.diffusion import ConditionalUnet1D, DiffusionHead, TransformerDenoiser
from policy.models.fusion import ConcatFusion, ContactGatingFusion, ForceGuidedAttentionFusion
from policy.models.tactile import TactileEncoder
from policy.models.vision import VisualEncoder


class AdapTacPolicy(nn.Module):
    """Point cloud (+ tactile, + net force) -> fused condition -> diffusion action chunk.

    ``compute_loss(batch)`` returns (loss, metrics); ``predict_action(obs)`` returns (action chunk (B, H_a, 25),
    info) with info["attention"] = (B, 2) [visual, tactile] weights (FGAF variants, else None),
    info["predicted_force"] = (B, H, 3) newtons (variants with a force head, else None) and, for FoAR,
    info["contact_probability"] = (B,). Batches follow ``policy.models.batch``; FoAR's carry ``classifier_image``
    (its classifier's RGB branch) and no other variant reads one.

    The guide force (variants whose query holds predicted forces) comes from one function in training and in use,
    ``force_guide``: DDIM sampling of the force head in eval mode (no dropout), clipped to the sampler's range, with no
    gradient. Training does not substitute the one-step x0 estimate of the denoising loss (the released code does):
    during contact that estimate and the clipped sample differ, and the fusion would learn a query it never sees.
    """

    def __init__(self, cfg: PolicyConfig):
        super().__init__()
        self.cfg = cfg
        visual_dim = cfg.vision.readout.hidden_dim
        tactile_dim = cfg.tactile.output_dim
        self.vision = VisualEncoder(cfg.vision)
        self.tactile = TactileEncoder(cfg.tactile) if cfg.uses_tactile else None
        self.fusion: nn.Module | None
        if cfg.fusion == "force_attention":
            self.fusion = ForceGuidedAttentionFusion(
                visual_dim, tactile_dim, FORCE_DIM * cfg.guide_frames, cfg.fusion_attention
            )
        elif cfg.fusion == "concat":
            self.fusion = ConcatFusion()
        elif cfg.fusion == "contact_gating":
            self.fusion = ContactGatingFusion(tactile_dim, NUM_TAXELS * FORCE_DIM, cfg.contact_gating)
        else:
            self.fusion = None
        self.force_head: DiffusionHead | None = None
        if cfg.force_target != "none":
            # The force head reads [visual, tactile] (AdapTac's predictor_feat_type = all).
            denoiser = TransformerDenoiser(
                FORCE_DIM, cfg.force_horizon, visual_dim + tactile_dim, cfg.obs_steps, cfg.force_head
            )
            self.force_head = DiffusionHead(denoiser, cfg.force_horizon, FORCE_DIM, cfg.force_head.diffusion)
        head = cfg.action_head
        unet = ConditionalUnet1D(head.action_dim, cfg.condition_dim, head)
        self.action_head = DiffusionHead(unet, head.horizon, head.action_dim, head.diffusion)

    # ----------------------------------------------------------------------------------------------- parts
    def _check(self, batch: Mapping[str, Any], b: int, training: bool) -> None:
        if self.tactile is not None and keys.TACTILE not in batch:
            raise KeyError(f"variant {self.cfg.name!r} needs 'tactile' (B, 120, 12) in the batch")
        needs_force = self.cfg.fusion in ("force_attention", "contact_gating") or self.force_head is not None
        if needs_force:
            if keys.OBS_NET_FORCE not in batch:
                raise KeyError(f"variant {self.cfg.name!r} needs 'obs_net_force' (B, 3) in the batch")
            if tuple(batch[keys.OBS_NET_FORCE].shape) != (b, FORCE_DIM):
                raise ValueError(f"obs_net_force must be ({b}, 3); got {tuple(batch[keys.OBS_NET_FORCE].shape)}")
        size = self.cfg.classifier_image_size
        if size is not None:
            if keys.CLASSIFIER_IMAGE not in batch:
                raise KeyError(f"variant {self.cfg.name!r} needs 'classifier_image' (B, 3, {size}, {size}) uint8 for "
                               "FoAR's RGB branch; build the data with DataConfig.matching(policy config), which "
                               "sets classifier_image_size (or set contact_gating.image_size: null for no RGB branch)")
            image = batch[keys.CLASSIFIER_IMAGE]
            if tuple(image.shape) != (b, 3, size, size) or image.dtype != torch.uint8:
                raise ValueError(f"classifier_image must be ({b}, 3, {size}, {size}) uint8; got "
                                 f"{tuple(image.shape)} {image.dtype} (the data's classifier_image_size differs from "
                                 "the model's contact_gating.image_size?)")
        if not training:
            return
        head = self.cfg.action_head
        if keys.ACTION not in batch:
            raise KeyError("training batches need 'action' (B, H_a, 25)")
        if tuple(batch[keys.ACTION].shape) != (b, head.horizon, head.action_dim):
            raise ValueError(
                f"action must be ({b}, {head.horizon}, {head.action_dim}); got {tuple(batch[keys.ACTION].shape)}"
            )
        needs_future = self.cfg.force_target == "future" or (
            self.cfg.fusion == "contact_gating" and keys.CONTACT_LABEL not in batch
        )
        if needs_future:
            if self.cfg.fusion == "contact_gating" and self.cfg.contact_gating.force_threshold_newton is None:
                raise ValueError(
                    "FoAR's contact labels need contact_gating.force_threshold_newton; training through "
                    "policy.training.Trainer sets it from the data, or set it for the task"
                )
            h = self.cfg.force_head.future_horizon
            if keys.FUTURE_NET_FORCE not in batch:
                raise KeyError(f"variant {self.cfg.name!r} needs 'future_net_force' (B, H_f, 3) for training")
            if self.cfg.force_target == "future" and tuple(batch[keys.FUTURE_NET_FORCE].shape) != (b, h, FORCE_DIM):
                raise ValueError(
                    f"future_net_force must be ({b}, {h}, 3); got {tuple(batch[keys.FUTURE_NET_FORCE].shape)}"
                )

    def _scaled(self, force: torch.Tensor) -> torch.Tensor:
        return force / self.cfg.net_force_scale_newton

    def encode(self, batch: Mapping[str, Any]) -> tuple[torch.Tensor, torch.Tensor | None]:
        """(visual (B, Dv), tactile (B, Dt) or None)."""
        visual = self.vision(keys.cloud_of(batch))
        tactile = self.tactile(batch[keys.TACTILE]) if self.tactile is not None else None
        return visual, tactile

    def _guide(self, obs_force: torch.Tensor, predicted: torch.Tensor | None) -> torch.Tensor:
        """Flattened guide force (scaled): observed (B, 1, 3) and/or predicted (B, H, 3)."""
        parts = []
        if self.cfg.guide in ("observed", "observed+predicted"):
            parts.append(obs_force[:, None])
        if self.cfg.guide in ("predicted", "observed+predicted"):
            parts.append(predicted)
        return torch.cat(parts, dim=1).flatten(1)

    def force_guide(self, force_cond: torch.Tensor, generator: torch.Generator | None = None) -> torch.Tensor:
        """The predicted part of the guide force: the force head's DDIM sample (B, H, 3) in the model's scale, computed
        in eval mode and without gradient, in training exactly as in use."""
        head = self.force_head
        was_training = head.training
        head.eval()
        try:
            with torch.no_grad():
                return head.sample(force_cond, generator)
        finally:
            head.train(was_training)

    def _fuse(
        self, visual: torch.Tensor, tactile: torch.Tensor | None, guide: torch.Tensor | None, batch: Mapping[str, Any]
    ) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        if self.fusion is None:
            return visual, {}
        if isinstance(self.fusion, ForceGuidedAttentionFusion):
            return self.fusion(visual, tactile, guide)
        if isinstance(self.fusion, ContactGatingFusion):
            taxel_forces = batch[keys.TACTILE][..., TAXEL_FORCE_CHANNELS]
            return self.fusion(visual, tactile, taxel_forces, self._scaled(batch[keys.OBS_NET_FORCE]),
                               batch.get(keys.CLASSIFIER_IMAGE))
        return self.fusion(visual, tactile)

    def contact_labels(self, batch: Mapping[str, Any]) -> torch.Tensor:
        """FoAR labels: contact if the net-force magnitude exceeds the task's threshold anywhere in the observed +
        future window; padded future frames (past the end, or without a valid reading) do not count."""
        if keys.CONTACT_LABEL in batch:
            return batch[keys.CONTACT_LABEL]
        forces = torch.cat([batch[keys.OBS_NET_FORCE][:, None], batch[keys.FUTURE_NET_FORCE]], dim=1)
        above = forces.norm(dim=-1) > self.cfg.contact_gating.force_threshold_newton
        if keys.FUTURE_NET_FORCE_IS_PAD in batch:
            pad = batch[keys.FUTURE_NET_FORCE_IS_PAD].bool()
            above = above & ~torch.cat([torch.zeros_like(pad[:, :1]), pad], dim=1)
        return above.any(dim=1)

    def _guide_and_condition(
        self, batch: Mapping[str, Any], visual: torch.Tensor, tactile: torch.Tensor | None,
        generator: torch.Generator | None,
    ) -> tuple[torch.Tensor, dict[str, torch.Tensor], torch.Tensor | None]:
        """(action-head condition, fusion info, predicted future forces (B, H, 3) in model scale or None)."""
        obs_force = self._scaled(batch[keys.OBS_NET_FORCE]) if keys.OBS_NET_FORCE in batch else None
        predicted = None
        if self.force_head is not None and self.cfg.guide in ("observed+predicted", "predicted"):
            predicted = self.force_guide(torch.cat([visual, tactile], dim=-1)[:, None], generator)
        guide = self._guide(obs_force, predicted) if self.cfg.fusion == "force_attention" else None
        condition, info = self._fuse(visual, tactile, guide, batch)
        return condition, info, predicted

    # ------------------------------------------------------------------------------------------- training
    def compute_loss(
        self, batch: Mapping[str, Any], force_loss_scale: float = 1.0, generator: torch.Generator | None = None
    ) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        """Total loss L_pi + alpha * scale * L_ffp (+ FoAR's weighted BCE) and detached per-term metrics. Padded
        action frames (``action_is_pad``) and padded future forces (``future_net_force_is_pad``) are left out.

        ``force_loss_scale`` carries the force-loss schedule (``ForceLossSchedule.weight(progress)``)."""
        b = keys.batch_size_of(batch)
        self._check(batch, b, training=True)
        visual, tactile = self.encode(batch)
        metrics: dict[str, torch.Tensor] = {}
        loss = visual.new_zeros(())
        if self.force_head is not None:
            if self.cfg.force_target == "future":
                target = self._scaled(batch[keys.FUTURE_NET_FORCE])
                target_pad = batch.get(keys.FUTURE_NET_FORCE_IS_PAD)
            else:
                target, target_pad = self._scaled(batch[keys.OBS_NET_FORCE])[:, None], None
            force_cond = torch.cat([visual, tactile], dim=-1)[:, None]
            force_loss, _ = self.force_head.loss(target, force_cond, generator, is_pad=target_pad)
            loss = loss + self.cfg.force_loss_weight * force_loss_scale * force_loss
            metrics["force_loss"] = force_loss.detach()
        condition, info, _ = self._guide_and_condition(batch, visual, tactile, generator)
        if self.cfg.fusion == "contact_gating":
            contact_loss = ContactGatingFusion.loss(info["contact_logit"], self.contact_labels(batch))
            loss = loss + self.cfg.contact_gating.loss_weight * contact_loss
            metrics["contact_loss"] = contact_loss.detach()
        action_loss, _ = self.action_head.loss(batch[keys.ACTION], condition, generator,
                                               is_pad=batch.get(keys.ACTION_IS_PAD))
        loss = loss + action_loss
        metrics["action_loss"] = action_loss.detach()
        if "attention" in info:
            metrics["attention_tactile"] = info["attention"][:, 1].mean().detach()
        metrics["loss"] = loss.detach()
        return loss, metrics

    # ------------------------------------------------------------------------------------------ inference
    @torch.no_grad()
    def predict_action(
        self, obs: Mapping[str, Any], generator: torch.Generator | None = None
    ) -> tuple[torch.Tensor, dict[str, torch.Tensor | None]]:
        """Observation batch -> (normalised action chunk (B, H_a, 25), info). Call ``eval()`` first."""
        b = keys.batch_size_of(obs)
        self._check(obs, b, training=False)
        visual, tactile = self.encode(obs)
        condition, fusion_info, predicted = self._guide_and_condition(obs, visual, tactile, generator)
        if self.force_head is not None and predicted is None:  # OFP / FFP without FFG: reported, not guiding
            predicted = self.force_head.sample(torch.cat([visual, tactile], dim=-1)[:, None], generator)
        action = self.action_head.sample(condition, generator)
        info: dict[str, torch.Tensor | None] = {
            "attention": fusion_info.get("attention"),
            "predicted_force": None if predicted is None else predicted * self.cfg.net_force_scale_newton,
        }
        if "contact_probability" in fusion_info:
            info["contact_probability"] = fusion_info["contact_probability"]
        return action, info

    # ------------------------------------------------------------------------------------------ optimiser
    def optimizer_param_groups(self) -> list[dict[str, Any]]:
        """AdamW groups: the (pretrained) tactile encoder at its own lower learning rate, the rest at the base."""
        tactile_ids = {id(p) for p in self.tactile.parameters()} if self.tactile is not None else set()
        rest = [p for p in self.parameters() if id(p) not in tactile_ids]
        groups = [{"params": rest, "lr": self.cfg.learning_rate}]
        if tactile_ids:
            groups.append({"params": list(self.tactile.parameters()), "lr": self.cfg.tactile.learning_rate})
        return groups
