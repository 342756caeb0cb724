"""AdapTac policy networks (policy.models): tactile GAT, fusion, diffusion heads, the assembled policy and configs."""

from __future__ import annotations

import dataclasses
import json
import math

import numpy as np
import pytest
import torch

from retarget.tactile_layout import NUM_PADS, TAXELS_PER_PAD, taxel_neighbours
from policy import VARIANTS, PolicyConfig, paper_label, policy_config
from policy.config import (
    ActionHeadConfig,
    ContactGatingConfig,
    DiffusionConfig,
    ForceLossSchedule,
    FusionConfig,
    TactileConfig,
    TactilePretrainConfig,
)
from policy.models import (
    EMA,
    AdapTacPolicy,
    ConcatFusion,
    ConditionalUnet1D,
    ContactGatingFusion,
    DiffusionHead,
    EMAConfig,
    ForceGuidedAttentionFusion,
    TactileEncoder,
    TactileGAT,
    TactilePretrainer,
    TransformerDenoiser,
    collate,
    tactile_edge_index,
)
from policy.data_config import DataConfig
from policy.models.attention import MultiheadAttention
from policy.models.image import ResNet18Features
from policy.models.ema import ema_decay
from policy.models.tactile import GATLayer
from policy.models.vision import ReadoutTransformer, SparsePositionalEncoding, VisualEncoder, tokenize
from policy.sparse import SparseTensor, fast_ops, voxelize

TINY = policy_config("ours", size="tiny")


def make_sample(cfg: PolicyConfig, g: torch.Generator, contact: bool = False) -> dict:
    """A sample dict in the dataset contract: a voxelised box-and-table cloud, tactile, forces, action."""
    table = torch.rand(600, 3, generator=g) * torch.tensor([0.65, 0.5, 0.0]) + torch.tensor([0.0, 0.0, 0.45])
    box = torch.rand(300, 3, generator=g) * 0.1 + torch.rand(3, generator=g) * 0.3
    v = voxelize(torch.cat([table, box]), None, 0.02)
    force_scale = 12.0 if contact else 0.5
    return dict(
        cloud_coords=v.coords,
        cloud_feats=v.feats,
        tactile=torch.randn(120, 12, generator=g),
        obs_net_force=torch.randn(3, generator=g) * force_scale,
        future_net_force=torch.randn(cfg.force_head.future_horizon, 3, generator=g) * force_scale,
        action=torch.rand(cfg.action_head.horizon, 25, generator=g) * 2 - 1,
        **({"classifier_image": torch.randint(0, 256, (3, size, size), dtype=torch.uint8, generator=g)}
           if (size := cfg.classifier_image_size) is not None else {}),
    )


def make_batch(cfg: PolicyConfig, n: int = 3, seed: int = 0) -> dict:
    g = torch.Generator().manual_seed(seed)
    return collate([make_sample(cfg, g, contact=i % 2 == 0) for i in range(n)])


# --------------------------------------------------------------------------------------------- configs
# The smallest image ResNet18 takes (its total stride): FoAR's RGB branch at a test's cost.
FOAR_TINY = policy_config("foar", size="tiny",
                          contact_gating=ContactGatingConfig(force_threshold_newton=8.0, taxel_force_hidden=(32, 16),
                                                             net_force_hidden=(16,), image_size=32))


def tiny_variant(variant: str) -> PolicyConfig:
    return FOAR_TINY if variant == "foar" else policy_config(variant, size="tiny")


@pytest.mark.parametrize("variant", sorted(VARIANTS))
def test_each_variant_builds_the_modules_its_paper_row_describes(variant):
    """What each row's config builds: the modules present, the query's width, the condition fed to the U-Net."""
    cfg = tiny_variant(variant)
    model = AdapTacPolicy(cfg)
    visual, tactile = cfg.vision.readout.hidden_dim, cfg.tactile.output_dim
    assert (model.tactile is None) == (cfg.fusion == "vision_only")
    assert (model.force_head is None) == (cfg.force_target == "none")
    # FoAR's classifier, and only it, has the RGB ResNet18 and asks the data for an image.
    has_resnet = any(isinstance(m, ResNet18Features) for m in model.modules())
    assert has_resnet == (variant == "foar") == (DataConfig.matching(cfg).classifier_image_size is not None)
    film = model.action_head.denoiser.blocks[0].film[1]
    condition = film.in_features - cfg.action_head.step_embed_dim  # the U-Net's FiLM reads [step, condition]
    if cfg.fusion == "force_attention":
        assert isinstance(model.fusion, ForceGuidedAttentionFusion) and condition == cfg.fusion_attention.hidden_dim
        query_in = model.fusion.force_proj[0].in_features  # g_F's first layer (the paper's MLP)
        frames = {"observed": 1, "observed+predicted": 1 + cfg.force_horizon}[cfg.guide]
        assert query_in == 3 * frames
    elif cfg.fusion == "vision_only":
        assert model.fusion is None and condition == visual
    else:
        assert condition == visual + tactile
        assert isinstance(model.fusion, ContactGatingFusion if cfg.fusion == "contact_gating" else ConcatFusion)
    if model.force_head is not None:
        expected_horizon = cfg.force_head.future_horizon if cfg.force_target == "future" else 1
        assert model.force_head.horizon == expected_horizon
    # The paper's two rows that only differ in name build the same network.
    if variant == "ours_wo_ffpg_fgaf":
        twin = AdapTacPolicy(policy_config("3dtacdex_p", size="tiny"))
        assert [tuple(v.shape) for v in model.state_dict().values()] == \
            [tuple(v.shape) for v in twin.state_dict().values()]
    assert paper_label(variant) in {label for label, _ in VARIANTS.values()}


