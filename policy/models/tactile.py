"""Tactile branch (3DTacDex): GAT over the 120-taxel graph, flatten -> Linear, and its self-supervised pretraining."""

from __future__ import annotations

from pathlib import Path

import torch
import torch.nn.functional as F
from torch import nn

from retarget.tactile_layout import NUM_PADS, TAXELS_PER_PAD, taxel_neighbours
from policy.config import (
    FORCE_DIM,
    NUM_TAXELS,
    TAXEL_FEATURE_CHANNELS,
    TAXEL_FORCE_CHANNELS,
    TactileConfig,
    TactilePretrainConfig,
)


def tactile_edge_index(num_pads: int = NUM_PADS, with_self_loops: bool = True) -> torch.Tensor:
    """(2, E) directed edges (source, destination) of the fixed graph: each pad's 4-neighbour taxel grid, both
    directions, plus a self-loop per node (as 3DTacDex's 'four' edge set), replicated over ``num_pads`` pads."""
    pad_edges = torch.tensor(taxel_neighbours(), dtype=torch.int64).T  # (2, E_pad), undirected
    directed = torch.cat([pad_edges, pad_edges.flip(0)], dim=1)
    if with_self_loops:
        loops = torch.arange(TAXELS_PER_PAD).repeat(2, 1)
        directed = torch.cat([directed, loops], dim=1)
    return torch.cat([directed + p * TAXELS_PER_PAD for p in range(num_pads)], dim=1)


class GATLayer(nn.Module):
    """Graph attention (GAT) layer: per head, softmax over each node's incoming edges of
    LeakyReLU(a_src . W x_j + a_dst . W x_i), aggregated sum of alpha_ij W x_j; heads concatenated, + bias."""

    def __init__(
        self,
        in_dim: int,
        out_per_head: int,
        heads: int,
        negative_slope: float = 0.2,
        attention_dropout: float = 0.0,
        activation: nn.Module | None = None,
    ):
        super().__init__()
        self.heads, self.out_per_head = heads, out_per_head
        self.linear = nn.Linear(in_dim, heads * out_per_head, bias=False)
        self.att_src = nn.Parameter(torch.empty(1, heads, out_per_head))
        self.att_dst = nn.Parameter(torch.empty(1, heads, out_per_head))
        self.bias = nn.Parameter(torch.zeros(heads * out_per_head))
        self.negative_slope = negative_slope
        self.attention_dropout = attention_dropout
        self.activation = activation if activation is not None else nn.Identity()
        # 3DTacDex's initialisation.
        nn.init.xavier_normal_(self.linear.weight, gain=1.414)
        nn.init.xavier_normal_(self.att_src, gain=1.414)
        nn.init.xavier_normal_(self.att_dst, gain=1.414)

    def forward(self, x: torch.Tensor, edge_index: torch.Tensor) -> torch.Tensor:
        """x (B, N, in_dim), edge_index (2, E) with every node having at least one incoming edge -> (B, N, H*C)."""
        b, n, _ = x.shape
        src, dst = edge_index[0], edge_index[1]
        h = self.linear(x).view(b, n, self.heads, self.out_per_head)
        score_src = (h * self.att_src).sum(-1)  # (B, N, H)
        score_dst = (h * self.att_dst).sum(-1)
        logits = F.leaky_relu(score_src[:, src] + score_dst[:, dst], self.negative_slope)  # (B, E, H)
        # Softmax per destination node; the max shift is only for stability, so it carries no gradient.
        index = dst[None, :, None].expand(b, -1, self.heads)
        shift = logits.new_full((b, n, self.heads), float("-inf"))
        shift = shift.scatter_reduce(1, index, logits.detach(), reduce="amax", include_self=True)
        weights = torch.exp(logits - shift[:, dst])
        denominator = weights.new_zeros(b, n, self.heads).index_add(1, dst, weights)
        alpha = weights / denominator[:, dst]
        alpha = F.dropout(alpha, self.attention_dropout, self.training)
        messages = alpha[..., None] * h[:, src]  # (B, E, H, C)
        out = h.new_zeros(b, n, self.heads, self.out_per_head).index_add(1, dst, messages)
        return self.activation(out.reshape(b, n, -1) + self.bias)


class TactileGAT(nn.Module):
    """3DTacDex's MAEGAT encoder: ``layers`` GAT layers, ``heads`` x ``hidden_per_head`` features, PReLU after each."""

    def __init__(self, cfg: TactileConfig):
        super().__init__()
        dims = [cfg.input_channels] + [cfg.node_dim] * cfg.layers
        self.layers = nn.ModuleList(
            GATLayer(
                dims[i],
                cfg.hidden_per_head,
                cfg.heads,
                cfg.negative_slope,
                cfg.attention_dropout,
                activation=nn.PReLU(),
            )
            for i in range(cfg.layers)
        )
        self.feature_dropout = cfg.feature_dropout
        self.register_buffer("edge_index", tactile_edge_index(), persistent=False)
        self.node_dim = cfg.node_dim

    def forward(self, x: torch.Tensor, edge_index: torch.Tensor | None = None) -> torch.Tensor:
        """(B, 120, 12) taxel features -> (B, 120, node_dim); ``edge_index`` overrides the fixed graph."""
        edges = self.edge_index if edge_index is None else edge_index
        for layer in self.layers:
            x = layer(F.dropout(x, self.feature_dropout, self.training), edges)
        return x


