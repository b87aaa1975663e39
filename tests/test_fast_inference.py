"""The fast inference path: same numbers as the training path in fp32, a bounded bf16 difference.

- Transformer modules (Dense Head, Q-former, readouts) and the sparse conv kernels have an
  inference form (fused projections; padding slots skipped; gather-GEMM sparse
  convs) that runs without autograd. It must equal the autograd form, which is the code that
  trains, on the same state dict.
- ``precision="bf16"`` runs a cached bfloat16 copy: on a small DSPv2 trained here for a few
  seconds, its action chunk stays within a bound of the fp32 chunk in normalized units.
"""

from __future__ import annotations

import copy

import numpy as np
import pytest
import torch

from dspv2.constants import ACTION, OBS_IMAGES, OBS_STATE, OBS_VOXEL_COORDS, OBS_VOXEL_FEATS
from dspv2.data.synthetic import make_synthetic_episode
from dspv2.models.dense_head import DenseHead, DenseHeadConfig
from dspv2.models.qformer import QFormer, QFormerConfig
from dspv2.models.readout import AllTokensReadout, DETRReadout, ReadoutConfig
from dspv2.models.sparse import torch_sparse
from dspv2.models.sparse.layers import SPCONV_AVAILABLE, DownConv3d, SubMConv3d, make_sparse_input
from dspv2.models.sparse_encoder import SparseEncoder, SparseEncoderConfig
from dspv2.normalization import feature_stats
from dspv2.observation import ObservationProcessor
from dspv2.policies import DSPv2Policy, Policy
from dspv2.policies.precision import check_precision, network_precision

D = 64


def _training_path(module: torch.nn.Module, *args):
    """The autograd form (what trains), without building a graph: parameters frozen for the call."""
    flags = [p.requires_grad for p in module.parameters()]
    module.requires_grad_(False)
    try:
        with torch.enable_grad():
            return module(*args)
    finally:
        for p, f in zip(module.parameters(), flags):
            p.requires_grad_(f)


def _inference_path(module: torch.nn.Module, *args):
    with torch.no_grad():
        return module(*args)


