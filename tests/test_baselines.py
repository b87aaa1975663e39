"""DP, DP3 and WB-VIMA behind the policy API: windows, conditioning chains, counting, persistence, checks.

Tiny sizes throughout (same module types, fewer channels); each test runs single-threaded because
tiny ops are much faster that way on a shared 2-core machine.
"""

from __future__ import annotations

from pathlib import Path

import pytest
import torch
from torch import nn

from dspv2.configs import ConfigError, from_dict, load_config, to_dict
from dspv2.constants import ACTION, ACTION_IS_PAD, OBS_IMAGES, OBS_POINTS, OBS_STATE
from dspv2.embodiment import FeatureLayout, get_embodiment
from dspv2.models.diffusion import DiffusionConfig, UNetConfig
from dspv2.normalization import NormalizationStats, feature_stats
from dspv2.observation import ObservationSpec
from dspv2.pointcloud import PointCloudConfig
from dspv2.policies import Policy, PolicyConfig, make_policy
from dspv2.policies.dp import DPConfig, DPPolicy
from dspv2.policies.dp import paper_config as dp_paper
from dspv2.policies.dp import small_config as dp_small
from dspv2.policies.dp3 import DP3Config
from dspv2.policies.dp3 import paper_config as dp3_paper
from dspv2.policies.dp3 import small_config as dp3_small
from dspv2.policies.wbvima import BodyPart, VisuomotorTransformer, WBVIMAConfig, WBVIMAPolicy
from dspv2.policies.wbvima import paper_config as wb_paper
from dspv2.policies.wbvima import small_config as wb_small

ROOT = Path(__file__).resolve().parents[1]
D = 33  # the s1 layout
METHODS = ["dp", "dp3", "wbvima"]
K = 4  # inference steps in the tiny configs
UNET = UNetConfig(down_dims=(16, 32), diffusion_step_embed_dim=16)
PC = PointCloudConfig(voxel_size=0.02)


pytestmark = pytest.mark.usefixtures("single_thread")  # tiny ops: far faster on 1 thread


def tiny_config(method: str, **kw) -> PolicyConfig:
    diffusion = kw.pop("diffusion", DiffusionConfig(num_inference_steps=K))
    if method == "dp":
        # 36 x 40 crops: the smallest size whose ResNet-18 feature map (2 x 2) makes keypoints informative
        obs = ObservationSpec(views=["head", "torso"], image_size=(40, 44), pointcloud=None, use_voxels=False)
        base = dict(observation=obs, crop_shape=(36, 40), chunk_size=8, n_action_steps=4, unet=UNET)
        return DPConfig(**{**base, "diffusion": diffusion, **kw})
    if method == "dp3":
        obs = ObservationSpec(views=[], pointcloud=PC, use_voxels=False, num_points=32)
        base = dict(observation=obs, chunk_size=8, n_action_steps=4, unet=UNET, point_channels=(16, 32))
        diffusion = DiffusionConfig(prediction_type="sample", num_inference_steps=K)
        return DP3Config(**{**base, "diffusion": diffusion, **kw})
    obs = ObservationSpec(
        views=[], pointcloud=PC, use_voxels=False, num_points=32, point_sampling="random", voxel_colors=True
    )
    base = dict(observation=obs, chunk_size=4, n_action_steps=4, unet=UNET, dim_model=32, num_heads=4)
    return WBVIMAConfig(**{**base, "diffusion": diffusion, **kw})


def stats() -> NormalizationStats:
    f = FeatureLayout(get_embodiment("s1")).dim  # what the policies normalize: rotations as 6-D
    return NormalizationStats.identity({OBS_STATE: f, ACTION: f})


def make_obs(cfg: PolicyConfig, b: int = 2, seed: int = 0) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    to = cfg.n_obs_steps
    obs = {OBS_STATE: torch.rand(b, to, D, generator=g)}
    if cfg.observation.views:
        H, W = cfg.observation.image_size
        obs[OBS_IMAGES] = torch.rand(b, to, len(cfg.observation.views), 3, H, W, generator=g)
    if cfg.observation.num_points:
        c = cfg.observation.point_channels
        pts = torch.rand(b, to, cfg.observation.num_points, c, generator=g)
        pts[..., :3] = pts[..., :3] * 2 - torch.tensor([0.0, 1.0, 0.5])  # inside the crop box
        obs[OBS_POINTS] = pts
    return obs