def test_full_size_model_has_the_released_widths():
    """Built from policy_config("ours"): the sizes of AdapTac's released code (POLICY.md section 1)."""
    model = AdapTacPolicy(policy_config("ours"))
    stages = model.vision.backbone.stages
    assert [stage[0].conv1.out_channels for stage in stages] == [64, 128, 256, 512]  # RISE's ResNet14 ...
    assert [len(stage) for stage in stages] == [1, 1, 1, 1]  # ... one block per stage
    reducer = [m for m in model.tactile.modules() if isinstance(m, torch.nn.Linear)][-1]
    assert (reducer.in_features, reducer.out_features) == (120 * 128, 512)  # 3DTacDex's DimReducer
    assert model.action_head.horizon == 20 and model.action_head.dim == 25
    assert model.fusion.force_proj[0].in_features == 3 * (1 + 10) and model.fusion.heads == 1
    assert model.action_head.scheduler.config.num_train_timesteps == 100
    assert len(model.force_head.denoiser.layers) == 8


def test_invalid_configs_are_rejected_with_a_reason():
    with pytest.raises(ValueError, match="unknown policy variant"):
        policy_config("ours_plus")
    with pytest.raises(ValueError, match="needs a force head"):
        PolicyConfig(fusion="force_attention", force_target="none", guide="observed+predicted")
    with pytest.raises(ValueError, match="no force query"):
        PolicyConfig(fusion="concat", force_target="future")
    with pytest.raises(ValueError, match="divisible"):
        ActionHeadConfig(horizon=10, down_dims=(64, 128, 256))


def test_force_loss_schedule():
    s = ForceLossSchedule()
    assert [s.weight(p) for p in (0.0, 0.5, 0.625, 0.75, 1.0)] == [0.0, 0.0, 0.5, 1.0, 1.0]


# --------------------------------------------------------------------------------------------- tactile
def test_tactile_graph_is_the_four_neighbour_grid_of_each_pad_with_self_loops():
    edges = tactile_edge_index()
    per_pad = 2 * len(taxel_neighbours()) + TAXELS_PER_PAD
    assert edges.shape == (2, NUM_PADS * per_pad)
    pads = edges // TAXELS_PER_PAD
    assert torch.equal(pads[0], pads[1])  # no edges between pads
    pairs = {tuple(e) for e in edges.T.tolist()}
    assert all((d, s) in pairs for s, d in pairs)  # symmetric
    assert all((i, i) in pairs for i in range(NUM_PADS * TAXELS_PER_PAD))
    degree = torch.bincount(edges[1], minlength=120)
    assert degree.min() == 3 and degree.max() == 5  # corner (2 + self) .. interior (4 + self)


def test_full_size_gat_shapes_and_parameter_count():
    gat = TactileGAT(TactileConfig())
    out = gat(torch.randn(2, 120, 12))
    assert out.shape == (2, 120, 128)
    # 3DTacDex's encoder.pt is ~148 KB of float32, i.e. ~37k parameters.
    assert 35_000 < sum(p.numel() for p in gat.parameters()) < 39_000
    encoder = TactileEncoder(TactileConfig())
    assert encoder(torch.randn(2, 120, 12)).shape == (2, 512)
    with pytest.raises(ValueError, match="120, 12"):
        encoder(torch.randn(2, 15, 12))


def test_gat_is_permutation_equivariant_when_the_graph_is_relabelled():
    torch.manual_seed(0)
    gat = TactileGAT(dataclasses.replace(TactileConfig(), hidden_per_head=8, heads=2)).eval()
    x = torch.randn(2, 120, 12)
    perm = torch.randperm(120)
    inverse = torch.argsort(perm)
    relabelled = inverse[gat.edge_index]
    out = gat(x)
    torch.testing.assert_close(gat(x[:, perm], relabelled), out[:, perm], rtol=1e-5, atol=1e-5)
    # With the fixed graph, permuting taxels changes the result: the graph carries the taxel layout.
    assert not torch.allclose(gat(x[:, perm]), out[:, perm], atol=1e-3)


def test_gat_layer_attention_is_a_softmax_over_incoming_edges():
    layer = GATLayer(4, 3, heads=2)
    x = torch.randn(1, 3, 4)
    # Node 2 has only a self-loop: its output is its own projection plus bias.
    edges = torch.tensor([[0, 1, 0, 1, 2], [1, 0, 0, 1, 2]])
    out = layer(x, edges)
    torch.testing.assert_close(out[0, 2], layer.linear(x[0, 2]) + layer.bias)
    # Node 0 averages nodes 0 and 1 with weights in (0, 1): its output lies between them per channel.
    h = layer.linear(x[0]) + layer.bias
    lo, hi = torch.minimum(h[0], h[1]), torch.maximum(h[0], h[1])
    assert bool(((out[0, 0] >= lo - 1e-6) & (out[0, 0] <= hi + 1e-6)).all())


def test_tactile_pretraining_loss_decreases_and_checkpoint_loads(tmp_path):
    torch.manual_seed(0)
    cfg = dataclasses.replace(TactileConfig(), hidden_per_head=8, heads=2)
    pretrainer = TactilePretrainer(TactileGAT(cfg), TactilePretrainConfig(mask_rate=0.05))
    tactile = torch.randn(8, 120, 12)
    net_force = tactile[..., 9:12].sum(1)
    mask = pretrainer.sample_mask(8, tactile.device)
    assert mask.sum() == round(0.05 * 8 * 120)
    assert pretrainer.sample_mask(1, tactile.device).sum() >= 1
    opt = torch.optim.Adam(pretrainer.parameters(), lr=3e-3)
    losses = []
    for _ in range(15):
        loss, parts = pretrainer(tactile, net_force, mask)
        assert set(parts) == {"reconstruction", "net_force"} and torch.isfinite(loss)
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(loss.item())
    assert losses[-1] < 0.5 * losses[0]
    path = tmp_path / "tactile_gat.pt"
    torch.save(pretrainer.encoder.state_dict(), path)
    encoder = TactileEncoder(dataclasses.replace(cfg, pretrained_path=str(path)))
    for a, b in zip(encoder.gat.state_dict().values(), pretrainer.encoder.state_dict().values()):
        assert torch.equal(a, b)
    with pytest.raises(FileNotFoundError, match="pretraining"):
        TactileEncoder(dataclasses.replace(cfg, pretrained_path=str(tmp_path / "missing.pt")))