def _tokens(b: int, n: int, valid: list[int], seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    tokens, pos = torch.randn(b, n, D, generator=g), torch.randn(b, n, D, generator=g)
    mask = torch.arange(n)[None] >= torch.tensor(valid)[:, None]
    return tokens.masked_fill(mask[..., None], 0), pos.masked_fill(mask[..., None], 0), mask


@pytest.mark.parametrize("valid", [[20, 20], [7, 13], [0, 3]])
def test_qformer_and_readouts_inference_equals_training_path(valid):
    """Fused projections and skipped all-padding slots change nothing but float rounding."""
    torch.manual_seed(0)
    tokens, pos, mask = _tokens(2, 20, valid)
    image, image_pos = torch.randn(2, 30, D), torch.randn(1, 30, D)
    mask = None if valid == [20, 20] else mask
    qformer = QFormer(D, QFormerConfig(num_layers=2, num_heads=4, num_queries=20)).eval()
    cases = [
        (qformer, (tokens, pos, mask, image, image_pos)),
        (DETRReadout(D, ReadoutConfig(num_layers=2, num_heads=4)).eval(), (tokens, pos, mask)),
        (
            AllTokensReadout(D, ReadoutConfig(mode="all_tokens", num_layers=2, num_heads=4)).eval(),
            (tokens, pos, mask),
        ),
    ]
    for module, args in cases:
        ref, new = _training_path(module, *args), _inference_path(module, *args)
        ref, new = (ref[0], new[0]) if isinstance(ref, tuple) else (ref, new)
        assert new.shape == ref.shape
        torch.testing.assert_close(new, ref, rtol=1e-5, atol=1e-5, msg=type(module).__name__)
        if mask is not None and ref.shape[1] == 20:  # per-slot outputs: padding stays exactly zero
            assert (new[mask] == 0).all()


def test_dense_head_inference_equals_training_path_and_follows_weight_updates():
    torch.manual_seed(0)
    head = DenseHead(D, 33, 16, 2, DenseHeadConfig(num_layers=3, num_heads=4)).eval()
    cond = torch.randn(3, 2, D)
    torch.testing.assert_close(_inference_path(head, cond), _training_path(head, cond), rtol=1e-5, atol=1e-5)
    before = _inference_path(head, cond)
    with torch.no_grad():  # an optimizer step changes the weights in place: the cache must follow
        head.layers[0].self_attn.k_proj.weight.mul_(1.5)
        head.layers[1].ffn.fc1.bias.add_(0.1)
    after = _inference_path(head, cond)
    assert not torch.allclose(after, before, atol=1e-4)
    torch.testing.assert_close(after, _training_path(head, cond), rtol=1e-5, atol=1e-5)
    state = head.state_dict()
    assert not any("inference" in k for k in state)  # the caches are not part of the state
    clone = copy.deepcopy(head)
    assert not clone.layers[0].self_attn.__dict__.get("_inference_weights")


def _sites(n: int, batch: int, edge: int, seed: int) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    idx = torch.cat(
        [torch.randint(0, batch, (n, 1), generator=g), torch.randint(0, edge, (n, 3), generator=g)], 1
    )
    return torch.unique(idx, dim=0)


@pytest.mark.parametrize("lookup", ["dense", "search"])
def test_sparse_gather_kernels_equal_scatter_kernels(lookup, monkeypatch):
    """Inference convs (gather-GEMM, dense or binary-search site lookup) = training convs (scatter)."""
    if lookup == "search":
        monkeypatch.setattr(torch_sparse, "_DENSE_MIN", 0)
        monkeypatch.setattr(torch_sparse, "_DENSE_PER_SITE", 0)
    idx = _sites(1500, 2, 16, seed=3)
    feats = torch.randn(len(idx), 5, dtype=torch.float64)
    for layer in (SubMConv3d(5, 7, 3).double(), DownConv3d(5, 6).double()):
        ref = _training_path(layer, make_sparse_input(feats, idx, (16, 16, 16), 2, "torch"))
        new = _inference_path(layer, make_sparse_input(feats, idx, (16, 16, 16), 2, "torch"))
        assert torch.equal(new.indices, ref.indices)
        torch.testing.assert_close(new.features, ref.features, rtol=0, atol=1e-12)
    x = make_sparse_input(feats, idx, (16, 16, 16), 2, "torch")
    table = torch_sparse.subm_neighbors(x, 3)
    lookup_table = torch_sparse.KeyIndex(torch_sparse.linear_key(x.indices, x.spatial_shape)).table
    assert (lookup_table is None) == (lookup == "search")
    assert torch.equal(table[:, 13].long(), torch.arange(len(idx)))  # the centre tap is the site itself


def _room(seed: int, voxel: float = 0.01):
    from dspv2.pointcloud import voxelize

    rng = np.random.default_rng(seed)
    floor = np.stack([rng.uniform(0.3, 1.9, 4000), rng.uniform(-0.7, 0.7, 4000), np.zeros(4000)], 1)
    wall = np.stack([np.full(3000, 1.9), rng.uniform(-0.7, 0.7, 3000), rng.uniform(0, 1.4, 3000)], 1)
    return voxelize(np.concatenate([floor, wall]), voxel)


@pytest.mark.skipif(not SPCONV_AVAILABLE, reason="spconv not installed")
def test_encoder_cpu_inference_kernels_equal_spconv():
    from dspv2.pointcloud import collate_voxels

    batch = collate_voxels([_room(0), _room(1)])
    cfg = SparseEncoderConfig(stem_channels=8, planes=(8, 16, 16, 32), max_tokens=200, voxel_size=0.01)
    enc = SparseEncoder(cfg, 48).double().eval()
    with torch.no_grad():
        fast = enc(batch.coords, batch.feats.double(), 2)
        enc.cpu_inference_kernels = False
        ref = enc(batch.coords, batch.feats.double(), 2)
    assert torch.equal(fast.padding_mask, ref.padding_mask) and torch.equal(fast.num_tokens, ref.num_tokens)
    torch.testing.assert_close(fast.tokens, ref.tokens, rtol=0, atol=1e-11)


# ----------------------------------------------------------------------------- bf16 on a trained policy

VIEWS = ("head", "left_wrist")
IMAGE = 28


def _raw_frames(num: int, seed: int) -> tuple[list[dict], np.ndarray, np.ndarray]:
    """Raw observations (the robot client's layout) of the synthetic episode, with its states and actions."""
    ep = make_synthetic_episode(num_frames=num, image_size=(IMAGE, IMAGE), seed=seed)
    raws = [
        {
            "rgb": {c: ep.cameras[c].rgb[t] for c in VIEWS},
            "depth": {"head": ep.cameras["head"].depth[t]},
            "intrinsics": {"head": ep.cameras["head"].intrinsics},
            "T_base_cam": {"head": ep.cameras["head"].T_base_cam[t]},
            "state": ep.state[t],
        }
        for t in range(num)
    ]
    return raws, ep.state, ep.action


def _frames(num: int, seed: int) -> tuple[dict, np.ndarray, np.ndarray]:
    """One policy batch of the synthetic episode's frames, through the live observation path."""
    from tests_helpers import tiny_dspv2_config

    raws, state, action = _raw_frames(num, seed)
    proc = ObservationProcessor(tiny_dspv2_config(IMAGE, views=VIEWS).observation)
    batches = [proc(raw) for raw in raws]
    coords = [
        torch.cat([torch.full_like(b[OBS_VOXEL_COORDS][:, :1], i), b[OBS_VOXEL_COORDS][:, 1:]], 1)
        for i, b in enumerate(batches)
    ]
    batch = {
        OBS_IMAGES: torch.cat([b[OBS_IMAGES] for b in batches]),
        OBS_STATE: torch.cat([b[OBS_STATE] for b in batches]),
        OBS_VOXEL_COORDS: torch.cat(coords),
        OBS_VOXEL_FEATS: torch.cat([b[OBS_VOXEL_FEATS] for b in batches]),
    }
    return batch, state, action


@pytest.fixture(scope="module")
def trained_checkpoint(tmp_path_factory):
    """A tiny DSPv2 trained for a few seconds to predict the synthetic episode's action chunks."""
    from tests_helpers import tiny_dspv2_config

    torch.manual_seed(0)
    previous = torch.get_num_threads()
    torch.set_num_threads(1)
    n, horizon = 16, 8
    batch, state, action = _frames(n, seed=0)
    padded = np.concatenate([action, np.repeat(action[-1:], horizon, 0)])
    chunks = torch.from_numpy(np.stack([padded[t : t + horizon] for t in range(n)])).float()
    cfg = tiny_dspv2_config(IMAGE, views=VIEWS, dim_model=D)
    stats = feature_stats(cfg.features, state, chunks.reshape(-1, chunks.shape[-1]).numpy())
    policy = DSPv2Policy(cfg, stats).train()
    opt = torch.optim.AdamW(policy.parameters(), lr=3e-3)
    first = None
    for _ in range(120):
        loss, _ = policy({**batch, ACTION: chunks})
        first = first if first is not None else loss.item()
        opt.zero_grad()
        loss.backward()
        opt.step()
    torch.set_num_threads(previous)
    assert loss.item() < 0.5 * first, (first, loss.item())  # it did learn something
    path = policy.save_pretrained(tmp_path_factory.mktemp("ckpt") / "pretrained")
    return path, batch


def _network_chunk(policy: Policy, batch: dict, precision: str) -> torch.Tensor:
    """The normalized action-feature chunk the network outputs (before decoding to robot vectors)."""
    obs = {**batch, OBS_STATE: policy.normalize(OBS_STATE, batch[OBS_STATE])}
    with torch.no_grad(), network_precision(policy, precision):
        return policy.generate_actions(obs).float()


def test_bf16_chunk_stays_close_to_fp32_on_a_trained_policy(trained_checkpoint):
    path, batch = trained_checkpoint
    policy = Policy.from_pretrained(path, precision="bf16")
    assert policy.inference_precision == "bf16"
    a16 = policy.predict_action_chunk(batch)
    a32 = policy.predict_action_chunk(batch, precision="fp32")
    assert a16.shape == a32.shape and a16.dtype == torch.float32 and torch.isfinite(a16).all()
    n16, n32 = _network_chunk(policy, batch, "bf16"), _network_chunk(policy, batch, "fp32")
    diff = (n16 - n32).abs()
    spread = (n32 - n32.mean(0, keepdim=True)).abs().mean()  # how much the chunks differ by frame
    assert diff.max() < 0.03 and diff.mean() < 0.005, (diff.max().item(), diff.mean().item())
    assert diff.mean() < 0.1 * spread, (diff.mean().item(), spread.item())
    assert diff.max() > 0  # bf16 did run
    net = policy._inference_copies.network
    assert net.head.action_proj.weight.dtype == torch.bfloat16
    assert net.sparse_encoder.stem_conv.weight.dtype == torch.float32  # xyz in metres stay fp32
    assert all(p.dtype == torch.float32 for p in policy.parameters())  # the reference is untouched
    assert set(policy.state_dict()) == set(Policy.from_pretrained(path).state_dict())


def test_bf16_select_action_and_copy_follows_training(trained_checkpoint):
    path, batch = trained_checkpoint
    policy = Policy.from_pretrained(path)
    first_sample = batch[OBS_VOXEL_COORDS][:, 0] == 0
    one = {
        k: v[first_sample] if k in (OBS_VOXEL_COORDS, OBS_VOXEL_FEATS) else v[:1] for k, v in batch.items()
    }
    policy.reset()
    step = policy.select_action(one, precision="bf16")
    assert step.shape == (1, 33) and torch.isfinite(step).all()
    first = policy._inference_copies.network
    policy.predict_action_chunk(one, precision="bf16")
    assert policy._inference_copies.network is first  # reused while the weights are unchanged
    with torch.no_grad():
        policy.model.head.action_proj.bias.add_(0.5)
    moved = policy.predict_action_chunk(one, precision="bf16")
    assert policy._inference_copies.network is not first  # rebuilt after the update
    torch.testing.assert_close(
        moved, policy.predict_action_chunk(one, precision="fp32"), atol=0.05, rtol=0.05
    )
    with pytest.raises(ValueError, match="precision"):
        policy.predict_action_chunk(one, precision="fp16")
    with pytest.raises(ValueError, match="precision"):
        check_precision("bfloat16")


def test_bf16_works_for_a_baseline_policy():
    """The option is generic: DP3 (point MLP + 1D conv UNet + DDIM) runs its bf16 copy too."""
    from tests_helpers import tiny_dp3_policy

    torch.manual_seed(0)
    policy = tiny_dp3_policy().eval()
    cfg = policy.config
    obs = {
        OBS_STATE: torch.rand(2, cfg.n_obs_steps, 33),
        "points": torch.rand(2, cfg.n_obs_steps, cfg.observation.num_points, cfg.observation.point_channels),
    }
    policy.generator = torch.Generator().manual_seed(0)
    a16 = policy.predict_action_chunk(obs, precision="bf16")
    assert torch.isfinite(a16).all() and a16.shape == (2, cfg.chunk_size, 33)
    chunks = {}
    for precision in ("fp32", "bf16"):  # the same diffusion noise for both
        policy.generator = torch.Generator().manual_seed(0)
        chunks[precision] = _network_chunk(policy, obs, precision)
    assert (chunks["bf16"] - chunks["fp32"]).abs().max() < 0.1


def test_bf16_on_a_cpu_without_bf16_instructions_warns_once(monkeypatch):
    """Emulated bf16 is far slower than fp32 (85x on an AVX2 EPYC): the user is told, once."""
    import warnings

    from dspv2.policies import precision as P
    from tests_helpers import tiny_dp3_policy

    policy = tiny_dp3_policy().eval()
    cfg = policy.config
    obs = {
        OBS_STATE: torch.rand(1, cfg.n_obs_steps, 33),
        "points": torch.rand(1, cfg.n_obs_steps, cfg.observation.num_points, cfg.observation.point_channels),
    }
    P._warn_slow_cpu_bf16.cache_clear()
    monkeypatch.setattr(P, "cpu_has_fast_bf16", lambda: False)
    with pytest.warns(RuntimeWarning, match="AVX512-BF16"):
        policy.predict_action_chunk(obs, precision="bf16")
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        policy.predict_action_chunk(obs, precision="bf16")  # once per process
        policy.predict_action_chunk(obs, precision="fp32")
    P._warn_slow_cpu_bf16.cache_clear()
    monkeypatch.setattr(P, "cpu_has_fast_bf16", lambda: True)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        policy.predict_action_chunk(obs, precision="bf16")
