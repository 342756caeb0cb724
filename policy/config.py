"""Model configuration for the AdapTac policy, its baselines and the paper's ablations.

Defaults are the sizes of AdapTac's released code and the works it builds on (RISE, 3DTacDex, Diffusion Policy);
``policy_config(variant)`` builds the full-size config of one paper row and ``policy_config(variant, size="tiny")``
a small one for tests and the quick benchmark.

The paper's rows (Tables I-III) and what each variant is:

- ``rise`` (RISE): point cloud only: sparse encoder -> readout (512) -> U-Net action head.
- ``3dtacdex_p`` (3DTacDex-P): + pretrained-GAT tactile feature, fused by concatenation (1024-D condition).
- ``foar`` (FoAR): + tactile feature gated by a contact classifier, p * tac + (1 - p) * a learned "no contact"
  token, concatenated with the visual feature. As in FoAR's code the classifier is its own network on the raw
  signals: FoAR's ImageNet ResNet18 on the RGB frame (resized to 224 x 224; ``ContactGatingConfig.image_size``) and,
  in place of FoAR's MLP on the F/T window, MLPs on the observed taxel forces and the observed net force; so its BCE
  (weight 10) trains only the classifier (the RGB trunk included); the policy loss
  reaches it through p (FoAR does not detach p). Labels: net-force magnitude above a per-task threshold anywhere in
  the observed + future window; the threshold is chosen from the training data (``contact_threshold_from_data``)
  unless set. At evaluation p >= 0.9 switches to FoAR's contact buffer (``policy.inference``).
- ``ours_wo_ffpg_fgaf`` (Ours w/o FFPG & FGAF): no future force prediction and guidance (FFPG) and no force-guided
  attention fusion (FGAF) leaves concatenation, i.e. 3DTacDex-P (the paper's numbers for the two rows are equal).
- ``ours_wo_ffpg`` (Ours w/o FFPG; Table III's "Ours w/o FFP & FFG"): FGAF whose query is the observed net force
  only (Sec. III-A); no force head.
- ``ours_wo_ffp_ffg_w_ofp_ofg`` (Ours w/o FFP & FFG, w OFP & OFG): FGAF guided by the observed force (OFG) plus a
  diffusion force head trained to predict the *observed* net force (OFP) as an auxiliary loss.
- ``ours_wo_ffg_w_ofg`` (Ours w/o FFG, w OFG): the force head predicts the *future* net force (FFP, auxiliary loss)
  but the query is still the observed force only (OFG).
- ``ours`` (Ours): FFP + FFG: query = g_F([observed net force, predicted future net forces]); loss = L_pi + alpha *
  L_ffp (alpha = 10).

OFG is read as "guide with the measured observed force": Table III keeps GF-T = obs when FFP replaces OFP, so the
guide cannot be the OFP output; this matches the released code's ``obs_force_guide_only`` +
``force_prediction_subtype`` flags. FP-T is ``PolicyConfig.force_target``, GF-T is ``PolicyConfig.guide``.

All variants share the same sparse encoder, readout transformer and U-Net diffusion head, as in the paper.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Literal

from retarget.tactile_layout import FORCE_AXES, NUM_PADS, TAXELS_PER_PAD

# ---------------------------------------------------------------------------------------------------------------
# Data contract shared with the dataset: the sizes the model expects in a batch.
# ---------------------------------------------------------------------------------------------------------------
NUM_TAXELS = NUM_PADS * TAXELS_PER_PAD  # 120 graph nodes
TAXEL_FEATURE_CHANNELS = 12  # pad xyz, pad euler/pi, canonical taxel xyz, force/50 (3DTacDex canonical form)
TAXEL_FORCE_CHANNELS = slice(9, 12)  # the force part of the 12 channels (3DTacDex mask_index = 9)
ACTION_DIM = 25  # xyz (3) + rot6d (6) + 16 LEAP joints, normalised
ACTION_HORIZON = 20  # frames at 5 Hz
OBS_STEPS = 1  # RISE / AdapTac condition on the current frame only
FORCE_DIM = FORCE_AXES  # net force (fx, fy, fz) in the camera frame
# FoAR's classifier image: the whole RGB frame resized (squashed, not cropped) to 224 x 224 by
# T.Resize((224, 224), antialias=True) on the [0, 1] float tensor, then ImageNet mean/std (FoAR dataset/realworld.py
# and eval.py ``img_process``). The tiny model (CPU recipe, paper_tables --mode cpu) uses 112: ResNet18 is ~1.8 GFLOPs
# per 224 x 224 image, and a tiny FoAR training step (batch 8, AdamW) took 35 ms without the RGB branch, 340 ms with
# it at 112 and 950 ms at 224 on one core (210 / 560 ms on two; measured on the shared 2-core host); the CPU sim
# camera is 160 x 120, so 112 x 112 keeps most of what it sees while 224 only upsamples it. The ResNet keeps its full
# widths in the tiny model: it is FoAR's ImageNet network.
FOAR_CLASSIFIER_IMAGE_SIZE = 224
TINY_CLASSIFIER_IMAGE_SIZE = 112


@dataclass(frozen=True)
class SparseEncoderConfig:
    """RISE's MinkowskiEngine ResNet14 (BasicBlock, one block per stage, total stride 32)."""

    input_dim: int = 3  # xyz; 6 with colour (AdapTac task configs use use_color: false)
    stem_channels: int = 64
    stage_channels: tuple[int, ...] = (64, 128, 256, 512)
    blocks_per_stage: tuple[int, ...] = (1, 1, 1, 1)  # (2, 2, 2, 2) = ResNet18
    stem_kernel_size: int = 3
    stem_bn_momentum: float = 0.02  # RISE passes 0.02 to the stem only
    bn_momentum: float = 0.1  # blocks and shortcuts keep MinkowskiEngine's default
    output_dim: int = 512
    backend: Literal["plain", "spconv"] = "plain"

    def __post_init__(self):
        if len(self.stage_channels) != len(self.blocks_per_stage):
            raise ValueError("stage_channels and blocks_per_stage must have one entry per stage")

    @property
    def total_stride(self) -> int:
        return 2 * 2 ** len(self.stage_channels)  # stem sum-pool + one stride-2 conv per stage