# ---------------------------------------------------------------------------------------------- fusion
def test_force_guided_attention_weights_sum_to_one_and_follow_the_force():
    torch.manual_seed(0)
    fusion = ForceGuidedAttentionFusion(16, 16, 6, FusionConfig(hidden_dim=16, heads=4, feedforward_dim=16))
    visual, tactile = torch.randn(4, 16), torch.randn(4, 16)
    force = torch.randn(4, 6)
    for mode in ("train", "eval"):
        getattr(fusion, mode)()
        fused, info = fusion(visual, tactile, force)
        assert fused.shape == (4, 16)
        assert info["attention"].shape == (4, 2) and info["attention_per_head"].shape == (4, 4, 2)
        torch.testing.assert_close(info["attention"].sum(-1), torch.ones(4))
        torch.testing.assert_close(info["attention_per_head"].sum(-1), torch.ones(4, 4))
    _, other = fusion(visual, tactile, force + 3.0)
    assert (other["attention"] - info["attention"]).abs().max() > 1e-3
    # The query is the force alone: the same force gives the same weights whatever the batch order.
    _, swapped = fusion(visual.flip(0), tactile.flip(0), force.flip(0))
    torch.testing.assert_close(swapped["attention"], info["attention"].flip(0))


def _linear(x, layer):
    return x @ layer.weight.T + (layer.bias if layer.bias is not None else 0.0)


def _softmax2(a, b):
    m = torch.maximum(a, b)
    ea, eb = torch.exp(a - m), torch.exp(b - m)
    return ea / (ea + eb), eb / (ea + eb)


def test_paper_fusion_is_the_papers_equation_written_out_by_hand():
    """Sec. III-A/B on 4-D tensors: e = g(x) two-layer MLPs, Q/K/V plain matrices, one softmax over the two tokens,
    f = alpha_pc V_pc + alpha_tac V_tac; nothing of the force reaches f but through alpha."""
    torch.manual_seed(1)
    fusion = ForceGuidedAttentionFusion(5, 6, 3, FusionConfig(variant="paper", hidden_dim=4, heads=1)).eval()
    visual, tactile, force = torch.randn(2, 5), torch.randn(2, 6), torch.randn(2, 3)

    def g(x, net):  # Linear -> ReLU -> Linear
        return _linear(torch.relu(_linear(x, net[0])), net[2])

    e_f, e_pc, e_tac = g(force, fusion.force_proj), g(visual, fusion.visual_proj), g(tactile, fusion.tactile_proj)
    w_q, w_k, w_v = fusion.q.weight.T, fusion.k.weight.T, fusion.v.weight.T
    assert fusion.q.bias is None and fusion.k.bias is None and fusion.v.bias is None  # projection matrices
    q = e_f @ w_q
    score_pc = (q * (e_pc @ w_k)).sum(-1) / 2.0  # sqrt(d_k) = sqrt(4)
    score_tac = (q * (e_tac @ w_k)).sum(-1) / 2.0
    alpha_pc, alpha_tac = _softmax2(score_pc, score_tac)
    expected = alpha_pc[:, None] * (e_pc @ w_v) + alpha_tac[:, None] * (e_tac @ w_v)
    fused, info = fusion(visual, tactile, force)
    torch.testing.assert_close(fused, expected)
    torch.testing.assert_close(info["attention"], torch.stack([alpha_pc, alpha_tac], -1))
    # f lies on the segment between V_pc and V_tac whatever the force: the force only moves the weights.
    other, _ = fusion(visual, tactile, force * 10)
    v_pc, v_tac = e_pc @ w_v, e_tac @ w_v
    t = ((other - v_tac) * (v_pc - v_tac)).sum(-1) / ((v_pc - v_tac) ** 2).sum(-1)
    torch.testing.assert_close(other, v_tac + t[:, None] * (v_pc - v_tac))


def test_released_fusion_is_the_decoder_layer_written_out_by_hand():
    """AdapTac's fuse_network.py (eval mode, 2 heads): Linear projections; per-head softmax; W_o; residual to the
    force query; LayerNorm; ReLU feed-forward; LayerNorm."""
    torch.manual_seed(2)
    cfg = FusionConfig(variant="released", hidden_dim=4, heads=2, feedforward_dim=6)
    fusion = ForceGuidedAttentionFusion(5, 6, 3, cfg).eval()
    visual, tactile, force = torch.randn(2, 5), torch.randn(2, 6), torch.randn(2, 3)
    query = _linear(force, fusion.force_proj)
    tokens = [_linear(visual, fusion.visual_proj), _linear(tactile, fusion.tactile_proj)]
    q = _linear(query, fusion.q)
    k = [_linear(t, fusion.k) for t in tokens]
    v = [_linear(t, fusion.v) for t in tokens]
    heads, alphas = [], []
    for h in (slice(0, 2), slice(2, 4)):
        score = [(q[:, h] * kk[:, h]).sum(-1) / math.sqrt(2) for kk in k]
        a_pc, a_tac = _softmax2(*score)
        alphas.append(torch.stack([a_pc, a_tac], -1))
        heads.append(a_pc[:, None] * v[0][:, h] + a_tac[:, None] * v[1][:, h])
    attended = _linear(torch.cat(heads, -1), fusion.out)

    def layer_norm(x, norm):
        mean, var = x.mean(-1, keepdim=True), x.var(-1, unbiased=False, keepdim=True)
        return (x - mean) / torch.sqrt(var + norm.eps) * norm.weight + norm.bias

    x = layer_norm(query + attended, fusion.norm1)
    ff = _linear(torch.relu(_linear(x, fusion.ff[0])), fusion.ff[3])
    expected = layer_norm(x + ff, fusion.norm2)
    fused, info = fusion(visual, tactile, force)
    torch.testing.assert_close(fused, expected)
    torch.testing.assert_close(info["attention"], torch.stack(alphas, 1).mean(1))