def check_tactile(tactile: torch.Tensor) -> None:
    expected = (NUM_TAXELS, TAXEL_FEATURE_CHANNELS)
    if tactile.dim() != 3 or tuple(tactile.shape[1:]) != expected:
        raise ValueError(
            f"tactile must be (B, {expected[0]}, {expected[1]}) canonical taxel features (pads in tactile_layout "
            f"order); got {tuple(tactile.shape)}"
        )


class TactileEncoder(nn.Module):
    """(B, 120, 12) -> (B, output_dim): GAT node features flattened and linearly reduced (AdapTac's DimReducer)."""

    def __init__(self, cfg: TactileConfig):
        super().__init__()
        self.gat = TactileGAT(cfg)
        self.reducer = nn.Linear(NUM_TAXELS * cfg.node_dim, cfg.output_dim)
        if cfg.pretrained_path is not None:
            self.load_pretrained_gat(cfg.pretrained_path)

    def load_pretrained_gat(self, path: str | Path) -> None:
        path = Path(path)
        if not path.is_file():
            raise FileNotFoundError(f"pretrained tactile encoder {path} not found; run the tactile pretraining first")
        self.gat.load_state_dict(torch.load(path, map_location="cpu", weights_only=True))

    def forward(self, tactile: torch.Tensor) -> torch.Tensor:
        check_tactile(tactile)
        return self.reducer(self.gat(tactile).flatten(1))


class TactilePretrainer(nn.Module):
    """3DTacDex pretraining: mask a few nodes' force channels, reconstruct them with a 1-layer GAT decoder, then
    re-encode the repaired graph and predict the net force. Loss = masked-force MSE + net-force MSE."""

    def __init__(self, encoder: TactileGAT, cfg: TactilePretrainConfig = TactilePretrainConfig()):
        super().__init__()
        self.encoder = encoder
        self.cfg = cfg
        self.decoder = GATLayer(encoder.node_dim, FORCE_DIM, heads=1)
        self.net_force_head = nn.Sequential(
            nn.Linear(NUM_TAXELS * encoder.node_dim, cfg.net_force_hidden),
            nn.PReLU(),
            nn.Linear(cfg.net_force_hidden, FORCE_DIM),
        )

    def sample_mask(self, batch_size: int, device: torch.device, generator: torch.Generator | None = None):
        """(B, 120) bool: ``mask_rate`` of all nodes in the batch, at least one."""
        total = batch_size * NUM_TAXELS
        count = max(1, round(self.cfg.mask_rate * total))
        chosen = torch.randperm(total, generator=generator, device="cpu")[:count].to(device)
        mask = torch.zeros(total, dtype=torch.bool, device=device)
        mask[chosen] = True
        return mask.view(batch_size, NUM_TAXELS)

    def forward(
        self, tactile: torch.Tensor, net_force: torch.Tensor, mask: torch.Tensor | None = None
    ) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        """tactile (B, 120, 12), net_force (B, 3) target -> (total loss, {'reconstruction', 'net_force'})."""
        check_tactile(tactile)
        if net_force.shape != (tactile.shape[0], FORCE_DIM):
            raise ValueError(f"net_force must be (B, 3); got {tuple(net_force.shape)}")
        if mask is None:
            mask = self.sample_mask(tactile.shape[0], tactile.device)
        forces = tactile[..., TAXEL_FORCE_CHANNELS]
        masked_forces = torch.where(mask[..., None], torch.full_like(forces, self.cfg.mask_value), forces)
        masked_input = torch.cat([tactile[..., : TAXEL_FORCE_CHANNELS.start], masked_forces], dim=-1)
        reconstructed = self.decoder(self.encoder(masked_input), self.encoder.edge_index)
        reconstruction_loss = F.mse_loss(reconstructed[mask], forces[mask])
        repaired_forces = torch.where(mask[..., None], reconstructed, forces)
        repaired = torch.cat([tactile[..., : TAXEL_FORCE_CHANNELS.start], repaired_forces], dim=-1)
        predicted = self.net_force_head(self.encoder(repaired).flatten(1))
        net_force_loss = F.mse_loss(predicted, net_force)
        total = reconstruction_loss + net_force_loss
        return total, {"reconstruction": reconstruction_loss.detach(), "net_force": net_force_loss.detach()}