@dataclass(frozen=True)
class ReadoutConfig:
    """DETR transformer over the sparse tokens with one learned readout query (RISE)."""

    hidden_dim: int = 512
    heads: int = 8
    encoder_layers: int = 4
    decoder_layers: int = 1
    feedforward_dim: int = 2048
    dropout: float = 0.1
    max_tokens: int = 100  # per-sample cap on stride-32 tokens (RISE, for 5 mm voxels)
    position_range: int = 800  # voxel-index positions are clamped to [-400, 400) -> +-2 m at 5 mm
    position_temperature: float = 10000.0


@dataclass(frozen=True)
class VisionConfig:
    encoder: SparseEncoderConfig = SparseEncoderConfig()
    readout: ReadoutConfig = ReadoutConfig()

    def __post_init__(self):
        if self.encoder.output_dim != self.readout.hidden_dim:
            raise ValueError("the sparse encoder's output_dim must equal the readout transformer's hidden_dim")


@dataclass(frozen=True)
class TactileConfig:
    """3DTacDex's MAEGAT encoder (3 GAT layers, 4 heads x 32 = 128 features per taxel) + flatten -> Linear."""

    input_channels: int = TAXEL_FEATURE_CHANNELS
    hidden_per_head: int = 32
    heads: int = 4
    layers: int = 3
    negative_slope: float = 0.2
    feature_dropout: float = 0.0
    attention_dropout: float = 0.0
    output_dim: int = 512  # DimReducer: Linear(120 * 128 -> 512)
    learning_rate: float = 1e-5  # AdapTac fine-tunes the pretrained encoder slowly
    pretrained_path: str | None = None  # state dict of TactileGAT saved by TactilePretrainer

    @property
    def node_dim(self) -> int:
        return self.hidden_per_head * self.heads