def test_foar_gate_follows_its_own_classifier_on_contact_and_no_contact_inputs():
    gate = ContactGatingFusion(8, 120 * 3, FOAR_TINY.contact_gating)
    visual, tactile = torch.randn(2, 8), torch.randn(2, 8)
    taxels, net = torch.randn(2, 120, 3), torch.randn(2, 3)
    image = torch.randint(0, 256, (2, 3, 32, 32), dtype=torch.uint8)
    for bias, expected in ((40.0, tactile), (-40.0, gate.no_contact.detach().expand(2, 8))):
        with torch.no_grad():
            gate.head.bias.fill_(bias)  # the classifier saturates: p = 1 (contact) or p = 0 (no contact)
        fused, info = gate(visual, tactile, taxels, net, image)
        torch.testing.assert_close(fused[:, :8], visual)
        torch.testing.assert_close(fused[:, 8:], expected)
        assert bool((info["contact_probability"] > 0.5).all()) == (bias > 0)


def test_foar_classifier_learns_contact_from_its_inputs_and_its_bce_trains_no_shared_encoder():
    torch.manual_seed(0)
    model = AdapTacPolicy(FOAR_TINY)
    batch = make_batch(FOAR_TINY, n=4, seed=3)  # samples 0 and 2 in contact (12 N scale), 1 and 3 not
    labels = model.contact_labels(batch)
    assert labels.tolist() == [True, False, True, False]
    visual, tactile = model.encode(batch)
    _, info = model._fuse(visual, tactile, None, batch)
    ContactGatingFusion.loss(info["contact_logit"], labels).backward()
    shared = list(model.vision.parameters()) + list(model.tactile.parameters())
    assert all(p.grad is None or not p.grad.any() for p in shared)  # FoAR's classifier has its own inputs
    assert any(p.grad is not None and p.grad.any() for p in model.fusion.taxel_branch.parameters())
    opt = torch.optim.Adam(model.fusion.parameters(), lr=1e-2)
    for _ in range(60):
        opt.zero_grad()
        logit = model.fusion.contact_logit(batch["tactile"][..., 9:12], model._scaled(batch["obs_net_force"]),
                                           batch["classifier_image"])
        ContactGatingFusion.loss(logit, labels).backward()
        opt.step()
    p = torch.sigmoid(logit.detach())
    assert bool((p[labels] > 0.9).all() and (p[~labels] < 0.1).all()), p


def test_foar_classifier_logit_depends_on_the_image_and_its_bce_trains_the_resnet():
    """FoAR's head reads [ResNet18(image) 512, force branches]: another image, another logit; the BCE's gradient
    reaches the RGB trunk (FoAR trains it with the classifier) and still no shared encoder."""
    torch.manual_seed(0)
    model = AdapTacPolicy(FOAR_TINY)
    assert model.fusion.head.in_features == 512 + 16 + 16  # ResNet18 + taxel MLP + net-force MLP widths
    batch = make_batch(FOAR_TINY, n=4, seed=5)
    assert batch["classifier_image"].shape == (4, 3, 32, 32) and batch["classifier_image"].dtype == torch.uint8
    visual, tactile = model.encode(batch)
    _, info = model._fuse(visual, tactile, None, batch)
    other = dict(batch, classifier_image=255 - batch["classifier_image"])
    _, other_info = model._fuse(visual, tactile, None, other)
    assert (info["contact_logit"] - other_info["contact_logit"]).abs().min() > 1e-4
    ContactGatingFusion.loss(info["contact_logit"], model.contact_labels(batch)).backward()
    trunk = model.fusion.image_encoder
    for name in ("conv1", "layer1.0.conv1", "layer4.1.conv2"):
        assert trunk.get_submodule(name).weight.grad.abs().sum() > 0, name
    shared = list(model.vision.parameters()) + list(model.tactile.parameters())
    assert all(p.grad is None or not p.grad.any() for p in shared)
    # the image has to come with the batch, at the model's size and as uint8
    with pytest.raises(KeyError, match="classifier_image"):
        model.compute_loss({k: v for k, v in batch.items() if k != "classifier_image"})
    with pytest.raises(ValueError, match="image_size"):
        model.compute_loss(dict(batch, classifier_image=torch.zeros(4, 3, 64, 64, dtype=torch.uint8)))
    # without the RGB branch the classifier is the force MLPs alone and no image is asked for
    forces_only = dataclasses.replace(FOAR_TINY, contact_gating=dataclasses.replace(FOAR_TINY.contact_gating,
                                                                                    image_size=None))
    assert AdapTacPolicy(forces_only).fusion.image_encoder is None and forces_only.classifier_image_size is None


def test_foar_contact_labels_use_the_task_threshold_and_skip_padded_frames():
    model = AdapTacPolicy(FOAR_TINY)
    h = FOAR_TINY.force_head.future_horizon
    batch = {
        "obs_net_force": torch.tensor([[0.0, 0.0, 9.0], [0.0, 0.0, 1.0], [0.0, 0.0, 1.0], [0.0, 0.0, 1.0]]),
        "future_net_force": torch.zeros(4, h, 3),
        "future_net_force_is_pad": torch.zeros(4, h, dtype=torch.bool),
    }
    batch["future_net_force"][1, -1] = torch.tensor([6.0, 6.0, 0.0])  # |F| = 8.5 N > 8 N
    batch["future_net_force"][3, -1] = torch.tensor([6.0, 6.0, 0.0])
    batch["future_net_force_is_pad"][3, -1] = True  # ... but past the episode end / without a valid reading
    assert model.contact_labels(batch).tolist() == [True, True, False, False]
    lower = AdapTacPolicy(dataclasses.replace(FOAR_TINY, contact_gating=dataclasses.replace(
        FOAR_TINY.contact_gating, force_threshold_newton=0.5)))
    assert lower.contact_labels(batch).tolist() == [True, True, True, True]
    unset = AdapTacPolicy(dataclasses.replace(FOAR_TINY, contact_gating=dataclasses.replace(
        FOAR_TINY.contact_gating, force_threshold_newton=None)))
    with pytest.raises(ValueError, match="force_threshold_newton"):
        unset.compute_loss(make_batch(FOAR_TINY))


