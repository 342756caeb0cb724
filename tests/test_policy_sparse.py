"""Sparse 3D convolution (policy.sparse) against dense torch.nn.Conv3d and brute-force references."""

from __future__ import annotations

import numpy as np
import pytest
import torch
import torch.nn.functional as F
from hypothesis import given, settings
from hypothesis import strategies as st

from policy.sparse import (
    SPCONV_AVAILABLE,
    CoordinateIndex,
    CoordinateManager,
    SparseBatchNorm,
    SparseConv3d,
    SparsePool3d,
    SparseTensor,
    batch_voxelize,
    decode,
    encode,
    fast_ops,
    global_pool,
    sparse_collate,
    voxelize,
)
from policy.sparse import tensor as sparse_tensor
from policy.sparse.hashing import MAX_ABS_INPUT_COORDINATE, NOT_FOUND

DEVICES = ["cpu"] + (["cuda"] if torch.cuda.is_available() else [])
SETTINGS = dict(max_examples=20, deadline=None)


def random_sparse(seed: int, batch: int, size: int, density: float, channels: int, device="cpu", offset=0):
    """Random unique voxels in [offset, offset + size)^3 per sample and random features."""
    g = torch.Generator().manual_seed(seed)
    coords = []
    for b in range(batch):
        occupied = torch.rand(size, size, size, generator=g) < density
        occupied.view(-1)[torch.randint(0, size**3, (1,), generator=g)] = True  # never empty
        xyz = torch.nonzero(occupied) + offset
        coords.append(torch.cat([torch.full((len(xyz), 1), b), xyz], 1))
    coords = torch.cat(coords).to(torch.int32)
    # Shuffle rows: nothing may rely on the input being sorted.
    coords = coords[torch.randperm(len(coords), generator=g)]
    feats = torch.randn(len(coords), channels, generator=g)
    return coords.to(device), feats.to(device)