@dataclass(frozen=True)
class TactilePretrainConfig:
    """3DTacDex's self-supervised pretraining: masked local-force reconstruction + net-force prediction."""

    mask_rate: float = 0.01  # fraction of all nodes in the batched graph (at least one is always masked)
    mask_value: float = -1.0  # masked force channels are replaced by this value
    net_force_hidden: int = 960  # MLP 120*128 -> 960 -> 3
    learning_rate: float = 1e-3
    weight_decay: float = 0.0


@dataclass(frozen=True)
class DiffusionConfig:
    """diffusers DDIMScheduler settings (RISE / AdapTac)."""

    train_timesteps: int = 100
    inference_steps: int = 20
    beta_start: float = 1e-4
    beta_end: float = 0.02
    beta_schedule: str = "squaredcos_cap_v2"
    clip_sample: bool = True
    clip_sample_range: float = 1.0
    set_alpha_to_one: bool = True
    steps_offset: int = 0
    prediction_type: Literal["epsilon", "sample"] = "epsilon"


@dataclass(frozen=True)
class ActionHeadConfig:
    """Diffusion Policy's ConditionalUnet1D as configured by RISE."""

    action_dim: int = ACTION_DIM
    horizon: int = ACTION_HORIZON
    down_dims: tuple[int, ...] = (256, 512)
    kernel_size: int = 5
    groups: int = 8
    step_embed_dim: int = 256
    film_predicts_scale: bool = True
    diffusion: DiffusionConfig = DiffusionConfig()

    def __post_init__(self):
        factor = 2 ** (len(self.down_dims) - 1)
        if self.horizon % factor:
            raise ValueError(
                f"action horizon {self.horizon} must be divisible by 2**(levels-1) = {factor} for down_dims "
                f"{self.down_dims}"
            )


@dataclass(frozen=True)
class ForceHeadConfig:
    """Diffusion Policy's TransformerForDiffusion defaults, predicting net-force sequences (sample prediction)."""

    future_horizon: int = 10  # future frames predicted by FFP (2 s at 5 Hz)
    layers: int = 8
    heads: int = 4
    embed_dim: int = 256
    embed_dropout: float = 0.0
    attention_dropout: float = 0.3
    causal: bool = True
    diffusion: DiffusionConfig = DiffusionConfig(prediction_type="sample")


FusionVariant = Literal["paper", "released"]


@dataclass(frozen=True)
class FusionConfig:
    """Force-guided attention fusion.

    ``paper`` (default; Sec. III-A/B): e^F = g_F(force), e^pc = g_pc(f^pc), e^tac = g_tac(f^tac) with g_* two-layer
    MLPs; Q = e^F W_Q, K = [e^pc, e^tac] W_K, V = [e^pc, e^tac] W_V; (alpha_pc, alpha_tac) = softmax(Q K^T / sqrt(d_k));
    f^fuse = alpha_pc V_pc + alpha_tac V_tac (per head, heads concatenated; one head is the equation as printed).
    ``released`` (AdapTac's fuse_network.py): single Linear projections and one post-norm nn.TransformerDecoderLayer
    (residual to the force query, LayerNorm, feed-forward, LayerNorm, 8 heads); the force embedding then reaches the
    action head through the residual as well as through the attention weights.
    """

    variant: FusionVariant = "paper"
    hidden_dim: int = 512
    heads: int = 1  # the paper's one softmax over the two tokens; the released decoder layer uses 8
    feedforward_dim: int = 512  # released variant only
    dropout: float = 0.1  # released variant only (the paper's equations have none)

    def __post_init__(self):
        if self.variant not in ("paper", "released"):
            raise ValueError(f"fusion_attention.variant must be 'paper' or 'released', got {self.variant!r}")