# ------------------------------------------------------------------------------------- diffusion heads
def test_unet_shapes_and_prepared_sampling_equals_plain_forward():
    torch.manual_seed(0)
    cfg = TINY.action_head
    unet = ConditionalUnet1D(25, 12, cfg).eval()
    x, t, cond = torch.randn(2, cfg.horizon, 25), torch.tensor([3, 70]), torch.randn(2, 12)
    assert unet(x, t, cond).shape == (2, cfg.horizon, 25)
    steps = torch.tensor([90, 50, 10])
    prepared = unet.prepare(cond, steps)
    for i, step in enumerate(steps):
        torch.testing.assert_close(unet.denoise(x, prepared[i]), unet(x, step.expand(2), cond), rtol=1e-5, atol=1e-5)


def test_force_transformer_is_causal_and_prepared_sampling_equals_plain_forward():
    torch.manual_seed(0)
    cfg = dataclasses.replace(TINY.force_head, attention_dropout=0.0)
    den = TransformerDenoiser(3, 5, 10, 1, cfg).eval()
    x, t, cond = torch.randn(2, 5, 3), torch.tensor([5, 60]), torch.randn(2, 1, 10)
    out = den(x, t, cond)
    assert out.shape == (2, 5, 3)
    later = x.clone()
    later[:, 3:] += 1.0
    changed = den(later, t, cond)
    torch.testing.assert_close(changed[:, :3], out[:, :3])  # steps 0..2 do not see steps 3, 4
    assert (changed[:, 3:] - out[:, 3:]).abs().max() > 1e-4
    steps = torch.tensor([80, 20])
    prepared = den.prepare(cond, steps)
    for i, step in enumerate(steps):
        torch.testing.assert_close(den.denoise(x, prepared[i]), den(x, step.expand(2), cond), rtol=1e-5, atol=1e-5)


def test_multihead_attention_is_torchs_with_the_same_parameters_and_results(monkeypatch):
    monkeypatch.setattr(fast_ops, "PACKED_MIN_WEIGHT_ELEMENTS", 0)  # the packed path for these small projections
    torch.manual_seed(0)
    stock = torch.nn.MultiheadAttention(32, 4, batch_first=True)
    torch.manual_seed(0)
    ours = MultiheadAttention(32, 4)
    assert stock.state_dict().keys() == ours.state_dict().keys()
    for key, value in stock.state_dict().items():  # same initialisation, draw for draw
        torch.testing.assert_close(ours.state_dict()[key], value)
    stock.eval(), ours.eval()
    x, memory = torch.randn(2, 6, 32), torch.randn(2, 9, 32)
    padding = torch.zeros(2, 9, dtype=torch.bool)
    padding[0, 5:] = True
    for mode in (torch.inference_mode, torch.enable_grad):
        with mode():
            torch.testing.assert_close(ours(x, x, memory[:, :6]), stock(x, x, memory[:, :6])[0], rtol=1e-5, atol=1e-5)
            expected = stock(x, memory + 1, memory, key_padding_mask=padding)[0]
            torch.testing.assert_close(
                ours(x, memory + 1, memory, key_padding_mask=padding), expected, rtol=1e-5, atol=1e-5
            )


def _dropout_free(module: torch.nn.Module) -> torch.nn.Module:
    for m in module.modules():
        if isinstance(m, torch.nn.Dropout):
            m.p = 0.0
        if isinstance(m, MultiheadAttention) or hasattr(m, "dropout") and isinstance(m.dropout, float):
            m.dropout = 0.0
    return module


def test_full_size_heads_and_readout_fast_inference_equals_the_training_computation():
    """Eval under inference_mode takes the packed / fused / module-call-free paths; train mode with gradients
    (dropout off) takes the stock ones. They must agree for the full-size shapes the benchmark times."""
    torch.manual_seed(0)
    full = policy_config("ours", size="full")
    unet = _dropout_free(ConditionalUnet1D(25, full.condition_dim, full.action_head))
    x, t, cond = torch.randn(1, full.action_head.horizon, 25), torch.tensor([37]), torch.randn(1, full.condition_dim)
    cases = [(unet, (x, t, cond))]
    fh = full.force_head
    den = _dropout_free(TransformerDenoiser(3, fh.future_horizon, 1024, 1, fh))
    cases.append((den, (torch.randn(1, fh.future_horizon, 3), torch.tensor([61]), torch.randn(1, 1, 1024))))
    readout = _dropout_free(ReadoutTransformer(full.vision.readout))
    padding = torch.zeros(1, 22, dtype=torch.bool)
    padding[0, 19:] = True
    cases.append((readout, (torch.randn(1, 22, 512), torch.randn(1, 22, 512), padding)))
    for module, args in cases:
        reference = module.train()(*args).detach()
        with torch.inference_mode():
            fast = module.eval()(*args)
        torch.testing.assert_close(fast, reference, rtol=1e-4, atol=1e-4)


class CountingDenoiser(torch.nn.Module):
    def __init__(self, inner):
        super().__init__()
        self.inner, self.calls = inner, 0

    def prepare(self, cond, timesteps):
        self.timesteps = timesteps.tolist()
        return self.inner.prepare(cond, timesteps)

    def denoise(self, sample, context):
        self.calls += 1
        return self.inner.denoise(sample, context)


class OffsetDenoiser(torch.nn.Module):
    """A denoiser whose output is shifted by a constant (prepared-sampling interface included)."""

    def __init__(self, inner, offset: float):
        super().__init__()
        self.inner, self.offset = inner, offset

    def prepare(self, cond, timesteps):
        return self.inner.prepare(cond, timesteps)

    def denoise(self, sample, context):
        return self.inner.denoise(sample, context) + self.offset

    def forward(self, sample, timestep, cond):
        return self.inner(sample, timestep, cond) + self.offset


