"""Neural network modules of the AdapTac policy: visual (sparse ResNet + readout), tactile (GAT), fusion, diffusion
heads, the assembled AdapTacPolicy, EMA and the batch contract."""

from policy.models.batch import collate, to_device
from policy.models.diffusion import ConditionalUnet1D, DiffusionHead, TransformerDenoiser
from policy.models.ema import EMA, EMAConfig
from policy.models.fusion import ConcatFusion, ContactGatingFusion, ForceGuidedAttentionFusion
from policy.models.policy import AdapTacPolicy
from policy.models.tactile import TactileEncoder, TactileGAT, TactilePretrainer, tactile_edge_index
from policy.models.vision import SparseResNet, VisualEncoder

__all__ = [
    "EMA",
    "AdapTacPolicy",
    "ConcatFusion",
    "ConditionalUnet1D",
    "ContactGatingFusion",
    "DiffusionHead",
    "EMAConfig",
    "ForceGuidedAttentionFusion",
    "SparseResNet",
    "TactileEncoder",
    "TactileGAT",
    "TactilePretrainer",
    "TransformerDenoiser",
    "VisualEncoder",
    "collate",
    "tactile_edge_index",
    "to_device",
]