@dataclass(frozen=True)
class ContactGatingConfig:
    """FoAR's contact classifier, gating and evaluation-time switch (POLICY.md section 3)."""

    # Contact label threshold on the net-force magnitude. Task-specific (FoAR and the AdapTac paper set it per task);
    # None: chosen from the training data at the start of training (``contact_threshold_from_data``).
    force_threshold_newton: float | None = None
    taxel_force_hidden: tuple[int, ...] = (128, 256)  # MLP on the observed taxel forces (FoAR: 6*200 -> 128 -> 256)
    net_force_hidden: tuple[int, ...] = (64,)  # MLP on the observed net force
    # FoAR's RGB branch: an ImageNet ResNet18 (512-D, ``policy.models.image``) on the camera's colour frame resized
    # to image_size x image_size (FoAR: 224). None leaves the branch out (a classifier on forces alone, no image in
    # the samples). On by default: it is FoAR's definition of the classifier.
    image_size: int | None = FOAR_CLASSIFIER_IMAGE_SIZE
    # torchvision's resnet18 ImageNet weights (IMAGENET1K_V1, resnet18-f37072fd.pth), which FoAR starts from; None:
    # random weights (the trainer warns loudly). Checkpoints hold the trained weights, so inference never needs it.
    image_encoder_weights: str | None = None
    loss_weight: float = 10.0  # FoAR's alpha
    eval_probability_threshold: float = 0.9  # FoAR eval.py cls_threshold: p at or above it -> the contact buffer
    reactive_step_m: float = 0.006  # FoAR eval.py epsilon: push along the planned motion while not yet in contact
    reactive_lookahead: int = 5  # actions whose mean position sets the push direction (FoAR: first 5)

    def __post_init__(self):
        # ResNet18's total stride is 32: below 32 pixels the last stage sees less than one pixel.
        if self.image_size is not None and self.image_size < 32:
            raise ValueError(f"contact_gating.image_size must be at least 32 (ResNet18's stride) or null, "
                             f"got {self.image_size}")


@dataclass(frozen=True)
class ForceLossSchedule:
    """AdapTac's tactile_weight_schedule: force-loss weight 0 until ``start`` of training, linear to 1 at ``full``."""

    start_fraction: float = 0.5
    full_fraction: float = 0.75

    def weight(self, progress: float) -> float:
        if progress <= self.start_fraction:
            return 0.0
        if progress >= self.full_fraction:
            return 1.0
        return (progress - self.start_fraction) / (self.full_fraction - self.start_fraction)


FusionKind = Literal["vision_only", "concat", "contact_gating", "force_attention"]
ForceTarget = Literal["none", "observed", "future"]
GuideForce = Literal["observed", "observed+predicted", "predicted"]


@dataclass(frozen=True)
class PolicyConfig:
    name: str = "ours"
    fusion: FusionKind = "force_attention"
    force_target: ForceTarget = "future"  # what the diffusion force head predicts (FP-T)
    guide: GuideForce = "observed+predicted"  # what the fusion query is built from (GF-T)
    vision: VisionConfig = VisionConfig()
    tactile: TactileConfig = TactileConfig()
    fusion_attention: FusionConfig = FusionConfig()
    contact_gating: ContactGatingConfig = ContactGatingConfig()
    force_head: ForceHeadConfig = ForceHeadConfig()
    action_head: ActionHeadConfig = ActionHeadConfig()
    force_loss_weight: float = 10.0  # alpha in L = L_pi + alpha * L_ffp
    # Net forces enter the model divided by this, so that the force head's clipped range [-1, 1] covers them. Training
    # sets it from the dataset's largest net force (``force_scale_from_data``); 5 N is AdapTac's fixed net_force_scale.
    net_force_scale_newton: float = 5.0
    obs_steps: int = OBS_STEPS
    learning_rate: float = 3e-4

    def __post_init__(self):
        if self.obs_steps != 1:
            raise ValueError("only obs_steps=1 is supported (RISE and AdapTac condition on the current frame)")
        if self.fusion == "force_attention":
            if self.guide in ("observed+predicted", "predicted") and self.force_target == "none":
                raise ValueError(f"guide {self.guide!r} needs a force head; set force_target to 'future' or 'observed'")
        elif self.force_target != "none":
            raise ValueError(f"fusion {self.fusion!r} has no force query; force_target must be 'none'")

    @property
    def uses_tactile(self) -> bool:
        return self.fusion != "vision_only"

    @property
    def classifier_image_size(self) -> int | None:
        """Side of the RGB image the samples must carry (FoAR's classifier branch), or None: no image."""
        return self.contact_gating.image_size if self.fusion == "contact_gating" else None

    @property
    def force_horizon(self) -> int:
        """Frames the force head predicts: the future window (FFP) or the observed frames (OFP)."""
        if self.force_target == "future":
            return self.force_head.future_horizon
        if self.force_target == "observed":
            return self.obs_steps
        return 0

    @property
    def guide_frames(self) -> int:
        """Net-force frames (3 values each) in the fusion query."""
        if self.guide == "observed":
            return self.obs_steps
        if self.guide == "predicted":
            return self.force_horizon
        return self.obs_steps + self.force_horizon

    @property
    def condition_dim(self) -> int:
        """Width of the action head's global condition."""
        visual = self.vision.readout.hidden_dim
        if self.fusion == "vision_only":
            return visual
        if self.fusion == "force_attention":
            return self.fusion_attention.hidden_dim
        return visual + self.tactile.output_dim