def make_batch(cfg: PolicyConfig, b: int = 2, seed: int = 0) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(seed + 100)
    n = cfg.action_window[1]
    return {
        **make_obs(cfg, b, seed),
        ACTION: torch.rand(b, n, D, generator=g),
        ACTION_IS_PAD: torch.zeros(b, n, dtype=torch.bool),
    }


def single_frame(obs: dict[str, torch.Tensor], frame: int) -> dict[str, torch.Tensor]:
    return {k: v[:, frame] for k, v in obs.items()}


def denoiser_calls(policy: Policy) -> int:
    return sum(m.num_denoiser_calls for m in policy.modules() if hasattr(m, "sampler"))


# ------------------------------------------------------------------------------------------ learning
# (method, config overrides, steps, lr, final-loss threshold). Fixed seed 0; the thresholds leave a
# margin over the values measured at 1 thread (dp 1.11 -> 0.49, dp3 0.49 -> 0.014 with 33-d quaternion
# targets; wbvima 193 -> 82 summed over the 41 feature dims (6-D rotations), horizon and parts).
# eps-prediction learns
# through a wide single-level UNet here: a narrow two-level UNet's stride-2 bottleneck (e.g. 16 x T/2
# numbers for a 33 x T chunk) cannot pass x_t through in a few hundred steps. DP runs at 16 px with
# average pooling (one view) to stay fast; its spatial-softmax path is checked at 36 x 40 below.
OVERFIT = [
    (
        "dp",
        dict(unet=UNetConfig(down_dims=(128,), diffusion_step_embed_dim=32), pooling="avg"),
        150,
        1e-3,
        0.7,
    ),
    ("dp3", dict(unet=UNetConfig(down_dims=(32, 64), diffusion_step_embed_dim=32)), 150, 1e-3, 0.03),
    (
        "wbvima",
        dict(unet=UNetConfig(down_dims=(64,), diffusion_step_embed_dim=32), dropout=0.0),
        150,
        1e-3,
        110.0,
    ),
]


@pytest.mark.parametrize("method, overrides, steps, lr, threshold", OVERFIT, ids=[o[0] for o in OVERFIT])
def test_overfits_a_handful_of_samples(method, overrides, steps, lr, threshold):
    torch.manual_seed(0)
    if method == "dp":
        overrides["observation"] = ObservationSpec(
            views=["head"], image_size=(20, 20), pointcloud=None, use_voxels=False
        )  # 1 view, 16 px crops
        overrides["crop_shape"] = (16, 16)
    cfg = tiny_config(method, **overrides)
    batch = make_batch(cfg, b=4)
    # normalized like training normalizes: features (6-D rotations) mapped to [0, 1] by their range
    policy = make_policy(cfg, feature_stats(cfg.features, batch[OBS_STATE], batch[ACTION], 0, 100))
    opt = torch.optim.AdamW(policy.parameters(), lr=lr, weight_decay=0.0, fused=True)  # fast on CPU
    first = None
    for _ in range(steps):
        loss, metrics = policy(batch)
        first = first if first is not None else metrics["loss"]
        opt.zero_grad()
        loss.backward()
        opt.step()
    assert metrics["loss"] < threshold < first, (first, metrics)
    if method == "dp3":  # sample prediction: the sampled chunks approach the memorized targets
        policy.eval()
        pred = policy.predict_action_chunk(
            {k: v for k, v in batch.items() if k not in (ACTION, ACTION_IS_PAD)}
        )
        err = float(((pred - batch[ACTION]) ** 2).mean())
        base = float(((batch[ACTION] - batch[ACTION].mean()) ** 2).mean())
        assert err < base / 3, (err, base)