@pytest.mark.parametrize("prediction", ["epsilon", "sample"])
def test_ddim_sampling_runs_twenty_steps_and_loss_returns_clean_estimate(prediction):
    torch.manual_seed(0)
    diffusion = DiffusionConfig(prediction_type=prediction)
    counting = CountingDenoiser(ConditionalUnet1D(25, 12, TINY.action_head))
    head = DiffusionHead(counting, TINY.action_head.horizon, 25, diffusion)
    assert head.scheduler.config.num_train_timesteps == 100
    assert head.scheduler.config.beta_schedule == "squaredcos_cap_v2"
    sample = head.sample(torch.randn(2, 12))
    assert sample.shape == (2, TINY.action_head.horizon, 25) and counting.calls == 20
    assert counting.timesteps == sorted(counting.timesteps, reverse=True) and len(set(counting.timesteps)) == 20
    assert sample.abs().max() <= 1.0 + 1e-6  # clip_sample: the final DDIM step returns the clipped x0
    # A denoiser whose every estimate is far out of range: clipped sampling still ends inside [-1, 1] ...
    far = DiffusionHead(OffsetDenoiser(counting.inner, 50.0), TINY.action_head.horizon, 25, diffusion)
    assert far.sample(torch.randn(2, 12)).abs().max() <= 1.0 + 1e-6
    # ... and without clipping it does not (the check above is not vacuous).
    unclipped = dataclasses.replace(diffusion, clip_sample=False)
    far = DiffusionHead(OffsetDenoiser(counting.inner, 50.0), TINY.action_head.horizon, 25, unclipped)
    assert far.sample(torch.randn(2, 12)).abs().max() > 2.0
    target = torch.rand(2, TINY.action_head.horizon, 25) * 2 - 1
    head.denoiser = counting.inner
    loss, x0 = head.loss(target, torch.randn(2, 12))
    assert torch.isfinite(loss) and x0.shape == target.shape
    with pytest.raises(ValueError, match="diffusion target"):
        head.loss(target[:, :3], torch.randn(2, 12))


def test_future_force_head_shapes():
    cfg = TINY.force_head
    head = DiffusionHead(TransformerDenoiser(3, cfg.future_horizon, 20, 1, cfg), cfg.future_horizon, 3, cfg.diffusion)
    cond = torch.randn(4, 1, 20)
    loss, x0 = head.loss(torch.randn(4, cfg.future_horizon, 3), cond)
    assert x0.shape == (4, cfg.future_horizon, 3) and torch.isfinite(loss)
    assert head.eval().sample(cond).shape == (4, cfg.future_horizon, 3)


# --------------------------------------------------------------------------------------------- vision
def test_positional_encoding_and_tokens():
    pe = SparsePositionalEncoding(12, 800, 10000.0)
    pos = pe(torch.tensor([[0, 0, 0], [1, -2, 3], [1000, 0, 0]]))
    assert pos.shape == (3, 12)
    # x uses dims 0..3: (sin, cos) pairs of (p + 400) / 10000 ** (2 * (i // 2) / 4).
    p = 401.0
    expected_x = torch.tensor([p, p, p / 100.0, p / 100.0])
    torch.testing.assert_close(
        pos[1, :4], torch.stack([expected_x[0].sin(), expected_x[1].cos(), expected_x[2].sin(), expected_x[3].cos()])
    )
    torch.testing.assert_close(pos[2], pe(torch.tensor([[399, 0, 0]]))[0])  # clamped to the range
    coords = torch.tensor([[0, 0, 0, 0], [0, 32, 0, 0], [1, 0, 0, 0], [0, 64, 0, 0]], dtype=torch.int32)
    x = SparseTensor.from_coords(coords, torch.arange(4.0)[:, None].repeat(1, 12), batch_size=2)
    tokens, positions, padding = tokenize(x, 2, pe, trim=False)
    assert tokens.shape == (2, 2, 12) and padding.tolist() == [[False, False], [False, True]]
    assert tokens[0, :, 0].tolist() == [0.0, 1.0] and tokens[1, 0, 0] == 2.0  # per-sample order, cap of 2
    with pytest.raises(ValueError, match="empty point cloud"):
        tokenize(SparseTensor.from_coords(coords[:2], torch.zeros(2, 12), batch_size=2), 4, pe)


def test_visual_encoder_output_and_token_trimming_is_exact():
    torch.manual_seed(0)
    enc = VisualEncoder(TINY.vision).eval()
    batch = make_batch(TINY, n=2)
    cloud = SparseTensor.from_coords(batch["cloud_coords"], batch["cloud_feats"], batch_size=2)
    readout = enc(cloud)
    assert readout.shape == (2, TINY.vision.readout.hidden_dim)
    out = enc.backbone(cloud)
    assert out.stride == 32 and out.num_channels == TINY.vision.encoder.output_dim
    tokens, pos, pad = tokenize(out, enc.max_tokens, enc.position_encoding, trim=False)
    torch.testing.assert_close(enc.transformer(tokens, pos, pad), readout, rtol=1e-5, atol=1e-5)
    with pytest.raises(ValueError, match="input_dim"):
        enc.backbone(SparseTensor.from_coords(cloud.coords, torch.zeros(len(cloud), 6), batch_size=2))


# ---------------------------------------------------------------------------------------- full policy
@pytest.mark.parametrize("variant", sorted(VARIANTS))
def test_every_variant_builds_runs_and_its_loss_decreases_on_a_fixed_batch(variant):
    torch.manual_seed(0)
    cfg = tiny_variant(variant)
    model = AdapTacPolicy(cfg)
    batch = make_batch(cfg, n=4, seed=1)
    opt = torch.optim.AdamW(model.optimizer_param_groups(), lr=2e-3)
    for group in opt.param_groups:
        group["lr"] = 2e-3  # the tactile encoder's 1e-5 is too slow for a handful of steps
    losses = []
    for _ in range(8):
        torch.manual_seed(123)  # same noise, timesteps and dropout every step: a fixed objective
        loss, metrics = model.compute_loss(batch, generator=torch.Generator().manual_seed(7))
        assert torch.isfinite(loss) and "action_loss" in metrics
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(loss.item())
    assert losses[-1] < 0.8 * losses[0], losses
    model.eval()
    action, info = model.predict_action(batch, generator=torch.Generator().manual_seed(0))
    assert action.shape == (4, cfg.action_head.horizon, 25) and torch.isfinite(action).all()
    if cfg.fusion == "force_attention":
        torch.testing.assert_close(info["attention"].sum(-1), torch.ones(4))
    else:
        assert info["attention"] is None
    if cfg.force_target == "none":
        assert info["predicted_force"] is None
    else:
        assert info["predicted_force"].shape == (4, cfg.force_horizon, 3)
    if cfg.fusion == "contact_gating":
        assert info["contact_probability"].shape == (4,)