# The paper's rows. Keys are stable identifiers; values are (paper label, overrides of PolicyConfig).
VARIANTS: dict[str, tuple[str, dict]] = {
    "rise": ("RISE", dict(fusion="vision_only", force_target="none", guide="observed")),
    "3dtacdex_p": ("3DTacDex-P", dict(fusion="concat", force_target="none", guide="observed")),
    "foar": ("FoAR", dict(fusion="contact_gating", force_target="none", guide="observed")),
    "ours_wo_ffpg_fgaf": ("Ours w/o FFPG & FGAF", dict(fusion="concat", force_target="none", guide="observed")),
    "ours_wo_ffpg": ("Ours w/o FFPG", dict(fusion="force_attention", force_target="none", guide="observed")),
    "ours_wo_ffp_ffg_w_ofp_ofg": (
        "Ours w/o FFP & FFG, w OFP & OFG",
        dict(fusion="force_attention", force_target="observed", guide="observed"),
    ),
    "ours_wo_ffg_w_ofg": (
        "Ours w/o FFG, w OFG",
        dict(fusion="force_attention", force_target="future", guide="observed"),
    ),
    "ours": ("Ours", dict(fusion="force_attention", force_target="future", guide="observed+predicted")),
}

ModelSize = Literal["full", "tiny"]


def _tiny_parts() -> dict:
    """Small widths that keep every code path (tests, ``--quick`` benchmark)."""
    tiny_diffusion = DiffusionConfig(train_timesteps=100, inference_steps=20)
    return dict(
        vision=VisionConfig(
            encoder=SparseEncoderConfig(stem_channels=8, stage_channels=(8, 16, 16, 32), output_dim=32),
            readout=ReadoutConfig(hidden_dim=32, heads=2, encoder_layers=1, decoder_layers=1, feedforward_dim=64),
        ),
        tactile=TactileConfig(hidden_per_head=4, heads=2, output_dim=32),
        fusion_attention=FusionConfig(hidden_dim=32, feedforward_dim=32),
        contact_gating=ContactGatingConfig(taxel_force_hidden=(32, 16), net_force_hidden=(16,),
                                           image_size=TINY_CLASSIFIER_IMAGE_SIZE),
        force_head=ForceHeadConfig(
            future_horizon=4,
            layers=2,
            heads=2,
            embed_dim=32,
            diffusion=dataclasses.replace(tiny_diffusion, prediction_type="sample"),
        ),
        action_head=ActionHeadConfig(
            horizon=8, down_dims=(16, 32), step_embed_dim=16, groups=4, diffusion=tiny_diffusion
        ),
    )


def policy_config(variant: str = "ours", size: ModelSize = "full", **overrides) -> PolicyConfig:
    """Config of one paper row (see ``VARIANTS``); ``overrides`` replace PolicyConfig fields."""
    if variant not in VARIANTS:
        raise ValueError(f"unknown policy variant {variant!r}; choose one of {sorted(VARIANTS)}")
    if size not in ("full", "tiny"):
        raise ValueError(f"unknown model size {size!r}; use 'full' or 'tiny'")
    _, variant_fields = VARIANTS[variant]
    fields = dict(name=variant, **variant_fields)
    if size == "tiny":
        fields.update(_tiny_parts())
    fields.update(overrides)
    return PolicyConfig(**fields)


def paper_label(variant: str) -> str:
    return VARIANTS[variant][0]
