"""Sparse conv backends (spconv with the CPU compat layer vs pure torch vs dense conv3d) and the encoder.

Everything runs at 2 intra-op threads (conftest), where unpatched spconv 2.3.8 gives wrong sums.
"""

import copy
import math

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from dspv2.configs import ConfigError, from_dict
from dspv2.models.positional import SinCosPositionEmbedding3D, axis_widths
from dspv2.models.sparse import spconv_compat
from dspv2.models.sparse.layers import (
    SPCONV_AVAILABLE,
    DownConv3d,
    SubMConv3d,
    make_sparse_input,
    sparse_sum_pool2,
)
from dspv2.models.sparse.torch_sparse import downsample_indices
from dspv2.models.sparse_encoder import SparseEncoder, SparseEncoderConfig
from dspv2.pointcloud import collate_voxels, voxelize

needs_spconv = pytest.mark.skipif(not SPCONV_AVAILABLE, reason="spconv not installed")
BACKENDS = [pytest.param("spconv", marks=needs_spconv), "torch"]
S = 12  # grid edge for the layer tests


def _random_sites(n: int, batch: int, edge: int, seed: int = 0) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    idx = torch.cat(
        [torch.randint(0, batch, (n, 1), generator=g), torch.randint(0, edge, (n, 3), generator=g)], 1
    )
    return torch.unique(idx, dim=0)


def _lex_order(idx: torch.Tensor) -> torch.Tensor:
    i = idx.long()
    return torch.argsort(((i[:, 0] * 1000 + i[:, 1]) * 1000 + i[:, 2]) * 1000 + i[:, 3])


def _run_layer(layer, idx, feats, grad_out, backend):
    """Forward + backward of one layer; outputs in lexicographic site order."""
    f = feats.clone().requires_grad_(True)
    layer.weight.grad = None
    y = layer(make_sparse_input(f, idx, (S, S, S), int(idx[:, 0].max()) + 1, backend))
    order = _lex_order(y.indices)
    out = y.features[order]
    (out * grad_out[: len(out)]).sum().backward()
    return y.indices[order].long(), out.detach(), f.grad, layer.weight.grad.clone()


def _run_dense(layer, idx, feats, grad_out, out_idx):
    """The same layer as a dense conv3d on the full grid, read at the sparse output sites."""
    b = int(idx[:, 0].max()) + 1
    f = feats.clone().requires_grad_(True)
    w = layer.weight.detach().permute(0, 4, 1, 2, 3).clone().requires_grad_(True)  # KRSC -> OIDHW
    grid = feats.new_zeros((b, S, S, S, feats.shape[1])).index_put(
        (idx[:, 0], idx[:, 1], idx[:, 2], idx[:, 3]), f
    )
    grid = grid.permute(0, 4, 1, 2, 3)
    y = F.conv3d(grid, w, padding=1) if isinstance(layer, SubMConv3d) else F.conv3d(grid, w, stride=2)
    o = out_idx
    out = y.permute(0, 2, 3, 4, 1)[o[:, 0], o[:, 1], o[:, 2], o[:, 3]]
    (out * grad_out[: len(out)]).sum().backward()
    return out.detach(), f.grad, w.grad.permute(0, 2, 3, 4, 1)


# ----------------------------------------------------------------------------- compat layer


@needs_spconv
def test_compat_layer_is_applied_and_idempotent():
    import spconv.pytorch.cppcore as cppcore
    import spconv.pytorch.ops as ops

    assert spconv_compat.is_applied()
    proxy, stream_getter = ops.SpconvOps, ops.get_current_stream
    assert spconv_compat.apply() and spconv_compat.apply()
    assert ops.SpconvOps is proxy and ops.get_current_stream is stream_getter is cppcore.get_current_stream
    if not torch.cuda.is_available():
        assert ops.get_current_stream() == 0