# ------------------------------------------------------------------------------------------- windows
@pytest.mark.parametrize("method", METHODS)
def test_select_action_executes_the_window_and_stacks_history(method, monkeypatch):
    cfg = tiny_config(method)
    policy = make_policy(cfg, stats())
    T, To, Ta = cfg.chunk_size, cfg.n_obs_steps, cfg.n_action_steps
    seen: list[torch.Tensor] = []

    def fake_chunk(obs):
        seen.append(obs[OBS_STATE].clone())
        idx = torch.arange(T, dtype=torch.float32)[None, :, None] + 100 * len(seen)
        return idx.expand(obs[OBS_STATE].shape[0], T, D)

    monkeypatch.setattr(policy, "predict_action_chunk", fake_chunk)
    frames = make_obs(cfg, b=1)
    first = 0 if method == "wbvima" else To - 1  # WB-VIMA's executed chunk starts at the current frame
    got = []
    for step in range(2 * Ta):
        frame = {k: v[:, 0] + step for k, v in frames.items()}
        got.append(float(policy.select_action(frame)[0, 0]))
    expected = [100 + i for i in range(first, first + Ta)] + [200 + i for i in range(first, first + Ta)]
    assert got == expected
    assert len(seen) == 2
    # the first inference repeats the only frame To times; the second sees frames Ta - 1 and Ta
    assert seen[0].shape == (1, To, D) and torch.equal(seen[0][:, 0], seen[0][:, -1])
    assert torch.allclose(seen[1][0, :, 0] - frames[OBS_STATE][0, 0, 0], torch.tensor([Ta - 1.0, Ta]))
    policy.reset()
    policy.select_action({k: v[:, 0] for k, v in frames.items()})
    assert len(seen) == 3


def test_window_conventions():
    assert dp_paper().action_window == (-1, 16) and dp_paper().first_executed == 1
    assert dp3_paper().action_window == (-1, 16)
    wb = wb_paper()
    assert (wb.n_obs_steps, wb.chunk_size, wb.n_action_steps) == (2, 8, 8)
    assert wb.action_window == (-1, 9) and wb.first_executed == 0  # per-obs-step chunks


# ----------------------------------------------------------------------------- inference and counting
@pytest.mark.parametrize("method", METHODS)
def test_denoiser_calls_per_chunk(method):
    cfg = tiny_config(method)
    policy = make_policy(cfg, stats()).eval()
    out = policy.predict_action_chunk(make_obs(cfg))
    assert out.shape == (2, cfg.chunk_size, D) and torch.isfinite(out).all()
    parts = cfg.num_parts if method == "wbvima" else 1
    assert denoiser_calls(policy) == parts * K


def test_ddpm_sampler_runs_every_training_step():
    cfg = tiny_config(
        "dp", diffusion=DiffusionConfig(sampler="ddpm", num_train_timesteps=12, num_inference_steps=None)
    )
    policy = make_policy(cfg, stats()).eval()
    policy.predict_action_chunk(make_obs(cfg))
    assert denoiser_calls(policy) == 12


@pytest.mark.parametrize("method", METHODS)
def test_save_load_gives_identical_sampling(method, tmp_path):
    cfg = tiny_config(method)
    policy = make_policy(cfg, stats())
    policy(make_batch(cfg))[0].backward()  # make sure nothing depends on untouched init state
    policy.eval()
    policy.save_pretrained(tmp_path)
    loaded = Policy.from_pretrained(tmp_path)
    assert type(loaded) is type(policy) and to_dict(loaded.config) == to_dict(policy.config)
    obs = make_obs(cfg)
    torch.manual_seed(5)
    a = policy.predict_action_chunk(obs)
    torch.manual_seed(5)
    b = loaded.predict_action_chunk(obs)
    assert torch.equal(a, b)
    policy.generator = torch.Generator().manual_seed(1)
    loaded.generator = torch.Generator().manual_seed(1)
    assert torch.equal(policy.predict_action_chunk(obs), loaded.predict_action_chunk(obs))


# ------------------------------------------------------------------------------------------- losses
@pytest.mark.parametrize("method", METHODS)
def test_padded_steps_do_not_change_the_loss(method):
    cfg = tiny_config(method, **({"dropout": 0.0} if method == "wbvima" else {}))
    policy = make_policy(cfg, stats())
    batch = make_batch(cfg)
    batch[ACTION_IS_PAD][0, -3:] = True
    garbage = dict(batch)
    garbage[ACTION] = batch[ACTION].clone()
    garbage[ACTION][0, -3:] = 5.0
    changed = dict(batch)
    changed[ACTION] = batch[ACTION].clone()
    changed[ACTION][0, 1] += 0.5
    losses = []
    for b in (batch, garbage, changed):
        torch.manual_seed(0)
        losses.append(float(policy(b)[0].detach()))
    assert losses[0] == losses[1]
    assert losses[0] != losses[2]


