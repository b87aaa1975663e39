"""DSPv2 w. Diff Head: DSPv2's encoder, the shared diffusion head, the common policy API."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest
import torch

from dspv2.configs import ConfigError, from_dict, load_config, to_dict
from dspv2.constants import ACTION, ACTION_IS_PAD, OBS_IMAGES, OBS_STATE, OBS_VOXEL_COORDS, OBS_VOXEL_FEATS
from dspv2.embodiment import FeatureLayout, get_embodiment
from dspv2.models.dense_head import DenseHeadConfig
from dspv2.models.diffusion import DiffusionConfig, UNetConfig
from dspv2.models.qformer import QFormerConfig
from dspv2.models.readout import ReadoutConfig
from dspv2.models.sparse_encoder import SparseEncoderConfig
from dspv2.models.vision import VisionEncoderConfig
from dspv2.normalization import NormalizationStats
from dspv2.observation import ObservationSpec
from dspv2.pointcloud import PointCloudConfig
from dspv2.policies import DSPv2Config, Policy, PolicyConfig, make_policy
from dspv2.policies.dspv2.modeling_dspv2 import DSPv2Model
from dspv2.policies.dspv2_diffusion import (
    DiffusionHeadConfig,
    DSPv2DiffusionConfig,
    DSPv2DiffusionPolicy,
    paper_config,
    small_config,
)

ROOT = Path(__file__).resolve().parents[1]
D, IMG, K = 33, (28, 28), 4
pytestmark = pytest.mark.usefixtures("single_thread")


def tiny_config(unet: UNetConfig | None = None, **kw) -> DSPv2DiffusionConfig:
    base = dict(
        dim_model=32,
        chunk_size=8,
        n_action_steps=8,
        observation=ObservationSpec(
            views=["head", "left_wrist"], image_size=IMG, pointcloud=PointCloudConfig(voxel_size=0.02)
        ),
        vision=VisionEncoderConfig(
            pretrained=None, finetune="full", hidden_size=32, num_layers=1, num_heads=2
        ),
        sparse=SparseEncoderConfig(stem_channels=8, planes=(8, 16, 16, 32), max_tokens=24),
        qformer=QFormerConfig(num_layers=1, num_heads=4),
        readout=ReadoutConfig(num_layers=1, num_heads=4),
        head=DiffusionHeadConfig(
            unet or UNetConfig(down_dims=(16, 32), diffusion_step_embed_dim=16),
            DiffusionConfig(num_inference_steps=K),
        ),
    )
    base.update(kw)
    return DSPv2DiffusionConfig(**base)


def make_batch(b: int = 2, t: int = 8, seed: int = 0) -> dict[str, torch.Tensor]:
    rng = np.random.default_rng(seed)
    coords, feats = [], []
    for i in range(b):
        xyz = rng.uniform([0.2, -0.5, 0.0], [1.8, 0.5, 1.2], (150, 3))
        c = np.unique(np.floor(xyz / 0.02).astype(np.int32), axis=0)
        coords.append(np.concatenate([np.full((len(c), 1), i, np.int32), c], 1))
        feats.append(((c + 0.5) * 0.02).astype(np.float32))
    return {
        OBS_IMAGES: torch.from_numpy(rng.integers(0, 256, (b, 2, 3, *IMG), dtype=np.uint8)),
        OBS_STATE: torch.from_numpy(rng.uniform(0, 1, (b, D))).float(),
        OBS_VOXEL_COORDS: torch.from_numpy(np.concatenate(coords)),
        OBS_VOXEL_FEATS: torch.from_numpy(np.concatenate(feats)),
        ACTION: torch.from_numpy(rng.uniform(0, 1, (b, t, D))).float(),
        ACTION_IS_PAD: torch.zeros(b, t, dtype=torch.bool),
    }


def obs_of(batch):
    return {k: v for k, v in batch.items() if k not in (ACTION, ACTION_IS_PAD)}


def stats() -> NormalizationStats:
    f = FeatureLayout(get_embodiment("s1")).dim  # what the policies normalize: rotations as 6-D
    return NormalizationStats.identity({OBS_STATE: f, ACTION: f})


def test_encoder_is_dspv2s_and_the_head_is_the_diffusion_head():
    cfg = tiny_config()
    policy = make_policy(cfg, stats())
    assert isinstance(policy, DSPv2DiffusionPolicy)
    fields = {f.name: getattr(cfg, f.name) for f in dataclasses.fields(DSPv2Config) if f.init}
    feats = cfg.features  # state features without the chassis, actions with 6-D rotations
    dense_cfg = DSPv2Config(**{**fields, "head": DenseHeadConfig(num_layers=1, num_heads=4)})
    dense = DSPv2Model(dense_cfg, len(feats.state_indices()), feats.dim)

    def encoder_shapes(model):
        return {k: v.shape for k, v in model.state_dict().items() if not k.startswith("head.")}

    assert encoder_shapes(policy.model) == encoder_shapes(dense)  # every module but the head is shared
    assert policy.model.head.cond_dim == 2 * cfg.dim_model  # flattened [readout, state]
    assert type(policy.model).encode is DSPv2Model.encode


def test_denoiser_calls_window_and_units():
    batch = make_batch()
    policy = make_policy(tiny_config(n_action_steps=5), stats()).eval()
    chunk = policy.predict_action_chunk(obs_of(batch))
    assert chunk.shape == (2, 8, D) and torch.isfinite(chunk).all()
    assert policy.model.head.num_denoiser_calls == K
    policy.reset()
    torch.manual_seed(1)
    first = [policy.select_action(obs_of(batch)) for _ in range(5)]
    torch.manual_seed(1)
    torch.testing.assert_close(torch.stack(first, 1), policy.predict_action_chunk(obs_of(batch))[:, :5])


def test_overfits_a_handful_of_samples():
    # fixed seed 0, 120 steps: loss 1.17 -> 0.53 measured (1 thread); eps through a wide single-level UNet
    torch.manual_seed(0)
    cfg = tiny_config(unet=UNetConfig(down_dims=(128,), diffusion_step_embed_dim=32))
    policy = make_policy(cfg, stats())
    batch = make_batch(4)
    opt = torch.optim.AdamW(policy.parameters(), lr=1e-3, weight_decay=0.0, fused=True)
    first = None
    for _ in range(120):
        loss, metrics = policy(batch)
        first = first or metrics["loss"]
        opt.zero_grad()
        loss.backward()
        opt.step()
    assert metrics["loss"] < 0.75 < first, (first, metrics)


def test_save_load_gives_identical_sampling(tmp_path):
    policy = make_policy(tiny_config(), stats()).eval()
    policy.save_pretrained(tmp_path)
    loaded = Policy.from_pretrained(tmp_path)
    assert isinstance(loaded, DSPv2DiffusionPolicy)
    obs = obs_of(make_batch())
    torch.manual_seed(3)
    a = policy.predict_action_chunk(obs)
    torch.manual_seed(3)
    assert torch.equal(a, loaded.predict_action_chunk(obs))


def test_padded_steps_do_not_change_the_loss():
    policy = make_policy(tiny_config(), stats())
    batch = make_batch()
    batch[ACTION_IS_PAD][1, -2:] = True
    garbage = {**batch, ACTION: batch[ACTION].clone()}
    garbage[ACTION][1, -2:] = 9.0
    losses = []
    for b in (batch, garbage):
        torch.manual_seed(0)
        losses.append(float(policy(b)[0].detach()))
    assert losses[0] == losses[1]


def test_bad_inputs_are_reported_like_dspv2():
    policy = make_policy(tiny_config(), stats())
    obs = obs_of(make_batch())
    obs[OBS_IMAGES] = obs[OBS_IMAGES][:, :1]
    # (the message is DSPv2's own; it names the method "dspv2")
    with pytest.raises(ValueError, match=r"batch\['images'\] must be \(2, 2, 3, 28, 28\)"):
        policy.predict_action_chunk(obs)


def test_configs():
    for kind, fn in (("paper", paper_config), ("small", small_config)):
        loaded = load_config(PolicyConfig, ROOT / "configs" / "policy" / f"dspv2_diffusion_{kind}.yaml")
        assert to_dict(loaded) == to_dict(fn())
    paper = paper_config()
    assert paper.normalization == "min_max_11" and paper.head.unet.down_dims == (256, 512, 1024)
    assert paper.head.diffusion.inference_steps == 16 and paper.n_obs_steps == 1
    # the encoder fields are DSPv2's, untouched
    dspv2 = to_dict(DSPv2Config())
    for name in ("dim_model", "vision", "sparse", "qformer", "readout", "state_encoder", "optimizer"):
        assert to_dict(paper)[name] == dspv2[name]
    with pytest.raises(ConfigError, match="readout.mode must be 'detr'"):
        from_dict(PolicyConfig, {"type": "dspv2_diffusion", "readout": {"mode": "all_tokens"}})
    with pytest.raises(ConfigError, match="min_max_11"):
        from_dict(PolicyConfig, {"type": "dspv2_diffusion", "normalization": "min_max_01"})
    with pytest.raises(ConfigError, match="multiple of 2"):
        from_dict(PolicyConfig, {"type": "dspv2_diffusion", "chunk_size": 10, "n_action_steps": 10})
    with pytest.raises(ConfigError, match="not weighted per entry"):
        from_dict(PolicyConfig, {"type": "dspv2_diffusion", "action_loss_weights": {"chassis": 5}})