def test_policy_metrics_and_missing_inputs():
    model = AdapTacPolicy(TINY)
    batch = make_batch(TINY)
    _, metrics = model.compute_loss(batch)
    assert {"loss", "action_loss", "force_loss", "attention_tactile"} <= set(metrics)
    for key, message in [("tactile", "tactile"), ("obs_net_force", "obs_net_force"), ("action", "action")]:
        broken = {k: v for k, v in batch.items() if k != key}
        with pytest.raises(KeyError, match=message):
            model.compute_loss(broken)
    with pytest.raises(ValueError, match="future_net_force must be"):
        model.compute_loss({**batch, "future_net_force": batch["future_net_force"][:, :2]})
    # Inference needs neither actions nor future forces.
    obs = {k: v for k, v in batch.items() if k not in ("action", "future_net_force")}
    model.eval()
    action, info = model.predict_action(obs)
    assert info["predicted_force"].shape == (3, TINY.force_head.future_horizon, 3)


def test_guide_force_uses_the_prediction_only_where_the_variant_says_so():
    torch.manual_seed(0)
    batch = make_batch(TINY)
    for variant, uses_prediction in [("ours", True), ("ours_wo_ffg_w_ofg", False), ("ours_wo_ffpg", False)]:
        model = AdapTacPolicy(policy_config(variant, size="tiny")).eval()
        a = model.predict_action(batch, generator=torch.Generator().manual_seed(0))[1]["attention"]
        if model.force_head is not None:
            with torch.no_grad():
                model.force_head.denoiser.head.bias.add_(5.0)  # shift every predicted force
        b = model.predict_action(batch, generator=torch.Generator().manual_seed(0))[1]["attention"]
        assert ((a - b).abs().max() > 1e-4) == uses_prediction, variant


class GuideRecorder:
    """Wraps a fusion's forward and keeps the guide force it is given."""

    def __init__(self, fusion):
        self.forward, self.guides = fusion.forward, []
        fusion.forward = self

    def __call__(self, visual, tactile, guide):
        self.guides.append(guide.detach().clone())
        return self.forward(visual, tactile, guide)


def test_the_guide_force_is_the_same_in_training_and_in_inference():
    """One guide path: training feeds the fusion the force head's clipped DDIM sample, as inference does (not the
    loss's unclipped one-step x0 estimate)."""
    torch.manual_seed(0)
    model = AdapTacPolicy(TINY)
    batch = make_batch(TINY, n=3)
    cond = torch.cat(model.encode(batch), dim=-1)[:, None].detach()
    train_guide = model.force_guide(cond, torch.Generator().manual_seed(5))
    assert model.force_head.training  # the sampling ran in eval mode and restored the mode
    model.eval()
    torch.testing.assert_close(model.force_guide(cond, torch.Generator().manual_seed(5)), train_guide)
    # Every estimate of the force head far out of range (contact beyond the scale): both paths clip to the
    # sampler's range, so training and inference feed the fusion exactly the same guide.
    with torch.no_grad():
        model.force_head.denoiser.head.bias.add_(5.0)
    recorder = GuideRecorder(model.fusion)
    model.train()
    model.compute_loss(batch)
    model.eval()
    model.predict_action(batch)
    trained, served = recorder.guides
    torch.testing.assert_close(trained, served)
    torch.testing.assert_close(trained[:, 3:], torch.ones_like(trained[:, 3:]))  # clipped at +1
    torch.testing.assert_close(trained[:, :3], batch["obs_net_force"] / TINY.net_force_scale_newton)


class CapturedOutput:
    """Forward hook keeping a module's output with its gradient (what the loss does with each frame)."""

    def __init__(self, module):
        self.outputs = []
        module.register_forward_hook(self)

    def __call__(self, module, inputs, output):
        output.retain_grad()
        self.outputs.append(output)


@pytest.mark.parametrize("prediction", ["epsilon", "sample"])
def test_padding_flags_change_the_loss_exactly_where_frames_are_padded(prediction):
    torch.manual_seed(0)
    diffusion = dataclasses.replace(TINY.action_head.diffusion, prediction_type=prediction)
    head = DiffusionHead(ConditionalUnet1D(25, 12, TINY.action_head), TINY.action_head.horizon, 25, diffusion)
    captured = CapturedOutput(head.denoiser)
    h = TINY.action_head.horizon
    target, cond = torch.rand(2, h, 25) * 2 - 1, torch.randn(2, 12)
    is_pad = torch.zeros(2, h, dtype=torch.bool)
    is_pad[0, 5:] = True
    is_pad[1, 7:] = True
    loss, _ = head.loss(target, cond, torch.Generator().manual_seed(3), is_pad=is_pad)
    loss.backward()
    out = captured.outputs[-1]
    # By hand: the squared error of the denoiser's output, averaged over the real frames only.
    g = torch.Generator().manual_seed(3)
    noise = torch.randn(target.shape, generator=g)
    reference = target if prediction == "sample" else noise
    torch.testing.assert_close(loss, ((out - reference) ** 2)[~is_pad].mean())
    assert not out.grad[is_pad].any()  # a padded frame contributes nothing ...
    assert bool((out.grad[~is_pad].abs().sum(-1) > 0).all())  # ... every real frame does
    unmasked, _ = head.loss(target, cond, torch.Generator().manual_seed(3))
    torch.testing.assert_close(unmasked, ((captured.outputs[-1] - reference) ** 2).mean())
    assert not torch.allclose(unmasked, loss)
    nothing_real, _ = head.loss(target, cond, torch.Generator().manual_seed(3), is_pad=torch.ones_like(is_pad))
    assert nothing_real == 0.0  # zero, not NaN
    with pytest.raises(ValueError, match="padding flags"):
        head.loss(target, cond, is_pad=is_pad[:, :3])


