"""Episodes -> cache -> dataset -> trainer -> checkpoint, with a tiny policy so it runs in seconds."""

from __future__ import annotations

import contextlib
import json
import os
import shutil
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pytest
import torch
from torch import nn

from dspv2.configs import ConfigError, to_dict
from dspv2.constants import ACTION, ACTION_IS_PAD, OBS_IMAGES, OBS_STATE, OBS_VOXEL_COORDS, OBS_VOXEL_FEATS
from dspv2.data.dataset import DatasetConfig, build_datasets, collate_samples
from dspv2.data.episode import write_episode
from dspv2.data.preprocess import PreprocessConfig, preprocess
from dspv2.data.synthetic import make_synthetic_episode
from dspv2.models.fast_linear import pack_linears
from dspv2.observation import ObservationSpec
from dspv2.pointcloud import PointCloudConfig
from dspv2.policies.base import OptimizerPreset, Policy, PolicyConfig
from dspv2.training.checkpoint import last_checkpoint
from dspv2.training.config import TrainConfig
from dspv2.training.trainer import train

IMG = (16, 16)
PC = PointCloudConfig(voxel_size=0.02)


@PolicyConfig.register("toy_test")
@dataclass
class ToyConfig(PolicyConfig):
    """State + pooled image + pooled voxels -> MLP -> chunk; dropout exercises the RNG handling."""

    hidden: int = 32
    dropout: float = 0.1
    chunk_size: int = 4
    n_action_steps: int = 4
    observation: ObservationSpec = field(
        default_factory=lambda: ObservationSpec(views=["head", "left_wrist"], image_size=IMG, pointcloud=PC)
    )
    optimizer: OptimizerPreset = field(default_factory=lambda: OptimizerPreset(lr=1e-2, warmup_steps=2))


class ToyPolicy(Policy):
    name = "toy_test"
    config_class = ToyConfig

    def __init__(self, config, stats=None):
        super().__init__(config, stats)
        d = self.features.dim
        self.net = nn.Sequential(
            nn.Linear(len(self.features.state_indices()) + 3 + 3, config.hidden),
            nn.ReLU(),
            nn.Dropout(config.dropout),
            nn.Linear(config.hidden, config.chunk_size * d),
        )
        pack_linears(self.net)  # the packed inference path, taken only where a test lowers its threshold

    def _features(self, obs):
        b = obs[OBS_STATE].shape[0]
        img = obs[OBS_IMAGES].float().mean(dim=(1, 3, 4))
        img = img / 255.0 if obs[OBS_IMAGES].dtype == torch.uint8 else img
        pooled = torch.zeros(b, 3).index_add_(
            0, obs[OBS_VOXEL_COORDS][:, 0].long(), obs[OBS_VOXEL_FEATS][:, :3]
        )
        return torch.cat([self.policy_state(obs[OBS_STATE]), img, pooled / 100.0], -1)

    def compute_loss(self, batch):
        pred = self.net(self._features(batch)).view(batch[ACTION].shape)
        err = ((pred - batch[ACTION]) ** 2).mean(-1)
        valid = (~batch[ACTION_IS_PAD]).float()
        loss = ((err * valid).sum(1) / valid.sum(1).clamp_min(1)).mean()  # every sample weighs the same
        return loss, {"mse": float(loss)}

    def generate_actions(self, obs):
        b = obs[OBS_STATE].shape[0]
        return self.net(self._features(obs)).view(b, self.config.chunk_size, self.features.dim)


def _write_episodes(folder: Path, n: int, frames: int = 10) -> list[Path]:
    return [
        write_episode(folder / f"episode_{i:06d}.hdf5", make_synthetic_episode(frames, IMG, seed=i))
        for i in range(n)
    ]


@pytest.fixture()
def cache(tmp_path):
    eps = tmp_path / "episodes"
    _write_episodes(eps, 3)
    cfg = PreprocessConfig(
        episodes=str(eps),
        out=str(tmp_path / "cache"),
        image_size=IMG,
        pointcloud=PC,
        workers=1,
        progress=False,
    )
    meta = preprocess(cfg)
    return tmp_path, cfg, meta