# ---------------------------------------------------------------------------------------- validation
@pytest.mark.parametrize(
    "method, key, shape, match",
    [
        (
            "dp",
            OBS_IMAGES,
            (2, 2, 2, 3, 40, 40),
            r"batch\['images'\] must be \(B=2, To=2, V=2, 3, H=40, W=44\)",
        ),
        ("dp", OBS_IMAGES, (2, 2, 3, 40, 44), r"batch\['images'\] must be"),
        ("dp3", OBS_POINTS, (2, 2, 31, 3), r"batch\['points'\] must be \(B=2, To=2, N=32, C=3\)"),
        ("wbvima", OBS_POINTS, (2, 2, 32, 3), r"batch\['points'\] must be \(B=2, To=2, N=32, C=6\)"),
        ("dp3", OBS_STATE, (2, D), r"batch\['state'\] must be \(B, 2, 33\)"),
    ],
)
def test_bad_input_shapes_name_the_key_and_the_expected_shape(method, key, shape, match):
    cfg = tiny_config(method)
    policy = make_policy(cfg, stats())
    obs = make_obs(cfg)
    obs[key] = torch.rand(shape)
    with pytest.raises(ValueError, match=match):
        policy.predict_action_chunk(obs)
    missing = {k: v for k, v in make_obs(cfg).items() if k != key}
    with pytest.raises(KeyError, match=key):
        policy.predict_action_chunk(missing)


def test_nan_points_are_rejected():
    cfg = tiny_config("dp3")
    obs = make_obs(cfg)
    obs[OBS_POINTS][0, 0, 0, 0] = float("nan")
    with pytest.raises(ValueError, match=r"'points'\] contains NaN"):
        make_policy(cfg, stats()).predict_action_chunk(obs)


# ------------------------------------------------------------------------------------------------ DP
def test_dp_encoder_is_groupnorm_resnet_per_view_with_train_time_random_crops():
    cfg = tiny_config("dp")
    policy = make_policy(cfg, stats())
    mods = list(policy.modules())
    assert not any(isinstance(m, nn.modules.batchnorm._BatchNorm) for m in mods)
    assert sum(isinstance(m, nn.GroupNorm) for m in policy.model.image_encoders[0].modules()) == 20
    assert len(policy.model.image_encoders) == 2  # one per camera, not shared
    enc = policy.model.image_encoders[0]
    assert 11.1e6 < sum(p.numel() for p in enc.parameters()) < 11.3e6  # ResNet-18 + keypoints + Linear
    obs = make_obs(cfg)
    state = policy.policy_state(policy.normalize(OBS_STATE, obs[OBS_STATE]))
    policy.eval()
    assert torch.equal(
        policy.model.encode(obs[OBS_IMAGES], state), policy.model.encode(obs[OBS_IMAGES], state)
    )
    policy.train()
    a, b = policy.model.encode(obs[OBS_IMAGES], state), policy.model.encode(obs[OBS_IMAGES], state)
    assert not torch.equal(a, b)
    assert a.shape == (2, cfg.n_obs_steps * (2 * 64 + 38))  # views x 64 + state features, no chassis


def test_dp_center_crop_and_uint8_images():
    from dspv2.policies.dp.modeling_dp import crop_images

    x = torch.arange(2 * 3 * 6 * 8.0).reshape(2, 3, 6, 8)
    assert torch.equal(crop_images(x, (4, 4), random=False), x[:, :, 1:5, 2:6])
    r = crop_images(x, (4, 4), random=True)
    for i in range(2):  # every random crop is a contiguous window of its own image
        top, left = divmod(int(r[i, 0, 0, 0]) - i * 144, 8)
        assert torch.equal(r[i], x[i, :, top : top + 4, left : left + 4])
    cfg = tiny_config("dp")
    policy = make_policy(cfg, stats()).eval()
    obs = make_obs(cfg)
    as_uint8 = {**obs, OBS_IMAGES: (obs[OBS_IMAGES] * 255).round().to(torch.uint8)}
    as_float = {**obs, OBS_IMAGES: as_uint8[OBS_IMAGES].float() / 255}
    torch.manual_seed(0)
    a = policy.predict_action_chunk(as_uint8)
    torch.manual_seed(0)
    torch.testing.assert_close(a, policy.predict_action_chunk(as_float))


