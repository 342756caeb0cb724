"""Visual branch (RISE): sparse ResNet over the voxelised cloud -> stride-32 tokens -> DETR transformer readout."""

from __future__ import annotations

import torch
from torch import nn

from policy.config import ReadoutConfig, SparseEncoderConfig, VisionConfig
from policy.models.attention import MultiheadAttention
from policy.sparse import SparseBatchNorm, SparseConv3d, SparsePool3d, SparseReLU, SparseTensor, fast_ops


class SparseBasicBlock(nn.Module):
    """ResNet BasicBlock: conv3-BN-ReLU-conv3-BN + shortcut (1x1 strided conv + BN when the shape changes), ReLU."""

    def __init__(self, in_channels: int, channels: int, stride: int, bn_momentum: float, backend: str):
        super().__init__()
        self.conv1 = SparseConv3d(in_channels, channels, 3, stride=stride, backend=backend)
        self.norm1 = SparseBatchNorm(channels, momentum=bn_momentum)
        self.conv2 = SparseConv3d(channels, channels, 3, stride=1, backend=backend)
        self.norm2 = SparseBatchNorm(channels, momentum=bn_momentum)
        self.relu = SparseReLU()
        self.shortcut = None
        if stride != 1 or in_channels != channels:
            self.shortcut = nn.Sequential(
                SparseConv3d(in_channels, channels, 1, stride=stride, backend=backend),
                SparseBatchNorm(channels, momentum=bn_momentum),
            )

    def forward(self, x: SparseTensor) -> SparseTensor:
        out = self.relu(self.norm1(self.conv1(x)))
        out = self.norm2(self.conv2(out))
        residual = x if self.shortcut is None else self.shortcut(x)
        return self.relu(out + residual)


class SparseResNet(nn.Module):
    """RISE's ResNet14/18: stem conv (stride 1) - BN - ReLU - sum-pool k2 s2 - four stride-2 stages - 1x1 conv."""

    def __init__(self, cfg: SparseEncoderConfig):
        super().__init__()
        backend = cfg.backend
        self.stem = nn.Sequential(
            SparseConv3d(cfg.input_dim, cfg.stem_channels, cfg.stem_kernel_size, backend=backend),
            SparseBatchNorm(cfg.stem_channels, momentum=cfg.stem_bn_momentum),
            SparseReLU(),
            SparsePool3d(kernel_size=2, stride=2, mode="sum"),
        )
        stages = []
        in_channels = cfg.stem_channels
        for channels, blocks in zip(cfg.stage_channels, cfg.blocks_per_stage):
            layers = [SparseBasicBlock(in_channels, channels, 2, cfg.bn_momentum, backend)]
            layers += [SparseBasicBlock(channels, channels, 1, cfg.bn_momentum, backend) for _ in range(blocks - 1)]
            stages.append(nn.Sequential(*layers))
            in_channels = channels
        self.stages = nn.Sequential(*stages)
        self.head = SparseConv3d(in_channels, cfg.output_dim, 1, bias=True, backend=backend)
        self.input_dim = cfg.input_dim

    def forward(self, x: SparseTensor) -> SparseTensor:
        if x.num_channels != self.input_dim:
            raise ValueError(
                f"cloud features have {x.num_channels} channels but the encoder expects {self.input_dim} "
                "(3 = xyz, 6 = xyz + rgb); set SparseEncoderConfig.input_dim"
            )
        return self.head(self.stages(self.stem(x)))


