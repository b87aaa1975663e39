"""The DSPv2 policy end to end on a tiny configuration: API, units, gradients, persistence, learning."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from dspv2.configs import ConfigError, from_dict, load_config, to_dict
from dspv2.constants import ACTION, ACTION_IS_PAD, OBS_IMAGES, OBS_STATE, OBS_VOXEL_COORDS, OBS_VOXEL_FEATS
from dspv2.embodiment import FeatureLayout, get_embodiment
from dspv2.geometry import quat_standardize
from dspv2.models.dense_head import DenseHeadConfig
from dspv2.models.qformer import QFormerConfig
from dspv2.models.readout import ReadoutConfig
from dspv2.models.vision import VisionEncoderConfig
from dspv2.normalization import NormalizationStats, feature_stats
from dspv2.policies import DSPv2Config, DSPv2Policy, Policy, PolicyConfig
from dspv2.policies.dspv2.configuration_dspv2 import paper_config, small_config

IMG = (28, 28)
EMB = get_embodiment("s1")
pytestmark = pytest.mark.usefixtures("single_thread")


def tiny_config(**kw) -> DSPv2Config:
    from tests_helpers import tiny_dspv2_config

    return tiny_dspv2_config(28, **kw)


def random_state(n: int, rng: np.random.Generator) -> np.ndarray:
    v = rng.uniform(-0.5, 1.0, (n, EMB.dim))
    for s in EMB.quaternion_slices():
        v[:, s] = quat_standardize(rng.normal(size=(n, 4)))
    v[:, [17, 25]] = rng.uniform(0, 1, (n, 2))
    return v


def make_batch(b: int, seed: int = 0, t: int = 8, empty: tuple[int, ...] = ()) -> dict[str, torch.Tensor]:
    rng = np.random.default_rng(seed)
    coords, feats = [], []
    for i in range(b):
        if i in empty:
            continue
        xyz = rng.uniform([0.2, -0.5, 0.0], [1.8, 0.5, 1.2], (200, 3))
        c = np.unique(np.floor(xyz / 0.02).astype(np.int32), axis=0)
        coords.append(np.concatenate([np.full((len(c), 1), i, np.int32), c], 1))
        feats.append(((c + 0.5) * 0.02).astype(np.float32))
    return {
        OBS_IMAGES: torch.from_numpy(rng.integers(0, 256, (b, 2, 3, *IMG), dtype=np.uint8)),
        OBS_STATE: torch.from_numpy(random_state(b, rng)).float(),
        OBS_VOXEL_COORDS: torch.from_numpy(np.concatenate(coords) if coords else np.zeros((0, 4), np.int32)),
        OBS_VOXEL_FEATS: torch.from_numpy(np.concatenate(feats) if feats else np.zeros((0, 3), np.float32)),
        ACTION: torch.from_numpy(np.stack([random_state(t, rng) for _ in range(b)])).float(),
        ACTION_IS_PAD: torch.zeros(b, t, dtype=torch.bool),
    }


def obs_of(batch):
    return {k: v for k, v in batch.items() if k not in (ACTION, ACTION_IS_PAD)}


def stats_for(batch) -> NormalizationStats:
    return feature_stats(FeatureLayout(EMB), batch[OBS_STATE].numpy(), batch[ACTION].numpy())


def test_predict_units_quaternions_queue_and_passes():
    batch = make_batch(3)
    policy = DSPv2Policy(tiny_config(n_action_steps=5), stats_for(batch)).eval()
    chunk = policy.predict_action_chunk(obs_of(batch))
    assert chunk.shape == (3, 8, 33)
    for s in EMB.quaternion_slices():
        q = chunk[..., s]
        assert torch.allclose(q.norm(dim=-1), torch.ones(3, 8), atol=1e-5) and (q[..., 3] >= 0).all()
    assert policy.model.head.last_num_passes == 3  # ceil(log2 8)
    # select_action: one network call per n_action_steps, returning the chunk in order
    policy.reset()
    first = [policy.select_action(obs_of(batch)) for _ in range(5)]
    assert torch.allclose(torch.stack(first, 1), chunk[:, :5], atol=1e-5)
    assert len(policy._queue) == 0
    policy.reset()
    assert len(policy._queue) == 0


def test_padded_voxels_do_not_change_actions_and_empty_clouds_are_finite():
    batch = make_batch(2, empty=(1,))
    policy = DSPv2Policy(tiny_config(), stats_for(make_batch(2))).eval()
    out = policy.predict_action_chunk(obs_of(batch))
    assert torch.isfinite(out).all()
    # sample 1 has no voxels; sample 0's output must not depend on the batch composition
    alone = {
        k: (v[:1] if k not in (OBS_VOXEL_COORDS, OBS_VOXEL_FEATS) else v) for k, v in obs_of(batch).items()
    }
    assert torch.allclose(policy.predict_action_chunk(alone), out[:1], atol=1e-5)
    # gradients through an empty cloud are finite too
    policy.train()
    loss, _ = policy(batch)
    loss.backward()
    assert all(torch.isfinite(p.grad).all() for p in policy.parameters() if p.grad is not None)


def test_gradients_reach_every_trainable_part_but_not_a_frozen_backbone():
    batch = make_batch(2)
    for mode in ("lora", "frozen"):
        cfg = tiny_config(
            vision=VisionEncoderConfig(
                pretrained=None, finetune=mode, hidden_size=32, num_layers=1, num_heads=2
            )
        )
        policy = DSPv2Policy(cfg, stats_for(batch)).train()
        loss, _ = policy(batch)
        loss.backward()
        named = dict(policy.model.named_parameters())
        backbone = {n: p for n, p in named.items() if n.startswith("vision_encoder.backbone.")}
        lora = {n: p for n, p in backbone.items() if "lora_" in n}
        if mode == "lora":
            assert lora and all(p.grad is not None for p in lora.values())
            # lora_B starts at zero, so at step 0 only lora_B receives a non-zero gradient
            assert all(p.grad.abs().sum() > 0 for n, p in lora.items() if "lora_B" in n)
            assert all(p.grad is None for n, p in backbone.items() if n not in lora)
        else:
            assert not lora and all(p.grad is None and not p.requires_grad for p in backbone.values())
        for prefix in (
            "sparse_encoder.stem_conv",
            "sparse_encoder.stages",
            "qformer.",
            "readout.",
            "head.",
            "state_encoder.",
        ):
            grads = [p.grad for n, p in named.items() if n.startswith(prefix) and p.requires_grad]
            assert grads and all(g is not None for g in grads), f"no gradient reaches {prefix} ({mode})"
            assert any(g.abs().sum() > 0 for g in grads), prefix


def test_state_masking_only_in_training_and_chassis_hidden():
    batch = make_batch(2)
    policy = DSPv2Policy(tiny_config(), stats_for(batch))
    policy.eval()
    a = policy.predict_action_chunk(obs_of(batch))
    b = policy.predict_action_chunk(obs_of(batch))
    assert torch.equal(a, b), "inference must be deterministic (the authors masked the state at test time)"
    moved = obs_of(batch)
    moved[OBS_STATE] = moved[OBS_STATE].clone()
    moved[OBS_STATE][:, :3] += 5.0  # the chassis entries are not shown to the network
    assert torch.equal(policy.predict_action_chunk(moved), a)
    policy.train()
    torch.manual_seed(1)
    l1, _ = policy(batch)
    torch.manual_seed(2)
    l2, _ = policy(batch)
    assert l1.item() != l2.item()


def test_save_load_identical_and_strict(tmp_path):
    batch = make_batch(2)
    policy = DSPv2Policy(tiny_config(), stats_for(batch)).eval()
    out = policy.predict_action_chunk(obs_of(batch))
    policy.save_pretrained(tmp_path / "p")
    cfg = json.loads((tmp_path / "p" / "config.json").read_text())
    assert cfg["type"] == "dspv2" and cfg["vision_backbone"]["hidden_size"] == 32
    loaded = Policy.from_pretrained(tmp_path / "p")
    assert isinstance(loaded, DSPv2Policy) and not loaded.training
    assert torch.equal(loaded.predict_action_chunk(obs_of(batch)), out)
    # strict: a checkpoint of another architecture does not load silently
    cfg["dim_model"] = 64
    (tmp_path / "p" / "config.json").write_text(json.dumps(cfg))
    with pytest.raises(RuntimeError):
        Policy.from_pretrained(tmp_path / "p")
    with pytest.raises(FileNotFoundError, match="missing model.safetensors"):
        (tmp_path / "q").mkdir()
        (tmp_path / "q" / "config.json").write_text("{}")
        Policy.from_pretrained(tmp_path / "q")


def test_from_pretrained_backbone_folder(tmp_path):
    """The real loading path: DINOv2 weights from a local folder through ``from_pretrained``."""
    from transformers import Dinov2Config, Dinov2Model

    Dinov2Model(
        Dinov2Config(hidden_size=32, num_hidden_layers=1, num_attention_heads=2, image_size=28)
    ).save_pretrained(tmp_path / "dino")
    cfg = tiny_config(vision=VisionEncoderConfig(pretrained=str(tmp_path / "dino"), finetune="lora"))
    policy = DSPv2Policy(cfg)
    ref = Dinov2Model.from_pretrained(tmp_path / "dino")
    got = policy.model.vision_encoder.backbone.embeddings.patch_embeddings.projection.weight
    assert torch.equal(got, ref.embeddings.patch_embeddings.projection.weight)


def test_small_model_overfits_a_few_samples():
    """The model learns from its observations: on 4 fixed samples the normalized MSE falls below
    1e-3 within 250 steps, where the best observation-blind predictor (per-step mean) scores ~0.085."""
    torch.manual_seed(0)
    batch = make_batch(4, seed=3)
    no_dropout = {"num_layers": 1, "num_heads": 4, "dropout": 0.0}
    cfg = tiny_config(
        dim_model=64,
        head=DenseHeadConfig(num_layers=2, num_heads=4, dropout=0.0),
        qformer=QFormerConfig(**no_dropout),
        readout=ReadoutConfig(**no_dropout),
    )
    cfg.state_encoder.mask_prob = 0.0
    policy = DSPv2Policy(cfg, stats_for(batch)).train()
    target = policy.normalize(ACTION, batch[ACTION])
    blind = ((target - target.mean(0, keepdim=True)) ** 2).mean().item()
    opt = torch.optim.AdamW(policy.parameters(), lr=3e-3)
    for _ in range(250):
        loss, _ = policy(batch)
        opt.zero_grad()
        loss.backward()
        opt.step()
    assert blind > 0.05 and loss.item() < 1e-3, (blind, loss.item())


def test_bad_inputs_name_key_and_shape():
    batch = make_batch(2)
    policy = DSPv2Policy(tiny_config(), stats_for(batch))
    with pytest.raises(ValueError, match=r"images'\] must be \(2, 2, 3, 28, 28\)"):
        policy({**batch, OBS_IMAGES: batch[OBS_IMAGES][:, :1]})
    with pytest.raises(ValueError, match=r"state'\] must be \(B, 33\)"):
        policy({**batch, OBS_STATE: batch[OBS_STATE][:, :30]})
    with pytest.raises(KeyError, match="missing \\['voxel_coords'"):
        policy({k: v for k, v in batch.items() if k != OBS_VOXEL_COORDS})
    bad = batch[OBS_STATE].clone()
    bad[1, 20] = float("nan")
    with pytest.raises(ValueError, match=r"NaN/inf at samples \[1\], components \['right_arm'\]"):
        policy.predict_action_chunk({**obs_of(batch), OBS_STATE: bad})
    with pytest.raises(ValueError, match=r"action'\] must be \(2, 8, 33\)"):
        policy({**batch, ACTION: batch[ACTION][:, :4]})


def test_configs_paper_small_yaml_and_validation(tmp_path):
    paper = paper_config()
    assert (paper.dim_model, paper.sparse.max_tokens, paper.qformer.num_queries, paper.chunk_size) == (
        512,
        300,
        300,
        16,
    )
    assert paper.vision.pretrained == "facebook/dinov2-base" and paper.vision.finetune == "lora"
    assert paper.observation.image_size == (224, 224) and len(paper.observation.views) == 4
    assert paper.observation.pointcloud.voxel_size == 0.005 and paper.optimizer.lr == 3e-4
    assert (paper.vision.lora_r, paper.vision.lora_alpha, paper.vision.lora_dropout) == (16, 16.0, 0.1)
    for name, ref in (("dspv2_paper", paper), ("dspv2_small", small_config())):
        cfg = load_config(PolicyConfig, f"configs/policy/{name}.yaml")
        assert to_dict(cfg) == to_dict(ref), (
            f"configs/policy/{name}.yaml drifted from {name.split('_')[1]}_config()"
        )
    assert from_dict(PolicyConfig, to_dict(paper)) == paper
    with pytest.raises(ConfigError, match="unknown config field"):
        load_config(PolicyConfig, "configs/policy/dspv2_small.yaml", ["qformer.num_layer=3"])
    with pytest.raises(ConfigError, match="n_action_steps"):
        load_config(PolicyConfig, "configs/policy/dspv2_small.yaml", ["n_action_steps=20"])
    with pytest.raises(ConfigError, match="num_heads"):
        load_config(PolicyConfig, "configs/policy/dspv2_small.yaml", ["head.num_heads=7"])


def test_action_loss_weights_from_the_command_line_reach_the_head():
    cfg = load_config(
        PolicyConfig,
        "configs/policy/dspv2_small.yaml",
        ["action_loss_weights={chassis.dyaw: 30, chassis: 10}"],
    )
    assert cfg.action_loss_weights == {"chassis.dyaw": 30, "chassis": 10}
    vec = cfg.action_loss_weight_vector()
    assert vec[:3] == [10.0, 10.0, 30.0] and set(vec[3:]) == {1.0}
    assert from_dict(PolicyConfig, to_dict(cfg)) == cfg
    cfg = load_config(PolicyConfig, "configs/policy/dspv2_small.yaml", ["action_loss_weights.chassis=10"])
    assert cfg.action_loss_weight_vector()[:3] == [10.0, 10.0, 10.0]
    assert small_config().action_loss_weight_vector() is None  # the paper weighs every entry 1
    policy = DSPv2Policy(tiny_config(action_loss_weights={"chassis": 10}), stats_for(make_batch(2)))
    assert policy.model.head.loss_weights.tolist()[:4] == [10.0, 10.0, 10.0, 1.0]
    with pytest.raises(ConfigError, match="action_loss_weights.*'torso_camera'"):
        load_config(PolicyConfig, "configs/policy/dspv2_small.yaml", ["action_loss_weights.torso_camera=2"])
    with pytest.raises(ConfigError, match="action_loss_weights.*'chassis' must be finite and >= 0"):
        load_config(PolicyConfig, "configs/policy/dspv2_small.yaml", ["action_loss_weights.chassis=-1"])


def test_small_cpu_train_yaml_is_the_quickstart_recipe():
    from dspv2.quickstart import cpu_dataset
    from dspv2.training.config import TrainConfig

    cfg = load_config(TrainConfig, "configs/train/small_cpu.yaml")
    assert to_dict(cfg.policy) == to_dict(small_config()), "small_cpu.yaml drifted from small_config()"
    assert to_dict(cfg.dataset) == to_dict(cpu_dataset("data/cache")), (
        "small_cpu.yaml drifted from cpu_dataset()"
    )


def test_pick_and_place_cpu_yaml_is_the_quickstart_recipe():
    from dspv2.quickstart import QuickstartConfig, cpu_dataset, cpu_policy
    from dspv2.training.config import TrainConfig

    cfg = load_config(TrainConfig, "configs/train/pick_and_place_cpu.yaml")
    quick = QuickstartConfig()
    assert to_dict(cfg.policy) == to_dict(cpu_policy()) == to_dict(quick.policy), (
        "yaml drifted from cpu_policy()"
    )
    assert to_dict(cfg.dataset) == to_dict(cpu_dataset("data/pnp/cache", image_augmentation=False))
    assert cfg.steps == quick.steps and cfg.batch_size == quick.batch_size
    assert quick.policy.vision.backbone == "conv" and quick.policy.object_aux.names == ("basket",)
    assert not quick.image_augmentation and quick.expert_kwargs["stop_spread"] == [0.08, 0.10]


def test_quickstart_refuses_an_auxiliary_object_the_task_does_not_track():
    from dspv2.quickstart import QuickstartConfig

    with pytest.raises(ValueError, match=r"not tracked by task 'Bowling'.*\['ball'\]"):
        QuickstartConfig(task="Bowling", expert_kwargs={})
    cfg = load_config(
        QuickstartConfig, None, ["task=Bowling", "expert_kwargs={}", "policy.object_aux.names=[ball]"]
    )
    assert cfg.policy.object_aux.names == ("ball",)


def test_quickstart_refuses_a_variant_the_task_does_not_have():
    from dspv2.quickstart import QuickstartConfig

    assert QuickstartConfig(eval_variants=["light", "spatial"]).eval_variants == ["light", "spatial"]
    with pytest.raises(ValueError, match=r"unknown \['dark'\].*'PickAndPlace' has the variants"):
        QuickstartConfig(eval_variants=["light", "dark"])
    with pytest.raises(ValueError, match="listed twice"):
        QuickstartConfig(eval_variants=["light", "light"])


def test_cpu_benchmark_yaml_is_the_measured_learning_curve_cell():
    """The one-command recipe trains exactly what benchmarks/learning_curve.py measured (cell lo8_s0)."""
    from dspv2.quickstart import QuickstartConfig, cpu_policy, train_config

    cfg = load_config(QuickstartConfig, "configs/quickstart/cpu_benchmark.yaml")
    assert to_dict(cfg.policy) == to_dict(cpu_policy()) and not cfg.image_augmentation
    assert (cfg.episodes, cfg.steps, cfg.batch_size, cfg.torch_threads) == (200, 6000, 16, 2)
    assert cfg.after_success_steps == cfg.label_only_tail == 8 and cfg.clean_labels
    assert cfg.eval_episodes == 50 and cfg.eval_variants == ["light", "spatial"]
    sys.path.insert(0, str(Path(__file__).parents[1] / "benchmarks"))
    import learning_curve

    measured = learning_curve.train_config(
        [*learning_curve.VARIANTS["conv_noaug_objaux"], "seed=0", "dataset.label_only_tail=8"],
        "runs/cpu_benchmark/cache",
        200,
        6000,
        Path("runs/cpu_benchmark/run"),
    )
    ours = train_config(cfg)
    bookkeeping = ("log_freq", "progress", "dataset")
    assert {k: v for k, v in to_dict(ours).items() if k not in bookkeeping} == {
        k: v for k, v in to_dict(measured).items() if k not in bookkeeping
    }
    assert to_dict(ours.dataset) == {**to_dict(measured.dataset), "max_episodes": None}


def test_two_stage_cpu_benchmark_yaml_is_the_measured_cell_and_its_fine_tune():
    """The two-stage recipe's first run is cell objaux_s0 (on the longer recordings with their tail
    dropped) and its fine-tune is cell ftlo8 started from that run's checkpoint."""
    from dspv2.quickstart import QuickstartConfig, finetune_config, train_config

    cfg = load_config(QuickstartConfig, "configs/quickstart/cpu_benchmark_two_stage.yaml")
    assert (cfg.episodes, cfg.steps, cfg.finetune_steps, cfg.torch_threads) == (200, 6000, 1000, 2)
    assert cfg.after_success_steps == cfg.label_only_tail == 8 and cfg.eval_episodes == 50
    sys.path.insert(0, str(Path(__file__).parents[1] / "benchmarks"))
    import learning_curve

    cell = [*learning_curve.VARIANTS["conv_noaug_objaux"], "seed=0"]
    root, ckpt = Path("runs/cpu_benchmark_two_stage"), "runs/cpu_benchmark_two_stage/run/checkpoints/006000"
    fine = ["dataset.label_only_tail=8", "policy.optimizer.lr=0.0001", "policy.optimizer.warmup_steps=50"]
    pairs = [
        (train_config(cfg), learning_curve.train_config(cell, str(root / "cache"), 200, 6000, root / "run")),
        (
            finetune_config(cfg, ckpt),
            learning_curve.train_config(
                [*cell, f"init_from={ckpt}", *fine], str(root / "cache"), 200, 1000, root / "finetune"
            ),
        ),
    ]
    bookkeeping = ("log_freq", "progress", "dataset")
    for ours, measured in pairs:
        assert {k: v for k, v in to_dict(ours).items() if k not in bookkeeping} == {
            k: v for k, v in to_dict(measured).items() if k not in bookkeeping
        }
    first, second = (to_dict(ours.dataset) for ours, _ in pairs)
    # the measured first run had recordings without the 8 frames: the same as dropping them
    assert first == {**to_dict(pairs[0][1].dataset), "max_episodes": None, "drop_tail": 8}
    assert second == {**to_dict(pairs[1][1].dataset), "max_episodes": None}