def to_dense(coords: torch.Tensor, feats: torch.Tensor, batch: int, size: int, stride: int = 1, origin: int = 0):
    """Scatter sparse rows into a dense (B, C, S, S, S) grid (coords / stride - origin)."""
    dense = feats.new_zeros(batch, feats.shape[1], size, size, size)
    grid = (coords[:, 1:].long() // stride) - origin
    dense[coords[:, 0].long(), :, grid[:, 0], grid[:, 1], grid[:, 2]] = feats
    return dense


def dense_at(dense: torch.Tensor, coords: torch.Tensor, stride: int, origin: int = 0) -> torch.Tensor:
    grid = torch.div(coords[:, 1:].long(), stride, rounding_mode="floor") - origin
    return dense[coords[:, 0].long(), :, grid[:, 0], grid[:, 1], grid[:, 2]]


def dense_weight(conv: SparseConv3d) -> torch.Tensor:
    k = conv.kernel_size
    return conv.weight.detach().reshape(conv.out_channels, k, k, k, conv.in_channels).permute(0, 4, 1, 2, 3)


# ----------------------------------------------------------------------------------------------- hashing
@given(st.integers(0, 2**31 - 1), st.integers(1, 200))
@settings(**SETTINGS)
def test_encode_decode_round_trip(seed, n):
    g = torch.Generator().manual_seed(seed)
    limit = MAX_ABS_INPUT_COORDINATE
    coords = torch.cat(
        [torch.randint(0, 4096, (n, 1), generator=g), torch.randint(-limit + 1, limit, (n, 3), generator=g)], 1
    ).to(torch.int32)
    assert torch.equal(decode(encode(coords)), coords)
    # Keys order like (batch, x, y, z) tuples.
    order = torch.argsort(encode(coords))
    as_tuples = sorted(range(n), key=lambda i: tuple(coords[i].tolist()))
    assert [tuple(coords[i].tolist()) for i in order.tolist()] == [tuple(coords[i].tolist()) for i in as_tuples]


@given(st.integers(0, 2**31 - 1))
@settings(**SETTINGS)
def test_index_lookup_finds_present_and_rejects_absent(seed):
    coords, _ = random_sparse(seed, batch=2, size=6, density=0.3, channels=1, offset=-3)
    index = CoordinateIndex(coords)
    rows = index.lookup(coords)
    assert torch.equal(rows, torch.arange(len(coords)))
    present = {tuple(c) for c in coords.tolist()}
    g = torch.Generator().manual_seed(seed + 1)
    queries = torch.cat([torch.randint(0, 3, (300, 1), generator=g), torch.randint(-5, 5, (300, 3), generator=g)], 1)
    found = index.lookup(queries)
    for q, r in zip(queries.tolist(), found.tolist()):
        if tuple(q) in present:
            assert coords[r].tolist() == q
        else:
            assert r == NOT_FOUND


def test_index_rejects_bad_coordinates():
    with pytest.raises(ValueError, match="duplicate voxel"):
        CoordinateIndex(torch.tensor([[0, 1, 2, 3], [0, 1, 2, 3]], dtype=torch.int32))
    with pytest.raises(TypeError, match="integer"):
        CoordinateIndex(torch.zeros(3, 4))
    with pytest.raises(ValueError, match="shape"):
        CoordinateIndex(torch.zeros(3, 3, dtype=torch.int32))
    with pytest.raises(ValueError, match="crop"):
        CoordinateIndex(torch.tensor([[0, MAX_ABS_INPUT_COORDINATE, 0, 0]], dtype=torch.int32))


# ------------------------------------------------------------------------------------------ voxelisation
@given(st.integers(0, 2**31 - 1), st.sampled_from([0.01, 0.05, 0.2]), st.sampled_from(["floor", "trunc"]))
@settings(**SETTINGS)
def test_voxelize_matches_brute_force(seed, voxel, rounding):
    rng = np.random.default_rng(seed)
    points = rng.uniform(-0.5, 0.5, size=(400, 3)).astype(np.float32)
    colours = rng.uniform(0, 1, size=(400, 3)).astype(np.float32)
    v = voxelize(torch.from_numpy(points), torch.from_numpy(colours), voxel, rounding)
    cells = np.floor(points / voxel) if rounding == "floor" else np.trunc(points / voxel)
    expected: dict[tuple, list] = {}
    for cell, colour in zip(map(tuple, cells.astype(int)), colours):
        expected.setdefault(cell, []).append(colour)
    assert len(v.coords) == len(expected)
    for coord, feat, count in zip(v.coords.tolist(), v.feats, v.counts.tolist()):
        members = np.array(expected[tuple(coord)])
        assert count == len(members)
        np.testing.assert_allclose(feat.numpy(), members.mean(0), rtol=1e-5, atol=1e-6)
    # Every point maps to the voxel that contains it.
    assert torch.equal(v.coords[v.inverse], torch.from_numpy(cells.astype(np.int32)))


def test_voxelize_trunc_merges_cells_around_zero_and_floor_does_not():
    points = torch.tensor([[-0.004, 0.0, 0.0], [0.004, 0.0, 0.0]])
    assert len(voxelize(points, None, 0.005, "trunc").coords) == 1
    assert len(voxelize(points, None, 0.005, "floor").coords) == 2


def test_voxelize_rejects_bad_input():
    with pytest.raises(ValueError, match="NaN"):
        voxelize(torch.tensor([[float("nan"), 0.0, 0.0]]), None, 0.01)
    with pytest.raises(ValueError, match="crop"):
        voxelize(torch.tensor([[1e4, 0.0, 0.0]]), None, 0.005)
    with pytest.raises(ValueError, match="positive"):
        voxelize(torch.zeros(2, 3), None, 0.0)


def test_collate_and_batch_voxelize():
    a = voxelize(torch.rand(50, 3), None, 0.1)
    b = voxelize(torch.rand(80, 3) + 1.0, None, 0.1)
    coords, feats = sparse_collate([a.coords, b.coords], [a.feats, b.feats])
    assert coords.shape == (len(a.coords) + len(b.coords), 4)
    assert torch.equal(torch.bincount(coords[:, 0].long()), torch.tensor([len(a.coords), len(b.coords)]))
    x = batch_voxelize([torch.rand(50, 3), torch.rand(60, 3)], [None, None], 0.1)
    assert x.batch_size == 2 and x.num_channels == 3


# ---------------------------------------------------------------------------------- conv vs dense Conv3d
@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("algorithm", ["im2col", "gather_scatter"])
@given(
    seed=st.integers(0, 2**31 - 1),
    batch=st.integers(1, 2),
    size=st.integers(3, 7),
    density=st.floats(0.05, 0.6),
    c_in=st.integers(1, 4),
    c_out=st.integers(1, 4),
    kernel=st.sampled_from([1, 3, 5]),
)
@settings(**SETTINGS)
def test_submanifold_conv_equals_dense_conv3d(device, algorithm, seed, batch, size, density, c_in, c_out, kernel):
    coords, feats = random_sparse(seed, batch, size, density, c_in, device)
    x = SparseTensor.from_coords(coords, feats, batch_size=batch)
    conv = SparseConv3d(c_in, c_out, kernel, stride=1, bias=True, algorithm=algorithm).to(device)
    out = conv(x)
    assert torch.equal(out.coords, x.coords)  # submanifold: same sites, same order
    dense = F.conv3d(to_dense(coords, feats, batch, size), dense_weight(conv), conv.bias, padding=kernel // 2)
    torch.testing.assert_close(out.feats, dense_at(dense, out.coords, 1), rtol=1e-4, atol=1e-5)


@pytest.mark.parametrize("device", DEVICES)
@given(
    seed=st.integers(0, 2**31 - 1),
    batch=st.integers(1, 2),
    size=st.integers(2, 8),
    density=st.floats(0.05, 0.6),
    channels=st.integers(1, 3),
    kernel_stride=st.sampled_from([(3, 2), (2, 2), (1, 2), (3, 3)]),
    algorithm=st.sampled_from(["im2col", "gather_scatter"]),
    offset=st.integers(-9, 3),
)
@settings(**SETTINGS)
def test_strided_conv_equals_dense_conv3d(
    device, seed, batch, size, density, channels, kernel_stride, algorithm, offset
):
    kernel, stride = kernel_stride
    coords, feats = random_sparse(seed, batch, size, density, channels, device, offset=offset)
    x = SparseTensor.from_coords(coords, feats, batch_size=batch)
    conv = SparseConv3d(channels, 2, kernel, stride=stride, algorithm=algorithm).to(device)
    out = conv(x)
    assert out.stride == stride
    # Output sites: MinkowskiEngine's floor(c / s) * s of the input sites.
    expected = {(c[0], *(v // stride * stride for v in c[1:])) for c in coords.tolist()}
    assert {tuple(c) for c in out.coords.tolist()} == expected
    # Dense reference on a grid that starts at a multiple of the stride and has room for the kernel.
    origin = (offset // stride) * stride
    span = size + offset - origin + kernel + stride
    shifted = coords.clone()
    shifted[:, 1:] -= origin
    padding = kernel // 2 if kernel % 2 else 0
    dense = F.conv3d(to_dense(shifted, feats, batch, span), dense_weight(conv), stride=stride, padding=padding)
    out_shifted = out.coords.clone()
    out_shifted[:, 1:] -= origin
    torch.testing.assert_close(out.feats, dense_at(dense, out_shifted, stride), rtol=1e-4, atol=1e-5)


def test_conv_chain_across_tensor_strides_equals_dense():
    """A stride-2 conv followed by a submanifold and another stride-2 conv: offsets scale with the tensor stride."""
    coords, feats = random_sparse(7, batch=2, size=12, density=0.15, channels=2)
    x = SparseTensor.from_coords(coords, feats, batch_size=2)
    c1 = SparseConv3d(2, 3, 3, stride=2)
    c2 = SparseConv3d(3, 3, 3, stride=1)
    c3 = SparseConv3d(3, 2, 3, stride=2)
    out = c3(c2(c1(x)))
    assert out.stride == 4
    dense = to_dense(coords, feats, 2, 12)
    d1 = F.conv3d(dense, dense_weight(c1), stride=2, padding=1)
    # Dense equivalent of the sparse tensor at stride 2: only the active sites carry values.
    s1 = c1(x)
    d1_sparse = to_dense(s1.coords, dense_at(d1, s1.coords, 2), 2, d1.shape[-1], stride=2)
    d2 = F.conv3d(d1_sparse, dense_weight(c2), padding=1)
    s2 = c2(s1)
    d2_sparse = to_dense(s2.coords, dense_at(d2, s2.coords, 2), 2, d2.shape[-1], stride=2)
    d3 = F.conv3d(d2_sparse, dense_weight(c3), stride=2, padding=1)
    torch.testing.assert_close(out.feats, dense_at(d3, out.coords, 4), rtol=1e-4, atol=1e-5)


def test_conv_gradients_equal_dense_conv3d():
    coords, feats = random_sparse(3, batch=2, size=6, density=0.3, channels=3)
    feats.requires_grad_(True)
    conv = SparseConv3d(3, 4, 3, stride=2)
    out = conv(SparseTensor.from_coords(coords, feats, batch_size=2))
    target = torch.randn_like(out.feats)
    (out.feats * target).sum().backward()
    dense_in = to_dense(coords, feats.detach(), 2, 8).requires_grad_(True)
    w = dense_weight(conv).clone().requires_grad_(True)
    d = F.conv3d(dense_in, w, stride=2, padding=1)
    (dense_at(d, out.coords, 2) * target).sum().backward()
    torch.testing.assert_close(feats.grad, dense_at(dense_in.grad, coords, 1), rtol=1e-4, atol=1e-5)
    dense_w_grad = conv.weight.grad.reshape(4, 3, 3, 3, 3).permute(0, 4, 1, 2, 3)
    torch.testing.assert_close(dense_w_grad, w.grad, rtol=1e-4, atol=1e-5)


def test_kernel_maps_are_cached_and_grid_lookup_matches_sorted_search(monkeypatch):
    coords, feats = random_sparse(11, batch=2, size=9, density=0.2, channels=1, offset=-4)
    manager = CoordinateManager(coords, batch_size=2)
    grid_map = manager.kernel_map(1, 2, 3)
    assert manager.kernel_map(1, 2, 3) is grid_map
    assert manager.strided_set(1, 2) is manager.strided_set(1, 2)
    monkeypatch.setattr(sparse_tensor, "DENSE_GRID_MAX_CELLS", 0)  # force the searchsorted path
    fresh = CoordinateManager(coords, batch_size=2)
    for key in [(1, 1, 3), (1, 2, 3), (1, 2, 2), (1, 2, 1)]:
        torch.testing.assert_close(
            fresh.kernel_map(*key).neighbours, CoordinateManager(coords, 2).kernel_map(*key).neighbours
        )
    monkeypatch.undo()
    assert torch.equal(fresh.kernel_map(1, 2, 3).neighbours, grid_map.neighbours)


# --------------------------------------------------------------------------------------------- pooling
@pytest.mark.parametrize("mode", ["sum", "mean", "max"])
def test_pooling_equals_dense(mode):
    coords, feats = random_sparse(5, batch=2, size=8, density=0.3, channels=3)
    x = SparseTensor.from_coords(coords, feats, batch_size=2)
    out = SparsePool3d(2, 2, mode)(x)
    dense = to_dense(coords, feats, 2, 8)
    occupancy = to_dense(coords, torch.ones(len(coords), 1), 2, 8)
    if mode == "max":
        masked = torch.where(occupancy.bool().expand_as(dense), dense, torch.full_like(dense, -torch.inf))
        expected = F.max_pool3d(masked, 2, 2)
    else:
        expected = F.avg_pool3d(dense, 2, 2) * 8
        if mode == "mean":
            expected = expected / (F.avg_pool3d(occupancy, 2, 2) * 8).clamp(min=1)
    torch.testing.assert_close(out.feats, dense_at(expected, out.coords, 2), rtol=1e-5, atol=1e-5)


def test_global_pool():
    coords, feats = random_sparse(9, batch=3, size=5, density=0.3, channels=2)
    x = SparseTensor.from_coords(coords, feats, batch_size=3)
    b = coords[:, 0].long()
    for mode, ref in [("mean", torch.mean), ("sum", torch.sum), ("max", lambda t, dim: t.max(dim).values)]:
        expected = torch.stack([ref(feats[b == i], dim=0) for i in range(3)])
        torch.testing.assert_close(global_pool(x, mode), expected)


# ------------------------------------------------------------------------------------------ other layers
def test_batch_norm_inference_path_equals_batchnorm1d():
    coords, feats = random_sparse(2, batch=1, size=6, density=0.4, channels=5)
    x = SparseTensor.from_coords(coords, feats)
    bn = SparseBatchNorm(5, momentum=0.02)
    bn(x)  # update running statistics in training mode
    bn.bn.weight.data.uniform_(0.5, 2)
    bn.bn.bias.data.normal_()
    bn.eval()
    torch.testing.assert_close(bn(x).feats, bn.bn(feats))


def test_combining_tensors_with_different_coordinates_fails():
    c1, f1 = random_sparse(1, 1, 4, 0.5, 2)
    c2, f2 = random_sparse(2, 1, 4, 0.5, 2)
    a, b = SparseTensor.from_coords(c1, f1), SparseTensor.from_coords(c2, f2)
    with pytest.raises(ValueError, match="different coordinate sets"):
        a + b
    with pytest.raises(ValueError, match="weight must be"):
        SparseConv3d(3, 2)(a)


@pytest.fixture
def packed_everywhere(monkeypatch):
    """Small test layers take the packed path too (by default it starts at 256 x 256 weights)."""
    monkeypatch.setattr(fast_ops, "PACKED_MIN_WEIGHT_ELEMENTS", 0)


def test_cpu_inference_fast_paths_equal_stock_modules(packed_everywhere):
    torch.manual_seed(0)
    for stock, fast, x in [
        (torch.nn.Linear(40, 24), fast_ops.Linear(40, 24), torch.randn(7, 40)),
        (torch.nn.Conv1d(16, 32, 5, padding=2), fast_ops.Conv1d(16, 32, 5, padding=2), torch.randn(2, 16, 10)),
        (torch.nn.Conv1d(16, 16, 3, 2, 1), fast_ops.Conv1d(16, 16, 3, 2, 1), torch.randn(2, 16, 10)),
        (torch.nn.ConvTranspose1d(16, 8, 4, 2, 1), fast_ops.ConvTranspose1d(16, 8, 4, 2, 1), torch.randn(2, 16, 5)),
    ]:
        fast.load_state_dict(stock.state_dict())
        with torch.no_grad():
            torch.testing.assert_close(fast(x), stock(x), rtol=1e-5, atol=1e-5)
        # With gradients recorded the stock implementation runs and backpropagates.
        out = fast(x.requires_grad_(True))
        out.sum().backward()
        assert x.grad is not None


@pytest.mark.parametrize("activation, reference", [("relu", F.relu), ("gelu", F.gelu)])
def test_fused_activation_equals_activation_of_the_product(activation, reference, packed_everywhere):
    torch.manual_seed(0)
    layer, x = fast_ops.Linear(40, 24), torch.randn(2, 7, 40) * 3
    expected = reference(F.linear(x, layer.weight, layer.bias))
    with torch.inference_mode():
        torch.testing.assert_close(layer.forward_activated(x, activation), expected, rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(layer.forward_activated(x, activation), expected)  # stock path (grad mode)


def _layers_with_inputs():
    return [
        (fast_ops.Linear(40, 24), torch.randn(7, 40)),
        (fast_ops.Conv1d(16, 32, 5, padding=2), torch.randn(2, 16, 10)),
        (fast_ops.ConvTranspose1d(16, 8, 4, 2, 1), torch.randn(2, 16, 5)),
    ]


def _stock(layer, x):
    """The stock module's result for the layer's current parameters (gradient mode: no fast path)."""
    return type(layer).__mro__[1].forward(layer, x).detach()


def test_packed_weights_follow_every_kind_of_parameter_update(packed_everywhere):
    """The packed copy is rebuilt after an optimiser step, load_state_dict and an EMA-style foreach lerp."""
    torch.manual_seed(0)
    for layer, x in _layers_with_inputs():
        with torch.no_grad():
            torch.testing.assert_close(layer(x), _stock(layer, x), rtol=1e-5, atol=1e-5)  # packs the weight
        layer(x.requires_grad_(True)).square().sum().backward()
        torch.optim.SGD(layer.parameters(), lr=0.5).step()
        x = x.detach()
        with torch.no_grad():
            torch.testing.assert_close(layer(x), _stock(layer, x), rtol=1e-5, atol=1e-5)
        other = {k: torch.randn_like(v) for k, v in layer.state_dict().items()}
        layer.load_state_dict(other)
        with torch.inference_mode():
            torch.testing.assert_close(layer(x), _stock(layer, x), rtol=1e-5, atol=1e-5)
        with torch.no_grad():
            params = list(layer.parameters())
            torch._foreach_lerp_(params, [torch.zeros_like(p) for p in params], 0.5)
            torch.testing.assert_close(layer(x), _stock(layer, x), rtol=1e-5, atol=1e-5)
            layer.weight = torch.nn.Parameter(torch.randn_like(layer.weight))  # a new parameter object
            torch.testing.assert_close(layer(x), _stock(layer, x), rtol=1e-5, atol=1e-5)
            layer.weight.data = torch.randn_like(layer.weight)  # new storage, same object
            torch.testing.assert_close(layer(x), _stock(layer, x), rtol=1e-5, atol=1e-5)


def test_packed_layers_copy_pickle_and_work_when_built_under_inference_mode(packed_everywhere):
    import copy
    import pickle

    torch.manual_seed(0)
    for layer, x in _layers_with_inputs():
        with torch.no_grad():
            expected = layer(x)
        for clone in (copy.deepcopy(layer), pickle.loads(pickle.dumps(layer))):
            with torch.no_grad():
                torch.testing.assert_close(clone(x), expected)
            clone.weight.data.mul_(2)  # the clone packs its own weight; the original's cache is untouched
            with torch.no_grad():
                torch.testing.assert_close(layer(x), expected)
    with torch.inference_mode():  # inference tensors have no version counter: the unpacked oneDNN path serves them
        layer, x = fast_ops.Linear(40, 24), torch.randn(7, 40)
        torch.testing.assert_close(layer(x), F.linear(x, layer.weight, layer.bias), rtol=1e-5, atol=1e-5)
        layer.weight.mul_(2)
        torch.testing.assert_close(layer(x), F.linear(x, layer.weight, layer.bias), rtol=1e-5, atol=1e-5)


# ------------------------------------------------------------------------------------------------ spconv
@pytest.mark.skipif(not SPCONV_AVAILABLE, reason="spconv is not installed (optional backend: pip install spconv)")
@pytest.mark.parametrize("kernel_stride", [(3, 1), (3, 2), (2, 2), (1, 2)])
def test_spconv_backend_matches_plain_backend(kernel_stride):
    kernel, stride = kernel_stride
    coords, feats = random_sparse(4, batch=2, size=8, density=0.25, channels=3, offset=-4)
    x = SparseTensor.from_coords(coords, feats, batch_size=2)
    plain = SparseConv3d(3, 5, kernel, stride=stride, bias=True)
    fast = SparseConv3d(3, 5, kernel, stride=stride, bias=True, backend="spconv")
    fast.load_state_dict(plain.state_dict())
    with torch.no_grad():
        a, b = plain(x), fast(x)
    assert torch.equal(a.coords, b.coords)
    torch.testing.assert_close(b.feats, a.feats, rtol=1e-4, atol=1e-5)
    if x.feats.device.type == "cpu":
        with pytest.raises(RuntimeError, match="needs CUDA"):
            fast(x)


def test_unknown_backend_is_rejected():
    with pytest.raises(ValueError, match="unknown sparse backend"):
        SparseConv3d(3, 4, backend="minkowski")


def test_fast_paths_can_be_switched_off_and_small_layers_keep_the_stock_gemm(monkeypatch):
    large, small = fast_ops.Linear(256, 256), fast_ops.Linear(40, 24)
    x, x_small = torch.randn(7, 256), torch.randn(7, 40)
    calls = []
    real = torch.ops.mkldnn._linear_pointwise

    def counting(*args):
        calls.append(1)
        return real(*args)

    monkeypatch.setattr(torch.ops.mkldnn, "_linear_pointwise", counting)
    with torch.no_grad():
        with fast_ops.disabled():
            assert not fast_ops.fast_path(x, large.weight)
            large(x)
        assert calls == []
        small(x_small)  # below PACKED_MIN_WEIGHT_ELEMENTS: oneDNN's per-call cost would dominate
        assert calls == []
        large(x)
    assert len(calls) == (1 if fast_ops.ONEDNN_PACKING_AVAILABLE else 0)