def test_preprocess_is_idempotent_and_refuses_mixed_settings(cache):
    tmp_path, cfg, meta = cache
    assert meta["counts"]["written"] == 3 and not meta["errors"]
    files = sorted((tmp_path / "cache" / "episodes").glob("*.h5"))
    before = {f: (f.stat().st_mtime_ns, f.read_bytes()) for f in files}
    meta2 = preprocess(cfg)
    assert meta2["counts"] == {"written": 0, "cached": 3, "skipped": 0, "error": 0}
    assert {f: (f.stat().st_mtime_ns, f.read_bytes()) for f in files} == before, (
        "re-running rewrote the cache"
    )
    import h5py

    with h5py.File(files[0], "r") as f:
        ep = make_synthetic_episode(10, IMG, seed=0)
        np.testing.assert_array_equal(f["state"][:], ep.state)  # no transform applied twice
        assert f["images/head"].shape == (10, 3, *IMG)
        assert f["voxels/offsets"][-1] == len(f["voxels/coords"]) > 0
    other = PreprocessConfig(**{**to_dict(cfg), "image_size": (24, 24), "pointcloud": PC})
    with pytest.raises(ConfigError, match="other settings"):
        preprocess(other)


def test_preprocess_overwrite_rebuilds_with_new_settings(cache):
    tmp_path, cfg, _ = cache
    new = PreprocessConfig(**{**to_dict(cfg), "image_size": (24, 24), "pointcloud": PC, "overwrite": True})
    meta = preprocess(new)
    assert meta["counts"]["written"] == 3 and not meta["errors"]
    import h5py

    with h5py.File(tmp_path / "cache" / "episodes" / "episode_000000.h5", "r") as f:
        assert f["images/head"].shape[-2:] == (24, 24)