# ----------------------------------------------------------------------------------------------- DP3
def test_dp3_encoder_uses_xyz_with_layernorm_and_max_pooling():
    cfg = dp3_paper()
    policy = make_policy(tiny_config("dp3", point_channels=(64, 128, 256)), stats())
    enc = policy.model.point_encoder
    assert sum(isinstance(m, nn.LayerNorm) for m in enc.modules()) == 4
    n = sum(p.numel() for p in enc.parameters()) + sum(p.numel() for p in policy.model.state_mlp.parameters())
    assert 60e3 < n < 70e3  # reference: 65 k parameters
    pts = make_obs(policy.config)[OBS_POINTS]
    state = torch.zeros(2, 2, len(policy.features.state_indices()))
    perm = pts[:, :, torch.randperm(pts.shape[2])]
    torch.testing.assert_close(policy.model.encode(pts, state), policy.model.encode(perm, state))
    assert cfg.observation.point_sampling == "fps" and cfg.diffusion.prediction_type == "sample"
    assert cfg.diffusion.inference_steps == 10


# -------------------------------------------------------------------------------------------- WB-VIMA
def test_wbvima_parts_come_from_component_names():
    policy = make_policy(tiny_config("wbvima"), stats())
    feats = policy.features  # parts index the network's features (rotations as 6-D)
    names = [
        [i for c in comps for i in range(feats.slice(c).start, feats.slice(c).stop)]
        for comps in (
            ["chassis"],
            ["torso", "head"],
            ["left_arm", "left_gripper", "right_arm", "right_gripper"],
        )
    ]
    for k, idx in enumerate(names):
        assert policy.model.part_index(k).tolist() == idx
    assert [len(i) for i in names] == [3, 18, 20]
    emb = policy.embodiment
    T, d = 4, 32
    assert [h.cond_dim for h in policy.model.heads] == [d, d + 3 * T, d + 21 * T]
    with pytest.raises(ValueError, match=r"components \['head'\] are in no part"):
        tiny_config(
            "wbvima",
            parts=[
                BodyPart("base", ["chassis"]),
                BodyPart("rest", ["torso", "left_arm", "left_gripper", "right_arm", "right_gripper"]),
            ],
        )
    with pytest.raises(ValueError, match="not a component"):
        tiny_config("wbvima", parts=[BodyPart("all", [*emb.component_names, "tail"])])
    with pytest.raises(ValueError, match="is in parts"):
        tiny_config("wbvima", parts=[BodyPart("a", emb.component_names), BodyPart("b", ["head"])])


def test_wbvima_later_parts_receive_the_earlier_parts_actions():
    policy = make_policy(tiny_config("wbvima"), stats()).eval()
    model = policy.model
    ro = torch.randn(1, 32)
    outs = []
    for base_value in (-0.5, 0.5):
        base = torch.full((1, 4, 3), base_value)
        outs.append(model.decode(ro, torch.Generator().manual_seed(0), given={"base": base}))
    base_idx, torso_idx, arm_idx = (model.part_index(k) for k in range(3))
    assert torch.equal(outs[0][..., base_idx], torch.full((1, 4, 3), -0.5))  # the given chunk, verbatim
    assert not torch.allclose(outs[0][..., torso_idx], outs[1][..., torso_idx])
    assert not torch.allclose(outs[0][..., arm_idx], outs[1][..., arm_idx])
    # and the arms see the torso: fix base and torso, vary only the torso
    a = model.decode(
        ro, torch.Generator().manual_seed(0), given={"base": base, "torso": torch.zeros(1, 4, 18)}
    )
    b = model.decode(
        ro, torch.Generator().manual_seed(0), given={"base": base, "torso": torch.ones(1, 4, 18)}
    )
    assert not torch.allclose(a[..., arm_idx], b[..., arm_idx])
    with pytest.raises(KeyError, match="unknown parts"):
        model.decode(ro, given={"legs": base})


def test_wbvima_training_is_teacher_forced_in_part_order():
    cfg = tiny_config("wbvima", dropout=0.0)
    policy = make_policy(cfg, stats())
    batch = make_batch(cfg)
    emb = policy.embodiment

    def metrics(actions):
        torch.manual_seed(0)
        return policy({**batch, ACTION: actions})[1]

    ref = metrics(batch[ACTION])
    chassis = batch[ACTION].clone()
    chassis[..., emb.slice("chassis")] += 0.3
    arms = batch[ACTION].clone()
    arms[..., emb.slice("left_arm")] += 0.3
    m_chassis, m_arms = metrics(chassis), metrics(arms)
    # upstream ground truth conditions downstream heads; downstream never reaches upstream
    assert m_chassis["loss_torso"] != ref["loss_torso"] and m_chassis["loss_arms"] != ref["loss_arms"]
    assert m_arms["loss_base"] == ref["loss_base"] and m_arms["loss_torso"] == ref["loss_torso"]
    assert ref["loss"] == pytest.approx(ref["loss_base"] + ref["loss_torso"] + ref["loss_arms"], rel=1e-6)