# ----------------------------------------------------------------------------- single layers


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("layer_cls", [SubMConv3d, DownConv3d])
def test_layer_matches_dense_conv3d_forward_and_backward(layer_cls, backend):
    assert torch.get_num_threads() == 2
    idx = _random_sites(700, 2, S)
    feats = torch.randn(len(idx), 5, dtype=torch.float64)
    layer = layer_cls(5, 7).double()
    grad_out = torch.randn(len(idx), 7, dtype=torch.float64)
    out_idx, out, d_feats, d_w = _run_layer(layer, idx, feats, grad_out, backend)
    ref, ref_d_feats, ref_d_w = _run_dense(layer, idx, feats, grad_out, out_idx)
    torch.testing.assert_close(out, ref, rtol=0, atol=1e-12)
    torch.testing.assert_close(d_feats, ref_d_feats, rtol=0, atol=1e-12)
    torch.testing.assert_close(d_w, ref_d_w, rtol=0, atol=1e-11)


@needs_spconv
@pytest.mark.parametrize("layer_cls", [SubMConv3d, DownConv3d])
def test_spconv_and_torch_layers_agree(layer_cls):
    idx = _random_sites(900, 3, S, seed=4)
    feats = torch.randn(len(idx), 16, dtype=torch.float64)
    layer = layer_cls(16, 24).double()
    grad_out = torch.randn(len(idx), 24, dtype=torch.float64)
    a = _run_layer(layer, idx, feats, grad_out, "spconv")
    b = _run_layer(layer, idx, feats, grad_out, "torch")
    assert torch.equal(a[0], b[0])
    for x, y in zip(a[1:], b[1:]):
        torch.testing.assert_close(x, y, rtol=0, atol=1e-12)


@needs_spconv
def test_unpatched_spconv_scatter_is_wrong_at_two_threads():
    """Shows what the compat layer fixes: spconv's own CPU gather/scatter races at 2 threads.

    The race is timing dependent, so an unpatched run that happens to be right is not a failure;
    the test skips if none of its tries shows the bug, and always checks the patched result.
    """
    import spconv.pytorch.ops as ops

    idx = _random_sites(3000, 1, 16, seed=1)
    feats = torch.randn(len(idx), 8, dtype=torch.float64)
    layer = SubMConv3d(8, 8).double()
    shape = (16, 16, 16)
    ref = layer(make_sparse_input(feats, idx, shape, 1, "torch")).features
    proxy, wrong = ops.SpconvOps, 0
    for _ in range(6):
        ops.SpconvOps = proxy._base
        try:
            raw = layer(make_sparse_input(feats, idx, shape, 1, "spconv")).features
        finally:
            ops.SpconvOps = proxy
        wrong += int((raw - ref).abs().max() > 1e-9)
        fixed = layer(make_sparse_input(feats, idx, shape, 1, "spconv")).features
        torch.testing.assert_close(fixed, ref, rtol=0, atol=1e-12)
    if wrong == 0:
        pytest.skip("the unpatched race did not show up in 6 tries on this machine")