def test_init_from_new_channels_starts_a_coloured_cloud_policy_as_the_xyz_one(tmp_path):
    """Fine-tuning a checkpoint trained on xyz voxels with voxel colours on: the stem's colour inputs
    start at zero, so the widened network predicts exactly what the checkpoint did, whatever the
    colours are; without the option the stem's other shape is refused, naming the option."""
    from dataclasses import replace

    from dspv2.training.trainer import _widens, load_init_weights

    batch = make_batch(2, seed=3)
    base = DSPv2Policy(tiny_config(), stats_for(batch)).eval()
    with torch.no_grad():  # move the weights off their initialization so that they are told apart
        for p in base.parameters():
            p.add_(0.01 * torch.randn_like(p))
    base.save_pretrained(tmp_path / "xyz")
    cfg = tiny_config()
    cfg = replace(
        cfg,
        observation=replace(cfg.observation, voxel_colors=True),
        sparse=replace(cfg.sparse, in_channels=6),
    )
    coloured = DSPv2Policy(cfg, stats_for(batch)).eval()
    with pytest.raises(ConfigError, match=r"other shapes \['model\.sparse.*init_from_new_channels=true"):
        load_init_weights(coloured, tmp_path / "xyz")
    widened = load_init_weights(coloured, tmp_path / "xyz", new_channels=True)
    assert len(widened) == 1 and "stem" in widened[0]
    obs = obs_of(batch)
    rgb = torch.rand(len(obs[OBS_VOXEL_FEATS]), 3)
    with torch.no_grad():
        want = base.predict_action_features(obs)
        got = coloured.predict_action_features(
            {**obs, OBS_VOXEL_FEATS: torch.cat([obs[OBS_VOXEL_FEATS], rgb], 1)}
        )
    torch.testing.assert_close(got, want, rtol=1e-5, atol=1e-5)
    assert _widens((8, 3), (8, 6)) and not _widens((8, 3), (9, 3)) and not _widens((3,), (6,))  # inputs only
    wider = replace(tiny_config(), dim_model=64)
    with pytest.raises(ConfigError, match="network differs"):  # other widths are not "new channels"
        load_init_weights(DSPv2Policy(wider, stats_for(batch)), tmp_path / "xyz", new_channels=True)