def test_wbvima_attention_never_reads_readout_tokens_and_is_causal():
    pos, is_ro, mask = VisuomotorTransformer.layout(2)
    assert pos.tolist() == [0, 0, 1, 2, 2, 3]
    assert is_ro.tolist() == [False, False, True, False, False, True]
    assert not mask[:, is_ro].any()  # no query attends to a read-out key
    assert not mask.triu(1).any()  # causal
    assert mask[2].tolist() == [True, True, False, False, False, False]  # RO_0 sees prop_0, pcd_0
    trunk = VisuomotorTransformer(32, 2, 4, 4, 0.0, 512).eval()
    tokens = torch.randn(1, 2, 2, 32)
    later = tokens.clone()
    later[:, 1] += 1.0
    a, b = trunk(tokens), trunk(later)
    torch.testing.assert_close(a[:, 0], b[:, 0])  # RO_0 ignores step 1
    assert not torch.allclose(a[:, 1], b[:, 1])


def test_wbvima_weight_decay_only_on_transformer_matrices():
    policy = make_policy(tiny_config("wbvima"), stats())
    decay, no_decay = policy.optim_param_groups()
    assert "weight_decay" not in decay and no_decay["weight_decay"] == 0.0
    expected = {id(p) for p in policy.model.transformer.parameters() if p.ndim >= 2}
    assert {id(p) for p in decay["params"]} == expected
    all_params = {id(p) for p in policy.parameters()}
    assert len(decay["params"]) + len(no_decay["params"]) == len(all_params)
    tokenizer = {id(p) for p in policy.model.point_tokenizer.parameters()}
    heads = {id(p) for p in policy.model.heads.parameters()}
    assert not (tokenizer | heads) & {id(p) for p in decay["params"]}
    opt = torch.optim.AdamW(policy.optim_param_groups(), lr=1e-3, weight_decay=0.1)
    assert [g["weight_decay"] for g in opt.param_groups] == [0.1, 0.0]


def test_wbvima_proprio_chassis_flag():
    cfg = tiny_config("wbvima", proprio_chassis=True)
    policy = make_policy(cfg, stats())
    f = policy.features.dim  # 41: the state features with 6-D rotations
    assert policy.model.proprio_tokenizer.mlp[0].in_features == f
    assert make_policy(tiny_config("wbvima"), stats()).model.proprio_tokenizer.mlp[0].in_features == f - 3


# ------------------------------------------------------------------------------------------- configs
CONFIG_FUNCS = {
    "dp": (dp_paper, dp_small),
    "dp3": (dp3_paper, dp3_small),
    "wbvima": (wb_paper, wb_small),
}


@pytest.mark.parametrize("method", METHODS)
def test_yaml_configs_match_the_config_functions(method):
    paper, small = CONFIG_FUNCS[method]
    for kind, fn in (("paper", paper), ("small", small)):
        path = ROOT / "configs" / "policy" / f"{method}_{kind}.yaml"
        loaded = load_config(PolicyConfig, path)
        assert loaded.type_name == method
        assert to_dict(loaded) == to_dict(fn()), path
    assert to_dict(paper()) == to_dict(from_dict(PolicyConfig, {"type": method}))  # defaults = paper


def test_reference_defaults():
    dp = dp_paper()
    assert (dp.n_obs_steps, dp.chunk_size, dp.n_action_steps) == (2, 16, 8)
    assert dp.unet.down_dims == (256, 512, 1024) and dp.diffusion.prediction_type == "epsilon"
    assert dp.diffusion.sampler == "ddim" and dp.diffusion.inference_steps == 16
    assert dp.optimizer.lr == 1e-4 and dp.optimizer.betas == (0.95, 0.999) and dp.recommended_ema_decay
    assert dp.normalization == "min_max_11" and dp.observation.pointcloud is None
    assert dp3_paper().unet.down_dims == (512, 1024, 2048) and dp3_paper().observation.num_points == 1024
    wb = wb_paper()
    assert wb.observation.num_points == 4096 and wb.observation.point_sampling == "random"
    assert wb.optimizer.lr == 7e-4 and wb.optimizer.grad_clip_norm == 1.0 and wb.recommended_ema_decay is None
    for fn in (dp_paper, dp3_paper, wb_paper):
        d = fn().diffusion
        assert (d.num_train_timesteps, d.beta_schedule, d.clip_sample) == (100, "squaredcos_cap_v2", True)