def test_preprocess_reports_corrupt_episode_and_keeps_others(tmp_path):
    eps = tmp_path / "episodes"
    paths = _write_episodes(eps, 3)
    data = paths[1].read_bytes()
    paths[1].write_bytes(data[: len(data) // 3])  # truncated file
    cfg = PreprocessConfig(
        episodes=str(eps),
        out=str(tmp_path / "cache"),
        image_size=IMG,
        pointcloud=PC,
        workers=1,
        progress=False,
    )
    meta = preprocess(cfg)
    assert meta["counts"]["written"] == 2 and list(meta["errors"]) == ["episode_000001"]
    assert "episode_000001.hdf5" in meta["errors"]["episode_000001"]


def test_windows_padding_and_sparse_collate(cache):
    tmp_path, _, _ = cache
    policy_cfg = ToyConfig()
    ds_cfg = DatasetConfig(cache_dir=str(tmp_path / "cache"), val_fraction=0.0)
    train_ds, val_ds, stats = build_datasets(ds_cfg, policy_cfg, seed=0)
    assert val_ds is None and len(train_ds) == 30
    ep = make_synthetic_episode(10, IMG, seed=0)
    last = train_ds[9]  # episode 0, frame 9: the last frame
    assert last[ACTION_IS_PAD].tolist() == [False, True, True, True]
    np.testing.assert_allclose(last[ACTION][0], ep.action[9], rtol=1e-6)
    assert np.all(last[ACTION][1:, :3] == 0), "padding must not move the chassis"
    np.testing.assert_allclose(last[ACTION][1:, 3:], np.repeat(ep.action[9:, 3:], 3, 0), rtol=1e-6)
    mid = train_ds[3]
    np.testing.assert_allclose(mid[ACTION], ep.action[3:7], rtol=1e-6)
    np.testing.assert_allclose(mid[OBS_STATE], ep.state[3], rtol=1e-6)
    # an empty cloud in the middle of a batch must keep every sample aligned with its voxels
    samples = [train_ds[i] for i in (0, 11, 25)]
    samples[1] = {
        **samples[1],
        OBS_VOXEL_COORDS: np.zeros((0, 3), np.int32),
        OBS_VOXEL_FEATS: np.zeros((0, 3), np.float32),
    }
    batch = collate_samples(samples)
    counts = torch.bincount(batch[OBS_VOXEL_COORDS][:, 0].long(), minlength=3).tolist()
    assert counts == [len(samples[0][OBS_VOXEL_COORDS]), 0, len(samples[2][OBS_VOXEL_COORDS])]
    assert batch[OBS_IMAGES].shape == (3, 2, 3, *IMG) and batch[OBS_IMAGES].dtype == torch.uint8
    # statistics come from the training split, over the policy's features (6-D rotations)
    assert len(stats.features[ACTION].low) == 41


def test_label_only_tail_keeps_the_tail_as_labels_not_anchors(cache):
    """The last frames of an episode stop anchoring samples but stay the later rows of earlier
    chunks (real actions, not padding); a tail as long as an episode is refused by name."""
    tmp_path, _, _ = cache
    ds_cfg = DatasetConfig(cache_dir=str(tmp_path / "cache"), val_fraction=0.0, label_only_tail=3)
    train_ds, _, _ = build_datasets(ds_cfg, ToyConfig(), seed=0)
    assert len(train_ds) == 3 * 7
    assert train_ds.episode_of(6) == ("episode_000000", 6) and train_ds.episode_of(7)[1] == 0
    ep = make_synthetic_episode(10, IMG, seed=0)
    last = train_ds[6]  # the last anchor: its chunk reaches the episode's last frame, unpadded
    assert not last[ACTION_IS_PAD].any()
    np.testing.assert_allclose(last[ACTION], ep.action[6:10], rtol=1e-6)
    with pytest.raises(ConfigError, match=r"label_only_tail=10 leave no frame.*episode_000000"):
        build_datasets(
            DatasetConfig(cache_dir=str(tmp_path / "cache"), label_only_tail=10), ToyConfig(), seed=0
        )
    with pytest.raises(ValueError, match="label_only_tail"):
        DatasetConfig(label_only_tail=-1)


def test_drop_tail_leaves_the_last_frames_out_as_if_never_recorded(cache):
    """``drop_tail`` cuts the episode before anything else: the dropped frames anchor nothing, the
    chunks that would reach them are padded as at a recorded end (the chassis standing still), and a
    label-only tail counts from the new end."""
    tmp_path, _, _ = cache
    root = str(tmp_path / "cache")
    dropped = DatasetConfig(cache_dir=root, val_fraction=0.0, drop_tail=3)
    ds, _, stats = build_datasets(dropped, ToyConfig(), seed=0)
    ep = make_synthetic_episode(10, IMG, seed=0)
    from dspv2.configs import to_dict
    from dspv2.normalization import feature_stats

    eps = [make_synthetic_episode(10, IMG, seed=i) for i in range(3)]
    toy = ToyConfig()
    kept = feature_stats(  # the statistics describe the kept frames only
        toy.features,
        np.concatenate([e.state[:7] for e in eps]),
        np.concatenate([e.action[:7] for e in eps]),
        *toy.normalization_quantiles,
        dropped.stats_range_floor,
    )
    np.testing.assert_allclose(stats.features["action"].low, kept.features["action"].low, rtol=1e-5)
    np.testing.assert_allclose(stats.features["state"].high, kept.features["state"].high, rtol=1e-5)
    _, _, full = build_datasets(DatasetConfig(cache_dir=root, val_fraction=0.0), ToyConfig(), seed=0)
    assert to_dict(stats) != to_dict(full)
    assert len(ds) == 3 * 7 and ds.episode_of(7) == ("episode_000001", 0)
    last = ds[6]  # frame 6 is now the episode's end: rows past it are padding, not frames 7-9
    assert last[ACTION_IS_PAD].tolist() == [False, True, True, True]
    np.testing.assert_allclose(last[ACTION][0], ep.action[6], rtol=1e-6)
    assert not np.allclose(last[ACTION][1], ep.action[7], rtol=1e-3)
    both, _, _ = build_datasets(
        DatasetConfig(cache_dir=root, val_fraction=0.0, drop_tail=3, label_only_tail=2), ToyConfig(), seed=0
    )
    assert len(both) == 3 * 5
    np.testing.assert_allclose(both[4][ACTION][:3], ep.action[4:7], rtol=1e-6)
    assert both[4][ACTION_IS_PAD].tolist() == [False, False, False, True]
    with pytest.raises(ConfigError, match=r"drop_tail=8 and dataset.label_only_tail=2 leave no frame"):
        build_datasets(DatasetConfig(cache_dir=root, drop_tail=8, label_only_tail=2), ToyConfig(), seed=0)
    with pytest.raises(ValueError, match="drop_tail must be >= 0"):
        DatasetConfig(drop_tail=-1)


def test_init_from_fine_tunes_the_checkpoints_weights_with_its_statistics(cache):
    """``init_from`` starts from another run's weights and normalization (not fresh ones, not
    statistics recomputed from this run's split) with a fresh schedule; another network is refused."""
    from safetensors.torch import load_file

    tmp_path, _, _ = cache
    base = last_checkpoint(train(_train_cfg(tmp_path, 3, "base"))) / "pretrained"
    fine_cfg = _train_cfg(tmp_path, 2, "fine")
    fine_cfg.dataset.val_fraction = 0.0  # another split: recomputed statistics would differ
    fine_cfg.seed = 7  # another seed: a fresh initialization would differ
    fine_cfg.init_from = str(tmp_path / "runs" / "base")  # a run folder: its last checkpoint
    fine = last_checkpoint(train(fine_cfg)) / "pretrained"
    fresh_cfg = _train_cfg(tmp_path, 2, "fresh")
    fresh_cfg.dataset.val_fraction, fresh_cfg.seed = 0.0, 7
    fresh = last_checkpoint(train(fresh_cfg)) / "pretrained"
    assert json.loads((fine / "normalization.json").read_text()) == json.loads(
        (base / "normalization.json").read_text()
    )
    assert json.loads((fresh / "normalization.json").read_text()) != json.loads(
        (base / "normalization.json").read_text()
    )
    w_base, w_fine, w_fresh = (load_file(str(d / "model.safetensors")) for d in (base, fine, fresh))
    lr, steps = ToyConfig().optimizer.lr, 2
    moved = max(float((w_fine[k] - w_base[k]).abs().max()) for k in w_base)
    assert moved <= 1.5 * lr * steps, "two Adam steps move each weight by about lr at most"
    assert max(float((w_fresh[k] - w_base[k]).abs().max()) for k in w_base) > 10 * lr * steps
    wider = _train_cfg(tmp_path, 2, "wider")
    wider.policy = ToyConfig(hidden=48)
    wider.init_from = str(base)
    with pytest.raises(ConfigError, match="network differs.*other shapes"):
        train(wider)
    wider.init_from = str(tmp_path / "nowhere")
    with pytest.raises(FileNotFoundError, match="init_from"):
        train(wider)


def test_dataset_rejects_incompatible_cache(cache):
    tmp_path, _, _ = cache
    cfg = ToyConfig(
        observation=ObservationSpec(
            views=["head"], image_size=IMG, pointcloud=PointCloudConfig(voxel_size=0.005)
        )
    )
    with pytest.raises(ConfigError, match="point cloud settings"):
        build_datasets(DatasetConfig(cache_dir=str(tmp_path / "cache")), cfg, seed=0)
    cfg = ToyConfig(observation=ObservationSpec(views=["head", "nose"], image_size=IMG, pointcloud=PC))
    with pytest.raises(ConfigError, match="lacks views"):
        build_datasets(DatasetConfig(cache_dir=str(tmp_path / "cache")), cfg, seed=0)


def _train_cfg(tmp_path, steps, run="run"):
    return TrainConfig(
        policy=ToyConfig(),
        dataset=DatasetConfig(cache_dir=str(tmp_path / "cache"), val_fraction=0.34),
        output_dir=str(tmp_path / "runs"),
        run_name=run,
        steps=steps,
        batch_size=4,
        num_workers=0,
        log_freq=1,
        save_freq=3,
        val_freq=3,
        val_batches=2,
        progress=False,
    )


def test_the_held_out_loss_is_computed_with_the_current_weights(cache, monkeypatch):
    """Validation runs without autograd, on the cached inference copies of the weights; the trainer's
    fused AdamW step does not bump the weights' version counters, so the logged held-out loss of a
    later validation must still equal that of the checkpoint saved at the same step (it was the
    first validation's weights before: 0.015 logged against 0.0027 for the real checkpoint)."""
    from dspv2.models import fast_linear
    from dspv2.training.trainer import DistInfo, evaluate_loss

    monkeypatch.setattr(fast_linear, "MIN_PACKED_MACS", 0)  # the toy's layers take the packed path
    tmp_path, _, _ = cache
    cfg = _train_cfg(tmp_path, 6, "val")
    run_dir = train(cfg)
    rows = [json.loads(line) for line in (run_dir / "train_history.jsonl").read_text().splitlines()]
    logged = {r["step"]: r["val_loss"] for r in rows if "val_loss" in r}
    assert set(logged) == {3, 6}
    _, val_ds, _ = build_datasets(cfg.dataset, cfg.policy, seed=cfg.seed)
    fresh = Policy.from_pretrained(run_dir / "checkpoints" / "000006" / "pretrained")
    assert any(type(m) is fast_linear.PackedLinear for m in fresh.modules())
    cpu = torch.device("cpu")
    again = evaluate_loss(fresh, val_ds, cfg, cpu, DistInfo.from_env(), contextlib.nullcontext)
    assert logged[6] == pytest.approx(again, rel=1e-5)
    assert logged[6] != pytest.approx(logged[3], rel=1e-3)  # the weights did move between the two


def _losses(run_dir: Path) -> list[float]:
    rows = [json.loads(line) for line in (run_dir / "train_history.jsonl").read_text().splitlines()]
    return [r["loss"] for r in rows if "loss" in r]


def test_train_checkpoint_and_exact_resume(cache):
    tmp_path, _, _ = cache
    full = train(_train_cfg(tmp_path, 6, "full"))
    ckpt = last_checkpoint(full)
    assert ckpt is not None and ckpt.name == "000006"
    for name in ("config.json", "model.safetensors", "normalization.json"):
        assert (ckpt / "pretrained" / name).is_file()
    assert (full / "checkpoints" / "last").resolve() == ckpt
    policy = Policy.from_pretrained(ckpt / "pretrained")
    assert isinstance(policy, ToyPolicy) and not policy.training

    interrupted = _train_cfg(tmp_path, 6, "part")
    interrupted.stop_at_step = 4  # as if the job's time slot ended after step 4
    part = train(interrupted)
    assert last_checkpoint(part).name == "000004"
    from dspv2.training.trainer import load_resume_config

    resumed = train(load_resume_config(part, ["stop_at_step=null"]), resume=True)
    assert resumed == part
    assert _losses(full) == pytest.approx(_losses(part), rel=0, abs=0), (
        "resume must reproduce the loss trajectory"
    )
    with pytest.raises(FileExistsError, match="--resume"):
        train(_train_cfg(tmp_path, 6, "full"))
    with pytest.raises(ConfigError, match="started with other"):
        train(_train_cfg(tmp_path, 7, "full"), resume=True)  # other steps: another LR schedule
    # the cache gains an episode: resuming would silently train on other data and statistics
    write_episode(tmp_path / "episodes" / "episode_000009.hdf5", make_synthetic_episode(10, IMG, seed=9))
    preprocess(
        PreprocessConfig(
            episodes=str(tmp_path / "episodes"),
            out=str(tmp_path / "cache"),
            image_size=IMG,
            pointcloud=PC,
            workers=1,
            progress=False,
        )
    )
    with pytest.raises(RuntimeError, match="episodes changed"):
        train(load_resume_config(full, []), resume=True)
    with pytest.raises(ConfigError, match=r"started with other \[.batch_size.\]"):
        load_resume_config(part, ["batch_size=2"])


def test_train_rejects_nan_state(cache):
    tmp_path, _, _ = cache
    policy = ToyPolicy(ToyConfig())
    batch = collate_samples(
        [build_datasets(DatasetConfig(cache_dir=str(tmp_path / "cache")), ToyConfig(), 0)[0][0]]
    )
    batch[OBS_STATE][0, 5] = float("nan")
    with pytest.raises(ValueError, match=r"NaN/inf at samples \[0\], components \['torso'\]"):
        policy(batch)
    del batch[OBS_IMAGES]
    with pytest.raises(KeyError, match="missing \\['images'\\]"):
        policy(batch)


def _ddp_worker(rank, world, tmp, port, out):
    os.environ.update(
        RANK=str(rank),
        WORLD_SIZE=str(world),
        LOCAL_RANK=str(rank),
        MASTER_ADDR="127.0.0.1",
        MASTER_PORT=str(port),
    )
    torch.set_num_threads(1)
    cfg = _train_cfg(Path(tmp), 1, f"ddp{world}")
    cfg = type(cfg)(**{**cfg.__dict__, "batch_size": 4 // world, "save_freq": 1})
    cfg.policy.dropout = 0.0  # randomness on the model/augmentation side differs per rank by design
    cfg.dataset.image_augmentation.enabled = False
    run = train(cfg)
    if rank == 0:
        shutil.copy(run / "train_history.jsonl", out)


def test_ddp_two_processes_match_one(cache):
    """Two gloo processes with half the batch each: same first-step loss and same updated weights."""
    import socket

    import torch.multiprocessing as mp

    tmp_path, _, _ = cache

    def free_port():
        with socket.socket() as s:
            s.bind(("127.0.0.1", 0))
            return s.getsockname()[1]

    results = {}
    for world in (1, 2):
        out = tmp_path / f"hist{world}.jsonl"
        mp.spawn(_ddp_worker, args=(world, str(tmp_path), free_port(), str(out)), nprocs=world, join=True)
        results[world] = json.loads(out.read_text().splitlines()[0])["loss"]
    assert results[2] == pytest.approx(results[1], rel=1e-5)
    from safetensors.torch import load_file

    w1 = load_file(tmp_path / "runs/ddp1/checkpoints/000001/pretrained/model.safetensors")
    w2 = load_file(tmp_path / "runs/ddp2/checkpoints/000001/pretrained/model.safetensors")
    for k in w1:
        torch.testing.assert_close(w1[k], w2[k], rtol=1e-4, atol=1e-6)


def test_preprocess_leaves_the_callers_thread_count_alone(tmp_path):
    threads = torch.get_num_threads()
    _write_episodes(tmp_path / "episodes", 1)
    preprocess(
        PreprocessConfig(
            episodes=str(tmp_path / "episodes"),
            out=str(tmp_path / "c"),
            image_size=IMG,
            pointcloud=PC,
            workers=1,
            progress=False,
        )
    )
    assert torch.get_num_threads() == threads


def test_simulated_episodes_and_caches_from_the_old_cameras_are_refused(tmp_path):
    """Episodes the simulator recorded with its old square cameras (no camera_model), and caches built
    before caches recorded the camera model, are refused with the reason; current ones are kept."""
    from dataclasses import replace

    from dspv2.constants import SIM_CAMERA_MODEL
    from dspv2.data.dataset import CacheIndex

    eps = tmp_path / "episodes"
    eps.mkdir()
    old = replace(
        make_synthetic_episode(num_frames=6, seed=0, image_size=IMG), source="sim", task="PickAndPlace"
    )
    new = replace(old, seed=1, metadata={"camera_model": SIM_CAMERA_MODEL})
    write_episode(eps / "episode_000000.hdf5", old)
    write_episode(eps / "episode_000001.hdf5", new)
    cfg = PreprocessConfig(
        episodes=str(eps),
        out=str(tmp_path / "cache"),
        image_size=IMG,
        pointcloud=PC,
        workers=1,
        progress=False,
    )
    meta = preprocess(cfg)
    assert list(meta["episodes"]) == ["episode_000001"]
    why = meta["errors"]["episode_000000"]
    assert "old square cameras" in why and "16:9" in why and "dspv2 collect" in why
    assert meta["episodes"]["episode_000001"]["camera_model"] == SIM_CAMERA_MODEL
    CacheIndex(tmp_path / "cache")  # today's cache opens
    # a cache written before caches recorded camera models
    legacy = json.loads((tmp_path / "cache" / "meta.json").read_text())
    legacy["version"] = 1
    for entry in legacy["episodes"].values():
        entry.pop("camera_model"), entry.pop("recorded_by")
    (tmp_path / "cache" / "meta.json").write_text(json.dumps(legacy))
    with pytest.raises(ConfigError, match="did not record camera models.*16:9"):
        CacheIndex(tmp_path / "cache")


def test_image_augmentation_zooms_without_stretching_a_wide_frame():
    """Crops keep the frame's aspect ratio: resized back, a 16:9 crop is a zoom, not a squash.

    A square crop of a 84x150 frame, resized to 84x150, stretches it 1.8x horizontally, while
    inference sees unstretched frames (what the default did before)."""
    from dspv2.data.dataset import ImageAugmentation, ImageAugmentationConfig

    torch.manual_seed(0)
    h, w = 84, 150
    frame = torch.zeros(8, 3, h, w)
    frame[:, 0] = torch.arange(w, dtype=torch.float32).view(1, 1, w) / w  # source column / w
    frame[:, 1] = torch.arange(h, dtype=torch.float32).view(1, h, 1) / h  # source row / h
    cfg = ImageAugmentationConfig(perspective_p=0.0, jitter_p=0.0, crop_scale=(0.6, 0.7))
    out = ImageAugmentation(cfg, (h, w))({OBS_IMAGES: frame})[OBS_IMAGES]
    cols_per_pixel = (out[:, 0, :, 1:] - out[:, 0, :, :-1]).mean() * w  # source columns per output column
    rows_per_pixel = (out[:, 1, 1:, :] - out[:, 1, :-1, :]).mean() * h
    assert 0.7 < float(rows_per_pixel) < 0.9  # zoomed in (area 0.6-0.7 -> side ~0.8)
    assert float(cols_per_pixel) == pytest.approx(float(rows_per_pixel), rel=0.05)
    with pytest.raises(ValueError, match="crop_ratio"):
        ImageAugmentationConfig(crop_ratio=(2.0, 1.0))


def test_illuminant_jitter_changes_the_lamp_colour_not_the_geometry():
    """Planckian jitter recolours whole images like another lamp's colour temperature: per image one
    channel gain everywhere (the blue/red ratio moves, the pixels stay where they were)."""
    from dspv2.data.dataset import ImageAugmentation, ImageAugmentationConfig

    torch.manual_seed(0)
    h, w = 24, 40
    frame = torch.full((16, 3, h, w), 0.5)
    frame[:, :, :, w // 2 :] = 0.25  # a left/right edge that a geometric op would move
    cfg = ImageAugmentationConfig(perspective_p=0.0, crop_scale=(1.0, 1.0), jitter_p=0.0, illuminant_p=1.0)
    out = ImageAugmentation(cfg, (h, w))({OBS_IMAGES: frame})[OBS_IMAGES]
    ratio = out / frame  # per image and channel, one gain at every pixel
    assert torch.allclose(ratio, ratio[..., :1, :1].expand_as(ratio), atol=0.02)
    blue_over_red = ratio[:, 2, 0, 0] / ratio[:, 0, 0, 0]
    assert float(blue_over_red.max() - blue_over_red.min()) > 0.3  # warm and cold lamps drawn
    plain = ImageAugmentationConfig(perspective_p=0.0, crop_scale=(1.0, 1.0), jitter_p=0.0)
    off = ImageAugmentation(plain, (h, w))
    assert torch.allclose(off({OBS_IMAGES: frame})[OBS_IMAGES], frame, atol=1e-5)  # default: off
    with pytest.raises(ValueError, match="illuminant_mode"):
        ImageAugmentationConfig(illuminant_mode="tungsten")
    with pytest.raises(ValueError, match="illuminant_p"):
        ImageAugmentationConfig(illuminant_p=1.5)