class SparsePositionalEncoding(nn.Module):
    """Fixed sin/cos encoding per axis of integer voxel coordinates (RISE): dims split D//3, D//3, rest."""

    def __init__(self, dim: int, position_range: int, temperature: float):
        super().__init__()
        self.position_range = position_range
        self.origin = position_range // 2
        steps = [dim // 3, dim // 3, dim - 2 * (dim // 3)]
        positions = torch.arange(position_range, dtype=torch.float32)[:, None]
        tables = []
        for n in steps:
            # Pairs of channels share a frequency: sin on even, cos on odd channels.
            freq = temperature ** (2 * (torch.arange(n) // 2) / n)
            angle = positions / freq
            table = torch.empty(position_range, n)
            table[:, 0::2] = angle[:, 0::2].sin()
            table[:, 1::2] = angle[:, 1::2].cos()
            tables.append(table)
        for axis, table in zip("xyz", tables):
            self.register_buffer(f"table_{axis}", table, persistent=False)

    def forward(self, coords: torch.Tensor) -> torch.Tensor:
        """(N, 3) integer voxel coordinates -> (N, dim); positions outside +-range/2 are clamped (as RISE)."""
        index = (coords.long() + self.origin).clamp_(0, self.position_range - 1)
        return torch.cat([self.table_x[index[:, 0]], self.table_y[index[:, 1]], self.table_z[index[:, 2]]], dim=1)


def tokenize(
    x: SparseTensor, max_tokens: int, pos_encoding: SparsePositionalEncoding, trim: bool = True
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Split a batched SparseTensor into (B, T, C) tokens, (B, T, C) positions and a (B, T) padding mask.

    Samples with more than ``max_tokens`` voxels keep the first ``max_tokens`` in (x, y, z) order (RISE truncates
    too); at 16 cm token pitch AdapTac's 0.65 x 0.5 x 0.5 m workspace has at most 80. With ``trim`` T is the
    largest token count in the batch rather than ``max_tokens``: padded slots are masked out of every attention, so
    the readout is unchanged and the transformer skips the padding.
    """
    batch = x.batch_indices
    b, c = x.batch_size, x.num_channels
    counts = torch.bincount(batch, minlength=b)
    if bool((counts == 0).any()):
        empty = torch.nonzero(counts == 0, as_tuple=True)[0].tolist()
        raise ValueError(
            f"samples {empty} have an empty point cloud; drop such frames (check depth and workspace crop)"
        )
    width = min(max_tokens, int(counts.max())) if trim else max_tokens
    # Rank of each row within its sample, in row order (strided coordinate sets are sorted by (batch, x, y, z)).
    order = torch.argsort(batch, stable=True)
    starts = torch.cumsum(counts, 0) - counts
    rank = torch.empty_like(batch)
    rank[order] = torch.arange(len(x), device=batch.device) - starts[batch[order]]
    keep = rank < width
    rows, slots = batch[keep], rank[keep]
    tokens = x.feats.new_zeros(b, width, c)
    tokens[rows, slots] = x.feats[keep]
    positions = x.feats.new_zeros(b, width, c)
    positions[rows, slots] = pos_encoding(x.coords[keep, 1:]).to(x.feats.dtype)
    padding = torch.ones(b, width, dtype=torch.bool, device=batch.device)
    padding[rows, slots] = False
    return tokens, positions, padding


def _feed_forward(d: int, hidden: int, dropout: float) -> nn.Sequential:
    return nn.Sequential(fast_ops.Linear(d, hidden), nn.ReLU(), nn.Dropout(dropout), fast_ops.Linear(hidden, d))


class _EncoderLayer(nn.Module):
    """DETR post-norm encoder layer: positions are added to queries and keys at every layer."""

    def __init__(self, d: int, heads: int, ff: int, dropout: float):
        super().__init__()
        self.attn = MultiheadAttention(d, heads, dropout)
        self.ff = _feed_forward(d, ff, dropout)
        self.norm1, self.norm2 = nn.LayerNorm(d), nn.LayerNorm(d)
        self.drop1, self.drop2 = nn.Dropout(dropout), nn.Dropout(dropout)

    def forward(self, src, pos, padding):
        qk = src + pos
        src = self.norm1(src + self.drop1(self.attn(qk, qk, src, key_padding_mask=padding)))
        return self.norm2(src + self.drop2(fast_ops.feed_forward(self.ff, src, "relu")))


class _DecoderLayer(nn.Module):
    """DETR post-norm decoder layer (self-attention over queries, cross-attention to the memory, FFN)."""

    def __init__(self, d: int, heads: int, ff: int, dropout: float):
        super().__init__()
        self.self_attn = MultiheadAttention(d, heads, dropout)
        self.cross_attn = MultiheadAttention(d, heads, dropout)
        self.ff = _feed_forward(d, ff, dropout)
        self.norm1, self.norm2, self.norm3 = nn.LayerNorm(d), nn.LayerNorm(d), nn.LayerNorm(d)
        self.drop1, self.drop2, self.drop3 = nn.Dropout(dropout), nn.Dropout(dropout), nn.Dropout(dropout)

    def forward(self, tgt, query_pos, memory, pos, padding):
        q = tgt + query_pos
        tgt = self.norm1(tgt + self.drop1(self.self_attn(q, q, tgt)))
        cross = self.cross_attn(tgt + query_pos, memory + pos, memory, key_padding_mask=padding)
        tgt = self.norm2(tgt + self.drop2(cross))
        return self.norm3(tgt + self.drop3(fast_ops.feed_forward(self.ff, tgt, "relu")))


class ReadoutTransformer(nn.Module):
    """DETR transformer with a single learned readout query; returns the final decoder output (B, D)."""

    def __init__(self, cfg: ReadoutConfig):
        super().__init__()
        d = cfg.hidden_dim
        self.encoder = nn.ModuleList(
            _EncoderLayer(d, cfg.heads, cfg.feedforward_dim, cfg.dropout) for _ in range(cfg.encoder_layers)
        )
        self.decoder = nn.ModuleList(
            _DecoderLayer(d, cfg.heads, cfg.feedforward_dim, cfg.dropout) for _ in range(cfg.decoder_layers)
        )
        self.decoder_norm = nn.LayerNorm(d)
        self.readout_query = nn.Embedding(1, d)
        for p in self.parameters():
            if p.dim() > 1:
                nn.init.xavier_uniform_(p)

    def forward(self, tokens: torch.Tensor, positions: torch.Tensor, padding: torch.Tensor) -> torch.Tensor:
        memory = tokens
        for layer in self.encoder:
            memory = layer(memory, positions, padding)
        query_pos = self.readout_query.weight[None].expand(tokens.shape[0], -1, -1)
        out = torch.zeros_like(query_pos)
        for layer in self.decoder:
            out = layer(out, query_pos, memory, positions, padding)
        return self.decoder_norm(out)[:, 0]


class VisualEncoder(nn.Module):
    """SparseTensor cloud -> (B, hidden_dim) readout feature."""

    def __init__(self, cfg: VisionConfig):
        super().__init__()
        self.backbone = SparseResNet(cfg.encoder)
        self.position_encoding = SparsePositionalEncoding(
            cfg.encoder.output_dim, cfg.readout.position_range, cfg.readout.position_temperature
        )
        self.transformer = ReadoutTransformer(cfg.readout)
        self.max_tokens = cfg.readout.max_tokens

    def forward(self, cloud: SparseTensor) -> torch.Tensor:
        tokens, positions, padding = tokenize(self.backbone(cloud), self.max_tokens, self.position_encoding)
        return self.transformer(tokens, positions, padding)