def test_strided_output_sites_are_unique_floor():
    idx = _random_sites(500, 2, S, seed=2)
    out_idx, inverse, shape = downsample_indices(idx, (S, S, S))
    half = torch.cat([idx[:, :1], idx[:, 1:] // 2], 1)
    assert torch.equal(out_idx, torch.unique(half, dim=0))  # sorted lexicographically
    assert torch.equal(out_idx[inverse], half) and shape == (S // 2,) * 3
    feats = torch.randn(len(idx), 3, dtype=torch.float64)
    for backend in ["torch"] + (["spconv"] if SPCONV_AVAILABLE else []):
        x = make_sparse_input(feats, idx, (S, S, S), 2, backend)
        y = DownConv3d(3, 4).double()(x)
        assert len(y.indices) == len(out_idx)
        pooled = sparse_sum_pool2(x)
        assert torch.equal(pooled.indices.long(), out_idx)
        torch.testing.assert_close(
            pooled.features, torch.zeros(len(out_idx), 3).double().index_add(0, inverse, feats)
        )


# ----------------------------------------------------------------------------- encoder helpers


def _small_cfg(**kw) -> SparseEncoderConfig:
    base = {"stem_channels": 8, "planes": (8, 16, 16, 32), "blocks": (1, 2, 1, 1), "max_tokens": 64}
    base["voxel_size"] = 0.01  # as in _batch()
    return SparseEncoderConfig(**{**base, **kw})


def _scene(n: int, seed: int, offset=(0.0, 0.0, 0.0)) -> np.ndarray:
    """A table-top: a plane plus a few boxes, in metres."""
    rng = np.random.default_rng(seed)
    k = n // 2
    plane = np.stack([rng.uniform(0.3, 1.2, k), rng.uniform(-0.5, 0.5, k), 0.75 + rng.normal(0, 0.002, k)], 1)
    centres = rng.uniform([0.4, -0.4, 0.75], [1.1, 0.4, 0.85], (6, 3))
    boxes = centres[rng.integers(0, 6, n - k)] + rng.uniform(-0.05, 0.05, (n - k, 3))
    return np.concatenate([plane, boxes]) + np.asarray(offset)


def _batch(voxel_size=0.01, with_empty=True):
    samples = [
        voxelize(_scene(2500, 0), voxel_size),
        voxelize(_scene(2500, 1, (-1.3, 0.2, -0.9)), voxel_size),
    ]
    if with_empty:
        samples.insert(1, (np.zeros((0, 3), np.int32), np.zeros((0, 3), np.float32)))
    return collate_voxels(samples)


def _expected_cells(coords: np.ndarray, stride: int) -> np.ndarray:
    return np.unique(np.floor_divide(coords, stride), axis=0)


# ----------------------------------------------------------------------------- encoder


@needs_spconv
def test_encoder_spconv_matches_torch_backend_forward_and_gradients():
    torch.manual_seed(0)
    batch = _batch()
    enc = SparseEncoder(_small_cfg(backend="torch"), 48).double().train()
    results = {}
    for backend in ("spconv", "torch"):
        model = copy.deepcopy(enc)
        model.cfg = _small_cfg(backend=backend)
        feats = batch.feats.double().requires_grad_(True)
        out = model(batch.coords, feats, batch.batch_size)
        g = torch.randn(out.tokens.shape, dtype=torch.float64, generator=torch.Generator().manual_seed(1))
        (out.tokens * g).sum().backward()
        grads = {n: p.grad for n, p in model.named_parameters()}
        buffers = {n: b.clone() for n, b in model.named_buffers()}
        results[backend] = (out, feats.grad, grads, buffers)
    (a, da, ga, ba), (b, db, gb, bb) = results["spconv"], results["torch"]
    assert torch.equal(a.padding_mask, b.padding_mask) and torch.equal(a.num_tokens, b.num_tokens)
    torch.testing.assert_close(a.tokens, b.tokens, rtol=0, atol=1e-12)
    torch.testing.assert_close(a.pos, b.pos, rtol=0, atol=0)
    torch.testing.assert_close(a.centers, b.centers, rtol=0, atol=0)
    torch.testing.assert_close(da, db, rtol=0, atol=1e-12)
    for name in ga:
        torch.testing.assert_close(ga[name], gb[name], rtol=1e-10, atol=1e-11, msg=name)
    for name in ba:  # BN running statistics saw the same voxels
        torch.testing.assert_close(ba[name], bb[name], rtol=0, atol=1e-12, msg=name)


@pytest.mark.parametrize("backend", BACKENDS)
def test_token_count_is_unique_floor_at_total_stride(backend):
    batch = _batch(voxel_size=0.005)
    enc = SparseEncoder(_small_cfg(backend=backend, max_tokens=1000, voxel_size=0.005), 48).eval()
    with torch.no_grad():
        out = enc(batch.coords, batch.feats, batch.batch_size)
    for i in range(batch.batch_size):
        coords = batch.coords[batch.coords[:, 0] == i, 1:].numpy()
        cells = _expected_cells(coords, 32) if len(coords) else np.zeros((0, 3), int)
        assert out.num_tokens[i] == len(cells)
        valid = ~out.padding_mask[i]
        if len(cells):  # token centres are the cells' centres, in lexicographic order
            assert valid.sum() == len(cells)
            np.testing.assert_allclose(out.centers[i, valid].numpy(), (cells * 32 + 16) * 0.005, atol=1e-6)


@needs_spconv
def test_border_voxels_survive_odd_grid_extents():
    """The spatial_shape trap: extents that are not multiples of 32 must not drop border voxels."""
    coords = torch.tensor([[0, 0, 0, 0], [0, 33, 0, 0], [0, 64, 65, 1], [0, -31, 7, 97], [1, 95, 2, 3]])
    feats = torch.randn(len(coords), 3)
    for backend in ("spconv", "torch"):
        enc = SparseEncoder(_small_cfg(backend=backend), 48).eval()
        with torch.no_grad():
            out = enc(coords, feats, 2)
        assert out.num_tokens.tolist() == [4, 1], backend  # floor(c/32): (0,0,0) (1,0,0) (2,2,0) (-1,0,3)


def test_tokens_sorted_masked_and_deterministic_in_eval():
    batch = _batch()
    enc = SparseEncoder(_small_cfg(backend="torch", max_tokens=8), 48).eval()
    with torch.no_grad():
        a = enc(batch.coords, batch.feats, batch.batch_size)
        b = enc(batch.coords, batch.feats, batch.batch_size)
    for field in ("tokens", "pos", "padding_mask", "centers"):
        assert torch.equal(getattr(a, field), getattr(b, field))
    assert a.tokens.shape == (3, 8, 48) and a.pos.shape == (3, 8, 48) and a.centers.shape == (3, 8, 3)
    for i in (0, 2):
        n = int(a.num_tokens[i])
        assert n > 8  # over the cap
        assert not a.padding_mask[i].any()
        coords = batch.coords[batch.coords[:, 0] == i, 1:].numpy()
        cells = _expected_cells(coords, 32)  # sorted lexicographically
        kept = cells[_fps_reference(cells, 8)]  # over the cap: farthest point subset, in sorted order
        np.testing.assert_allclose(a.centers[i].numpy(), (kept * 32 + 16) * 0.01, atol=1e-6)


def _fps_reference(points: np.ndarray, k: int) -> np.ndarray:
    """Farthest point sampling from row 0, written independently of the encoder; sorted indices."""
    chosen, dist = [0], np.full(len(points), np.inf)
    for _ in range(k - 1):
        dist = np.minimum(dist, ((points - points[chosen[-1]]) ** 2).sum(1))
        chosen.append(int(np.argmax(dist)))
    return np.sort(chosen)


def test_padding_zeros_and_mask_when_under_the_cap():
    batch = _batch()
    enc = SparseEncoder(_small_cfg(backend="torch", max_tokens=200), 48).eval()
    with torch.no_grad():
        out = enc(batch.coords, batch.feats, batch.batch_size)
    n = int(out.num_tokens[0])
    assert 0 < n < 200
    assert out.padding_mask[0].tolist() == [False] * n + [True] * (200 - n)
    assert out.tokens[0, n:].abs().sum() == 0 and out.pos[0, n:].abs().sum() == 0
    assert out.tokens[0, :n].abs().sum(-1).min() > 0


def test_over_the_cap_training_and_inference_keep_the_same_spread_out_cells():
    # 60 cells of a near wall and 3 far cells: a cap of 8 must keep far cells, in train and eval alike
    near = np.array([[x, y, 0] for x in range(6) for y in range(10)]) * 32
    far = np.array([[40, 0, 0], [40, 9, 0], [41, 5, 0]]) * 32
    xyz = np.concatenate([near, far]).astype(np.int32)
    coords = torch.from_numpy(np.concatenate([np.zeros((len(xyz), 1), np.int32), xyz], 1))
    feats = torch.from_numpy(xyz.astype(np.float32) * 0.01)
    enc = SparseEncoder(_small_cfg(backend="torch", max_tokens=8), 48)
    picked = []
    for mode in (True, False, True):
        enc.train(mode)
        torch.manual_seed(len(picked))
        with torch.no_grad():
            out = enc(coords, feats, 1)
        cells = np.round(out.centers[0].numpy() / 0.01 / 32 - 0.5).astype(int)
        assert [tuple(c) for c in cells.tolist()] == sorted(map(tuple, cells.tolist()))  # sorted subset
        picked.append({tuple(c) for c in cells.tolist()})
    assert picked[0] == picked[1] == picked[2]  # training sees what inference sees
    assert len(picked[0]) == 8 and sum(c[0] >= 40 for c in picked[0]) >= 2  # far cells survive
    assert int(out.num_tokens[0]) == 63


@pytest.mark.parametrize("backend", BACKENDS)
def test_empty_clouds_get_the_learned_empty_token(backend):
    batch = _batch()  # sample 1 is empty
    enc = SparseEncoder(_small_cfg(backend=backend), 48).train()
    out = enc(batch.coords, batch.feats, batch.batch_size)
    assert out.num_tokens[1] == 0
    assert out.padding_mask[1].tolist() == [False] + [True] * 63
    assert torch.equal(out.tokens[1, 0], enc.empty_token) and out.tokens[1, 1:].abs().sum() == 0
    assert out.num_tokens[0] > 0 and out.num_tokens[2] > 0  # neighbours keep their own voxels
    for t in (out.tokens, out.pos, out.centers):
        assert torch.isfinite(t).all()
    out.tokens.square().sum().backward()
    assert enc.empty_token.grad is not None and enc.empty_token.grad.abs().sum() > 0
    assert all(torch.isfinite(p.grad).all() for p in enc.parameters() if p.grad is not None)


@pytest.mark.parametrize("train", [True, False])
def test_all_empty_batch(train):
    enc = SparseEncoder(_small_cfg(backend="torch"), 48).train(train)
    batch = collate_voxels([(np.zeros((0, 3), int), np.zeros((0, 3)))] * 2)
    out = enc(batch.coords, batch.feats, batch.batch_size)
    assert out.tokens.shape == (2, 64, 48) and torch.isfinite(out.tokens).all()
    assert out.padding_mask[:, 0].tolist() == [False, False] and out.padding_mask[:, 1:].all()
    out.tokens.sum().backward()
    assert torch.isfinite(enc.empty_token.grad).all()
    # every parameter is in the graph (zero gradient), so DDP without find_unused_parameters works
    assert all(p.grad is not None and torch.isfinite(p.grad).all() for p in enc.parameters())


def test_single_voxel_batch_trains_without_batchnorm_errors():
    enc = SparseEncoder(_small_cfg(backend="torch"), 48).train()
    out = enc(torch.tensor([[0, 5, 5, 5]]), torch.tensor([[0.1, 0.2, 0.3]]), 1)
    assert out.num_tokens.tolist() == [1] and torch.isfinite(out.tokens).all()


@pytest.mark.parametrize("backend", BACKENDS)
def test_gradients_reach_every_parameter(backend):
    batch = _batch()
    enc = SparseEncoder(_small_cfg(backend=backend), 48).train()
    out = enc(batch.coords, batch.feats, batch.batch_size)
    (out.tokens * torch.randn_like(out.tokens)).sum().backward()
    for name, p in enc.named_parameters():
        assert p.grad is not None and p.grad.abs().sum() > 0, name


def test_cell_geometry_places_the_voxels_inside_their_cell():
    """Mean, spread and count of each token cell's voxels, in cell units, for a hand-made cloud."""
    from dspv2.models.sparse_encoder import cell_geometry

    stride = 4
    # sample 0: one voxel at the lowest corner of cell (0,0,0), two spanning cell (1,0,-1) in x;
    # sample 1: one voxel at the highest corner of cell (0,0,0)
    coords = torch.tensor([[0, 0, 0, 0], [0, 4, 1, -4], [0, 7, 1, -4], [1, 3, 3, 3]])
    batch = torch.tensor([0, 0, 1])
    cells = torch.tensor([[0, 0, 0], [1, 0, -1], [0, 0, 0]])
    g = cell_geometry(coords, batch, cells, stride)
    edge = 2 * (0.5 / stride) - 1  # a voxel's centre at the low edge, -0.75
    torch.testing.assert_close(g[0], torch.tensor([edge, edge, edge, 0, 0, 0, 0.0]))
    torch.testing.assert_close(g[2], torch.tensor([-edge, -edge, -edge, 0, 0, 0, 0.0]))
    # x: voxels at offsets 0.5/4 and 3.5/4 -> mean 0.5 (centre, 0), std 0.375 -> 0.75
    torch.testing.assert_close(g[1, [0, 3, 6]], torch.tensor([0.0, 0.75, math.log(2) / math.log(64)]))
    with pytest.raises(RuntimeError, match="holds no input voxel"):
        cell_geometry(coords, batch, torch.tensor([[0, 0, 0], [5, 5, 5], [0, 0, 0]]), stride)


def test_token_geometry_adds_a_trained_embedding_and_keeps_positions():
    """token_geometry adds an embedding to the tokens of the plain network (same weights otherwise),
    leaves their positions alone, and receives gradients."""
    cfg = _small_cfg(backend="torch", token_geometry=True)
    torch.manual_seed(0)
    enc = SparseEncoder(cfg, 48).eval()
    batch = _batch(with_empty=True)
    out = enc(batch.coords, batch.feats, batch.batch_size)
    plain = SparseEncoder(_small_cfg(backend="torch"), 48).eval()
    plain.load_state_dict({k: v for k, v in enc.state_dict().items() if not k.startswith("geometry_proj")})
    ref = plain(batch.coords, batch.feats, batch.batch_size)
    diff = (out.tokens - ref.tokens)[~out.padding_mask]
    assert diff.abs().max() > 1e-3  # the geometry embedding is added
    torch.testing.assert_close(out.pos, ref.pos)
    enc.train()
    out = enc(batch.coords, batch.feats, batch.batch_size)
    (out.tokens * torch.randn_like(out.tokens)).sum().backward()
    assert enc.geometry_proj.weight.grad.abs().sum() > 0


def test_duplicate_coordinates_are_averaged():
    enc = SparseEncoder(_small_cfg(backend="torch"), 48).eval()
    coords = torch.tensor([[0, 1, 2, 3], [0, 1, 2, 3], [0, 40, 2, 3]])
    feats = torch.tensor([[0.0, 0.0, 0.0], [1.0, 2.0, 3.0], [0.5, 0.5, 0.5]])
    with torch.no_grad():
        dup = enc(coords, feats, 1)
        merged = enc(coords[1:], torch.tensor([[0.5, 1.0, 1.5], [0.5, 0.5, 0.5]]), 1)
    torch.testing.assert_close(dup.tokens, merged.tokens)


def test_paper_default_encoder_size_and_stride():
    cfg = SparseEncoderConfig()
    assert cfg.total_stride == 32 and cfg.max_tokens == 300 and cfg.backend == "spconv"
    assert (cfg.stem_bn_momentum, cfg.bn_momentum) == (0.02, 0.1)
    enc = SparseEncoder(SparseEncoderConfig(backend="torch"), 512)
    n_params = sum(p.numel() for p in enc.parameters())
    assert 12.0e6 < n_params < 13.0e6  # ResNet14-like, kernel-2 downsampling (ME's is 14.6 M)
    assert enc.stem_bn.momentum == 0.02 and enc.stages[0][0].bn1.momentum == 0.1


def test_encoder_config_validation_and_input_errors():
    for bad in (
        {"planes": ()},
        {"planes": (8, 16), "blocks": (1,)},
        {"blocks": (1, 0, 1, 1)},
        {"max_tokens": 0},
        {"bn_momentum": 0.0},
        {"voxel_size": -0.005},
        {"backend": "minkowski"},
    ):
        with pytest.raises(ValueError):
            SparseEncoderConfig(**bad)
    with pytest.raises(ConfigError, match="backend"):
        from_dict(SparseEncoderConfig, {"backend": "me"})
    assert from_dict(SparseEncoderConfig, {"planes": [8, 16], "blocks": [1, 1]}).total_stride == 8
    with pytest.raises(ValueError, match="even width"):
        SparseEncoder(_small_cfg(backend="torch"), 45)
    enc = SparseEncoder(_small_cfg(backend="torch"), 48)
    ok_c, ok_f = torch.tensor([[0, 1, 2, 3]]), torch.zeros(1, 3)
    for args, match in (
        ((ok_c[:, :3], ok_f, 1), "voxel_coords"),
        ((ok_c.float(), ok_f, 1), "voxel_coords"),
        ((ok_c, torch.zeros(1, 4), 1), "voxel_feats"),
        ((ok_c, ok_f.long(), 1), "voxel_feats"),
        ((ok_c, torch.full((1, 3), math.nan), 1), "NaN"),
        ((ok_c + torch.tensor([1, 0, 0, 0]), ok_f, 1), "batch column"),
        ((ok_c, ok_f, 0), "batch_size"),
    ):
        with pytest.raises(ValueError, match=match):
            enc(*args)


# ----------------------------------------------------------------------------- positional embedding


def test_axis_widths():
    assert axis_widths(512) == (170, 170, 172)  # the authors' split
    assert axis_widths(384) == (128, 128, 128)
    assert axis_widths(256) == (84, 84, 88)
    for bad in (5, 7, 255, 0):
        with pytest.raises(ValueError):
            axis_widths(bad)


def test_positional_embedding_values_at_known_positions():
    pe = SinCosPositionEmbedding3D(512, temperature=10000.0, offset=400, max_pos=800)
    pos = torch.tensor([[-400, 0, 0], [7, -3, 123], [5000, -5000, 0]])
    out = pe(pos).double()
    assert out.shape == (3, 512)
    p = torch.tensor([[0.0, 400, 400], [407, 397, 523], [799, 0, 400]], dtype=torch.float64)  # +400, clamped
    start = 0
    for axis, width in enumerate((170, 170, 172)):
        k = torch.arange(width // 2, dtype=torch.float64)
        angle = p[:, axis : axis + 1] / 10000.0 ** (2 * k / width)
        block = out[:, start : start + width]
        torch.testing.assert_close(block[:, 0::2], angle.sin(), rtol=0, atol=1e-6)
        torch.testing.assert_close(block[:, 1::2], angle.cos(), rtol=0, atol=1e-6)
        start += width
    # position 0 after the shift: sin = 0, cos = 1 on the x block
    assert torch.all(out[0, 0:170:2] == 0) and torch.all(out[0, 1:170:2] == 1)
    # first x channel pair of position 407 is (sin 407, cos 407)
    torch.testing.assert_close(out[1, :2], torch.tensor([math.sin(407), math.cos(407)], dtype=torch.float64))


def test_encoder_pos_is_the_embedding_of_each_cells_corner():
    batch = _batch()
    enc = SparseEncoder(_small_cfg(backend="torch", max_tokens=100), 48).eval()
    with torch.no_grad():
        out = enc(batch.coords, batch.feats, batch.batch_size)
    valid = ~out.padding_mask[2]
    corner = torch.round(out.centers[2, valid] / 0.01 - 16).long()
    assert torch.all(corner % 32 == 0)
    torch.testing.assert_close(out.pos[2, valid], enc.pos_embed(corner))
    assert out.pos[1].abs().sum() == 0  # the empty token carries no position


@needs_spconv
def test_spconv_falls_back_to_torch_where_the_wheel_does_not_serve_the_device(monkeypatch):
    import dspv2.models.sparse.layers as layers

    assert layers.spconv_supports(torch.device("cpu")) == bool(layers.SPCONV_CPU_ONLY)
    batch = _batch()
    enc = SparseEncoder(_small_cfg(backend="spconv"), 48).eval()
    enc.cpu_inference_kernels = False  # else CPU inference takes the torch kernels anyway
    with torch.no_grad():
        ref = enc(batch.coords, batch.feats, batch.batch_size)
        monkeypatch.setattr(layers, "SPCONV_CPU_ONLY", False)  # pretend a CUDA wheel: CPU tensors -> torch
        with pytest.warns(UserWarning, match="pure-torch"):
            out = enc(batch.coords, batch.feats, batch.batch_size)
    torch.testing.assert_close(out.tokens, ref.tokens, rtol=1e-5, atol=1e-5)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
@pytest.mark.parametrize("backend", BACKENDS)
def test_encoder_runs_on_cuda_like_on_cpu(backend):
    batch = _batch()
    enc = SparseEncoder(_small_cfg(backend="torch"), 48).eval()
    with torch.no_grad():
        cpu = enc(batch.coords, batch.feats, batch.batch_size)
        enc.cfg = _small_cfg(backend=backend)
        gpu = enc.cuda()(batch.coords.cuda(), batch.feats.cuda(), batch.batch_size)
    torch.testing.assert_close(gpu.tokens.cpu(), cpu.tokens, rtol=1e-4, atol=1e-4)
    assert torch.equal(gpu.padding_mask.cpu(), cpu.padding_mask)


@pytest.mark.parametrize("jit", ["1", "0"])
@pytest.mark.parametrize("kind", ["cells", "floats"])
def test_cpu_farthest_point_indices_equal_the_torch_loop(kind, jit, monkeypatch):
    """On the CPU the token cap's farthest point sampling runs in numpy; it must pick the indices
    the torch loop (used on GPUs) picks, ties included (integer cells tie often), compiled or not."""
    from dspv2.models.sparse_encoder import farthest_point_indices

    monkeypatch.setenv("DSPV2_JIT", jit)

    def torch_loop(points, k):
        p = points.to(torch.float32)
        chosen = torch.empty(k, dtype=torch.long)
        dist = torch.full((p.shape[0],), float("inf"))
        last = torch.zeros((), dtype=torch.long)
        for j in range(k):
            chosen[j] = last
            dist = torch.minimum(dist, ((p - p[last]) ** 2).sum(1))
            last = torch.argmax(dist)
        return torch.sort(chosen).values

    g = torch.Generator().manual_seed(0)
    for trial in range(20):
        n = int(torch.randint(70, 400, (1,), generator=g))
        if kind == "cells":
            pts = torch.randint(-6, 7, (n, 3), generator=g)
        else:
            pts = torch.randn(n, 3, generator=g) * 2.0
        got = farthest_point_indices(pts, 64)
        assert got.dtype == torch.long and got.shape == (64,)
        assert torch.equal(got, torch_loop(pts, 64)), trial


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_compiled_coordinate_maps_equal_the_torch_maps(seed, monkeypatch):
    """The numba stride-2 map and 3x3x3 neighbour table (CPU inference) must be the torch code's
    tensors exactly: same values, same dtypes, over several levels and a batch of clouds."""
    from dspv2 import pointcloud_jit
    from dspv2.models.sparse import torch_sparse as ts

    if not pointcloud_jit.HAVE_NUMBA:
        pytest.skip("numba is not installed (pip install dspv2[fast])")
    sites = _random_sites(3000, batch=3, edge=40, seed=seed)
    x = ts.SparseTensor.from_unsorted(torch.zeros(len(sites), 1), sites, (40, 40, 40), 3)
    for _ in range(6):  # 40^3 -> 1 cell per sample
        maps = {}
        for jit in ("1", "0"):
            monkeypatch.setenv("DSPV2_JIT", jit)
            x.pair_cache.clear()
            down = ts._down_map(x.indices, x.spatial_shape)
            maps[jit] = (down, ts.subm_neighbors(x, 3))
        (d1, n1), (d0, n0) = maps["1"], maps["0"]
        for a, b in ((d1.out_indices, d0.out_indices), (d1.inverse, d0.inverse), (d1.children, d0.children)):
            assert a.dtype == b.dtype and torch.equal(a, b)
        assert d1.out_shape == d0.out_shape
        assert n1.dtype == n0.dtype and torch.equal(n1, n0)
        x = ts.SparseTensor(torch.zeros(len(d1.out_indices), 1), d1.out_indices, d1.out_shape, 3)
    assert x.indices.shape[0] == 3  # one site per sample left