def test_the_policy_losses_skip_padded_action_frames_and_padded_future_forces():
    torch.manual_seed(0)
    model = AdapTacPolicy(TINY)
    actions, forces = CapturedOutput(model.action_head.denoiser), CapturedOutput(model.force_head.denoiser)
    batch = make_batch(TINY, n=3)
    h_a, h_f = TINY.action_head.horizon, TINY.force_head.future_horizon
    batch["action_is_pad"] = torch.zeros(3, h_a, dtype=torch.bool)
    batch["action_is_pad"][0, -3:] = True
    batch["future_net_force_is_pad"] = torch.zeros(3, h_f, dtype=torch.bool)
    batch["future_net_force_is_pad"][1, -1] = True  # e.g. an invalid reading, stored as 0 N
    loss, _ = model.compute_loss(batch)
    loss.backward()
    for captured, pad in ((actions, batch["action_is_pad"]), (forces, batch["future_net_force_is_pad"])):
        (out,) = captured.outputs  # the loss's one denoiser call (the guide's sampling runs without gradient)
        assert not out.grad[pad].any() and bool((out.grad[~pad].abs().sum(-1) > 0).all())


def test_collate_checks_keys():
    g = torch.Generator().manual_seed(0)
    samples = [make_sample(TINY, g), make_sample(TINY, g)]
    batch = collate(samples)
    assert batch["batch_size"] == 2 and batch["cloud_coords"].shape[1] == 4
    expected = np.concatenate([np.column_stack([np.full(len(s["cloud_coords"]), i), s["cloud_coords"]])
                               for i, s in enumerate(samples)])
    np.testing.assert_array_equal(batch["cloud_coords"].numpy(), expected)  # batch column, then each sample's rows
    np.testing.assert_array_equal(batch["cloud_feats"].numpy(), np.concatenate([s["cloud_feats"] for s in samples]))
    assert batch["tactile"].shape == (2, 120, 12) and batch["action"].shape == (2, TINY.action_head.horizon, 25)
    del samples[1]["tactile"]
    with pytest.raises(KeyError, match="tactile"):
        collate(samples)
    with pytest.raises(ValueError, match="empty"):
        collate([])


# -------------------------------------------------------------------------------------------------- EMA
def test_ema_schedule_and_batchnorm_statistics_are_averaged_with_the_weights():
    cfg = EMAConfig()
    assert ema_decay(0, cfg) == 0.0 and ema_decay(1, cfg) == 0.0
    assert ema_decay(2, cfg) == pytest.approx(1 - 2**-0.75)
    assert ema_decay(10**9, cfg) == cfg.max_decay
    model = torch.nn.Sequential(torch.nn.Linear(3, 3), torch.nn.BatchNorm1d(3))
    ema = EMA(model, cfg)
    start = model[0].weight.detach().clone()
    history = []
    for _ in range(3):
        with torch.no_grad():
            model[0].weight.add_(1.0)
            model[1].weight.add_(1.0)
        model(torch.randn(8, 3) * (1 + len(history)))  # moves the BN running statistics
        ema.update(model)
        history.append({n: getattr(ema.module[1], n).detach().clone() for n in ("weight", "running_mean",
                                                                               "running_var")})
    # Linear weight: copy at the first two updates, then averaged (lags behind the model).
    lagged = ema.module[0].weight
    assert bool((lagged < model[0].weight).all()) and bool((lagged > start + 2.0 - 1e-6).all())
    # BatchNorm: the affine parameters AND the running statistics are averaged with the same decay, so the served
    # statistics belong to the averaged weights' history, not to the live weights.
    decay = ema_decay(2, cfg)
    for name in ("weight", "running_mean", "running_var"):
        live, averaged = getattr(model[1], name), getattr(ema.module[1], name)
        previous = history[1][name]  # the EMA value after the second update (a copy of the live one then)
        torch.testing.assert_close(averaged, decay * previous + (1 - decay) * live)
        assert not torch.allclose(averaged, live)
    assert int(ema.module[1].num_batches_tracked) == int(model[1].num_batches_tracked) == 3  # integers copied
    assert ema.step == 3


def test_full_size_ours_trains_and_predicts_on_a_small_batch():
    """The released widths wire up end to end (15360 -> 512 reducer, 33-value guide, 512 condition, 25-D actions)."""
    torch.manual_seed(0)
    cfg = policy_config("ours")
    model = AdapTacPolicy(cfg)
    batch = make_batch(cfg, n=2)
    loss, metrics = model.compute_loss(batch)
    loss.backward()
    assert torch.isfinite(loss) and model.fusion.force_proj[0].in_features == 3 * (1 + cfg.force_head.future_horizon)
    model.eval()
    action, info = model.predict_action(batch)
    assert action.shape == (2, 20, 25) and info["attention"].shape == (2, 2)
    assert info["predicted_force"].shape == (2, cfg.force_head.future_horizon, 3)


def test_latency_benchmark_quick_run(tmp_path, monkeypatch):
    import importlib.util
    import sys
    from pathlib import Path

    path = Path(__file__).resolve().parents[1] / "benchmarks" / "policy_latency.py"
    spec = importlib.util.spec_from_file_location("policy_latency", path)
    bench = importlib.util.module_from_spec(spec)
    monkeypatch.setitem(sys.modules, "policy_latency", bench)  # dataclasses look their module up there
    spec.loader.exec_module(bench)
    out = tmp_path / "latency.json"
    report = bench.main(["--quick", "--voxels", "3000", "--repeats", "2", "--json", str(out)])
    assert report["voxels"] == 3000 and json.loads(out.read_text())["timings_ms"] == report["timings_ms"]
    coords, feats = bench.synthetic_cloud(3000)
    assert len(coords) == 3000 and len(torch.unique(coords, dim=0)) == 3000
    # The figures describe the model it says it measured: its parameter count and the tokens of this cloud.
    torch.manual_seed(0)
    model = AdapTacPolicy(TINY).eval()
    assert report["parameters_M"] == pytest.approx(sum(p.numel() for p in model.parameters()) / 1e6)
    with torch.no_grad():
        tokens = model.vision.backbone(SparseTensor.from_coords(
            torch.cat([torch.zeros(len(coords), 1, dtype=torch.int32), coords.int()], 1), feats, batch_size=1))
    assert report["stride32_tokens"] == len(tokens)
    for name, timing in report["timings_ms"].items():
        assert 0 < timing["min_ms"] <= timing["median_ms"] <= timing["p90_ms"] < math.inf, name