@pytest.mark.parametrize(
    "method, overrides, match",
    [
        ("dp", {"chunk_size": 10}, "multiple of 2"),
        ("dp", {"n_action_steps": 16}, "n_action_steps must be in"),
        ("dp", {"crop_shape": [200, 300]}, "crop_shape"),
        ("dp", {"crop_shape": [32, 288]}, "larger than 32 px"),
        ("dp", {"observation": {"views": []}}, "at least one RGB camera"),
        ("dp", {"normalization": "min_max_01"}, "min_max_11"),
        ("dp3", {"observation": {"num_points": None}}, "consumes only points"),
        ("dp3", {"observation": {"voxel_colors": True, "num_points": 64}}, "xyz only"),
        ("wbvima", {"observation": {"voxel_colors": False, "num_points": 64}}, "coloured points"),
        ("wbvima", {"n_action_steps": 9}, "n_action_steps must be in"),
        ("wbvima", {"num_heads": 7}, "must divide"),
    ],
)
def test_configs_reject_nonsense(method, overrides, match):
    base = to_dict(CONFIG_FUNCS[method][0]())
    data = {**base, **overrides}
    if "observation" in overrides:
        data["observation"] = {**base["observation"], **overrides["observation"]}
    with pytest.raises(ConfigError, match=match):
        from_dict(PolicyConfig, data)


def test_small_configs_build():
    for method, (_, small) in CONFIG_FUNCS.items():
        policy = make_policy(small(), stats())
        assert isinstance(policy, Policy) and policy.name == method
    assert isinstance(make_policy(tiny_config("dp"), stats()), DPPolicy)
    assert isinstance(make_policy(tiny_config("wbvima"), stats()), WBVIMAPolicy)


# ------------------------------------------------------------------------ cache -> trainer -> checkpoint
@pytest.fixture(scope="module")
def cache(tmp_path_factory):
    from dspv2.data.episode import write_episode
    from dspv2.data.preprocess import PreprocessConfig, preprocess
    from dspv2.data.synthetic import make_synthetic_episode

    root = tmp_path_factory.mktemp("baselines")
    for i in range(3):
        write_episode(
            root / "episodes" / f"episode_{i:06d}.hdf5", make_synthetic_episode(10, (40, 44), seed=i)
        )
    cfg = PreprocessConfig(
        episodes=str(root / "episodes"),
        out=str(root / "cache"),
        image_size=(40, 44),
        pointcloud=PC,
        voxel_colors=True,
        workers=1,
        progress=False,
    )
    assert not preprocess(cfg)["errors"]
    return root


@pytest.mark.parametrize("method", METHODS)
def test_trains_from_a_cache_and_restores(method, cache, tmp_path):
    """The trainer, the dataset windows (WB-VIMA's per-step chunks) and from_pretrained fit together."""
    from dspv2.data.dataset import DatasetConfig, build_datasets, collate_samples
    from dspv2.training.checkpoint import last_checkpoint
    from dspv2.training.config import TrainConfig
    from dspv2.training.trainer import train

    policy_cfg = tiny_config(method)
    data = DatasetConfig(cache_dir=str(cache / "cache"), val_fraction=0.34)
    data.image_augmentation.enabled = False  # DP's only augmentation is its own random crop
    cfg = TrainConfig(
        policy=policy_cfg,
        dataset=data,
        output_dir=str(tmp_path),
        run_name=method,
        steps=2,
        batch_size=4,
        num_workers=0,
        save_freq=2,
        val_freq=2,
        val_batches=1,
        progress=False,
    )
    ckpt = last_checkpoint(train(cfg))
    policy = Policy.from_pretrained(ckpt / "pretrained")
    assert policy.name == method
    train_ds, _, _ = build_datasets(data, policy.config, seed=0)
    batch = collate_samples([train_ds[i] for i in (0, 9)])  # first and last frame of an episode
    assert batch[ACTION].shape == (2, policy.config.action_window[1], D)
    assert (
        batch[ACTION_IS_PAD][1].sum() == policy.config.action_window[1] - 1 + policy.config.action_window[0]
    )
    obs = {k: batch[k] for k in policy.config.input_keys}
    assert policy.predict_action_chunk(obs).shape == (2, policy.config.chunk_size, D)
