"""Training samples from a preprocessing cache: action windows, padding masks, sparse batches.

A sample is anchored at a frame t of an episode (every frame can be the current one):

- observations at frames t - To + 1 .. t (To = ``policy.n_obs_steps``; earlier than 0 repeats frame 0);
- actions at frames t + a0 .. t + a0 + T - 1 with a0 = ``policy.action_start`` (0 for DSPv2: the
  chunk starts at the current frame; -(To - 1) for Diffusion Policy's convention). Steps past the
  episode end repeat the last action (chassis delta zero) and are flagged in ``action_is_pad`` so
  that the loss ignores them.

Every sample's own randomness (point sampling, point-cloud augmentation) is drawn from a generator
seeded by (seed, epoch, index): the data a step sees does not depend on worker count or timing,
which is what makes ``--resume`` exact. Image augmentation runs on whole batches on the training
device (kornia, :class:`ImageAugmentation`).
"""

from __future__ import annotations

import json
import math
import os
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import h5py
import numpy as np
import torch
from torch import nn

from dspv2 import geometry
from dspv2.configs import ConfigError, to_dict
from dspv2.constants import (
    ACTION,
    ACTION_IS_PAD,
    OBS_IMAGES,
    OBS_OBJECT_POSES,
    OBS_ODOMETRY,
    OBS_POINTS,
    OBS_STATE,
    OBS_VOXEL_COORDS,
    OBS_VOXEL_FEATS,
    SIM_CAMERA_MODEL,
)
from dspv2.embodiment import Embodiment
from dspv2.normalization import NormalizationStats, compute_stats, feature_stats
from dspv2.observation import ObservationSpec, resize_images, sample_points
from dspv2.pointcloud import collate_voxels, crop_mask


@dataclass
class ImageAugmentationConfig:
    """Per-image augmentation (each view of each sample independently), the authors' recipe.

    ``crop_ratio`` is the crop's width/height range; None (the default) keeps the image's own aspect
    ratio, which is the authors' fixed 16/9 on their 16:9 frames. A ratio other than the image's
    stretches every training crop when it is resized back, while inference sees unstretched frames.

    ``illuminant_p`` (not in the authors' recipe, off by default) recolours an image with the
    probability given as if lit by another black body (kornia's Planckian jitter, Zini et al. 2022;
    ``illuminant_mode`` ``blackbody`` or ``CIED`` daylight): a change of colour temperature, which
    a hue rotation does not model (it turns every hue, where a warmer lamp scales blue down).
    """

    enabled: bool = True
    perspective: float = 0.2
    perspective_p: float = 0.5
    crop_scale: tuple[float, float] = (0.6, 1.0)
    crop_ratio: tuple[float, float] | None = None
    jitter_p: float = 0.3
    brightness: float = 0.4
    contrast: float = 0.4
    saturation: float = 0.2
    hue: float = 0.1
    illuminant_p: float = 0.0
    illuminant_mode: str = "blackbody"

    def __post_init__(self) -> None:
        if self.illuminant_mode not in ("blackbody", "CIED"):
            raise ValueError(f"illuminant_mode must be 'blackbody' or 'CIED', got {self.illuminant_mode!r}")
        if not 0 < self.crop_scale[0] <= self.crop_scale[1] <= 1:
            raise ValueError(f"crop_scale must satisfy 0 < lo <= hi <= 1, got {self.crop_scale}")
        if self.crop_ratio is not None and not 0 < self.crop_ratio[0] <= self.crop_ratio[1]:
            raise ValueError(f"crop_ratio must satisfy 0 < lo <= hi (width/height), got {self.crop_ratio}")
        for name in ("perspective_p", "jitter_p", "illuminant_p"):
            if not 0 <= getattr(self, name) <= 1:
                raise ValueError(f"{name} must be in [0, 1], got {getattr(self, name)}")


@dataclass
class PointCloudAugmentationConfig:
    """Random planar rigid motion of the scene relative to the base (DSP v1 used SE(3) jitter).

    The same transform moves the cloud (then cropped to the box again) and the ``pose`` components
    named in ``poses`` (default: every one) in state and action, so the labels stay consistent.
    Chassis deltas describe the base's own motion and the RGB images cannot be moved, so keep the
    ranges small. On a whole-body robot move only the hands (``poses=[left_arm, right_arm]``): the
    torso and head are carried by the base, and their base-frame poses barely vary in the data, so
    a few cm of motion would be many normalized units of label. Off by default (the DSPv2 authors
    use none).
    """

    enabled: bool = False
    translation: float = 0.05
    yaw_degrees: float = 10.0
    poses: tuple[str, ...] | None = None

    def __post_init__(self) -> None:
        if self.translation < 0 or self.yaw_degrees < 0:
            raise ValueError("point cloud augmentation ranges must be >= 0")
        if self.poses is not None:
            self.poses = tuple(self.poses)


@dataclass
class DatasetConfig:
    """Where the training cache is and how samples are drawn from it.

    Args:
        cache_dir: a folder written by ``dspv2 preprocess``.
        val_fraction: share of episodes held out for the validation loss (at least one when > 0
            and there are >= 2 episodes); ``val_episodes`` names them explicitly instead.
        max_episodes: use only the first N episodes (sorted by name), as the authors' NUM_DEMO.
        stats_range_floor: minimum normalization range per dimension (robot units); the quantiles
            themselves are the policy's ``normalization_quantiles``.
        label_only_tail: the last N frames of every episode anchor no sample; their actions are
            still the later rows of earlier frames' chunks (instead of masked padding). For episodes
            recorded past their success (``dspv2 collect --after-success-steps N``): the chunks
            before the release learn the opening without adding frames of open hands around a
            resting object, which look like the moment before a grasp.
        drop_tail: the last N frames of every episode are left out entirely, neither anchors nor
            labels, as if they had not been recorded (applied before ``label_only_tail``). The first
            stage of the two-stage recipe trains on episodes recorded past their success as on the
            default ones; its fine-tune then uses the same frames as a label-only tail.
        odometry_noise: (metres, radians) standard deviations of a Gaussian error added to each
            training sample's ``odometry`` (policies with ``observation.odometry``), drawn anew per
            sample: an exact pose since the start identifies its demonstration, and a network can
            look actions up by it instead of reading the scene; the noise keeps it a coarse cue.
    """

    cache_dir: str = "data/cache"
    val_fraction: float = 0.1
    val_episodes: list[str] | None = None
    max_episodes: int | None = None
    image_augmentation: ImageAugmentationConfig = field(default_factory=ImageAugmentationConfig)
    pointcloud_augmentation: PointCloudAugmentationConfig = field(
        default_factory=PointCloudAugmentationConfig
    )
    stats_range_floor: float = 1e-3
    label_only_tail: int = 0
    drop_tail: int = 0
    odometry_noise: tuple[float, float] = (0.0, 0.0)

    def __post_init__(self) -> None:
        if not 0 <= self.val_fraction < 1:
            raise ValueError(f"val_fraction must be in [0, 1), got {self.val_fraction}")
        if self.max_episodes is not None and self.max_episodes < 1:
            raise ValueError(f"max_episodes must be >= 1, got {self.max_episodes}")
        if self.stats_range_floor <= 0:
            raise ValueError(f"stats_range_floor must be > 0, got {self.stats_range_floor}")
        if self.label_only_tail < 0:
            raise ValueError(f"label_only_tail must be >= 0, got {self.label_only_tail}")
        if self.drop_tail < 0:
            raise ValueError(f"drop_tail must be >= 0, got {self.drop_tail}")
        self.odometry_noise = tuple(float(v) for v in self.odometry_noise)
        if len(self.odometry_noise) != 2 or min(self.odometry_noise) < 0:
            raise ValueError(
                f"odometry_noise must be (metres, radians) >= 0, got {list(self.odometry_noise)}"
            )


class CacheIndex:
    """The cache's ``meta.json`` plus lazily opened per-episode HDF5 handles (one set per process)."""

    def __init__(self, cache_dir: str | Path) -> None:
        self.root = Path(cache_dir)
        meta_path = self.root / "meta.json"
        if not meta_path.is_file():
            raise FileNotFoundError(
                f"{self.root}: no meta.json (run `dspv2 preprocess --out {self.root}` first)"
            )
        self.meta = json.loads(meta_path.read_text())
        if self.meta.get("format") != "dspv2-cache":
            raise ConfigError(f"{meta_path}: not a dspv2 training cache")
        self.names: list[str] = sorted(self.meta["episodes"])
        if not self.names:
            raise ValueError(f"{self.root}: the cache holds no episodes")
        self._check_camera_model()
        self.config: dict[str, Any] = self.meta["config"]
        self._files: dict[str, h5py.File] = {}
        self._pid = os.getpid()

    def _check_camera_model(self) -> None:
        """Refuse caches of simulated episodes recorded with other simulated cameras (or built before
        caches recorded the camera model): their images would silently mix with today's."""
        why = (
            "the simulated cameras changed (the real sensors' 16:9 aspect ratio and fields of view, another "
            "torso-camera mount), so frames from different camera models must not be mixed; record the "
            "episodes again with `dspv2 collect` and run `dspv2 preprocess` again"
        )
        if int(self.meta.get("version", 1)) < 2:
            raise ConfigError(
                f"{self.root}: cache built by an older dspv2 that did not record camera models; {why}"
            )
        stale = [
            n
            for n, e in self.meta["episodes"].items()
            if e.get("recorded_by") == "sim" and e.get("camera_model") != SIM_CAMERA_MODEL
        ]
        if stale:
            got = self.meta["episodes"][stale[0]].get("camera_model") or "v1 (square)"
            raise ConfigError(
                f"{self.root}: {len(stale)} cached episode(s) (e.g. {stale[0]}) come from simulated "
                f"cameras {got}, not {SIM_CAMERA_MODEL}; {why}"
            )

    def frames(self, name: str) -> int:
        return int(self.meta["episodes"][name]["frames"])

    def file(self, name: str) -> h5py.File:
        if os.getpid() != self._pid:  # forked into a DataLoader worker: never share HDF5 handles
            self._files, self._pid = {}, os.getpid()
        if name not in self._files:
            self._files[name] = h5py.File(self.root / "episodes" / f"{name}.h5", "r")
        return self._files[name]

    def __getstate__(self) -> dict[str, Any]:
        return {**self.__dict__, "_files": {}}

    def arrays(self, name: str, key: str) -> np.ndarray:
        return self.file(name)[key][:]


def _pad_action(action: np.ndarray, embodiment: Embodiment) -> np.ndarray:
    """The filler action past an episode's end: the last action, with the chassis standing still."""
    filler = action.copy()
    if embodiment.chassis is not None:
        filler[embodiment.slice(embodiment.chassis)] = 0.0
    return filler


class ChunkDataset(torch.utils.data.Dataset):
    """Samples of one policy's inputs and action windows from a set of cached episodes."""

    def __init__(
        self,
        cache: CacheIndex,
        episodes: Sequence[str],
        policy_config: Any,
        cfg: DatasetConfig,
        seed: int,
        train: bool,
    ) -> None:
        self.cache, self.episodes, self.cfg, self.seed, self.train = cache, list(episodes), cfg, seed, train
        self.policy_config = policy_config
        self.spec: ObservationSpec = policy_config.observation
        self.embodiment: Embodiment = policy_config.embodiment
        self.n_obs = int(policy_config.n_obs_steps)
        self.action_start, self.horizon = (int(v) for v in policy_config.action_window)
        self.keys = set(policy_config.input_keys)
        targets = set(getattr(policy_config, "training_targets", ()))
        self.object_names: tuple[str, ...] = (
            tuple(policy_config.object_aux.names) if OBS_OBJECT_POSES in targets else ()
        )
        self._check_compatible()
        kept = {n: cache.frames(n) - cfg.drop_tail for n in self.episodes}  # frames left after the drop
        lengths = [kept[n] - cfg.label_only_tail for n in self.episodes]  # anchor frames
        short = [n for n, k in zip(self.episodes, lengths) if k < 1]
        if short:
            raise ConfigError(
                f"{cache.root}: dataset.drop_tail={cfg.drop_tail} and dataset.label_only_tail="
                f"{cfg.label_only_tail} leave no frame to anchor a sample in episode(s) {short[:5]} "
                f"(they have <= {cfg.drop_tail + cfg.label_only_tail} frames)"
            )
        self._ep_of = np.repeat(np.arange(len(self.episodes)), lengths)
        self._t_of = np.concatenate([np.arange(n) for n in lengths]) if lengths else np.zeros(0, np.int64)
        self._low = {
            n: {k: cache.arrays(n, k)[: kept[n]].astype(np.float32) for k in ("state", "action")}
            for n in self.episodes
        }
        for n in self.episodes if OBS_ODOMETRY in self.keys else ():  # (N, 3) in the start frame
            world = cache.arrays(n, "chassis_world")[: kept[n]].astype(np.float64)
            self._low[n]["odometry"] = geometry.se2_delta(world[:1], world).astype(np.float32)
        for n in self.episodes:  # (N, K, 7) base-frame poses of the tracked objects
            if self.object_names:
                objects = [cache.arrays(n, f"objects/{o}")[: kept[n]] for o in self.object_names]
                self._low[n]["objects"] = np.stack(objects, 1).astype(np.float64)

    def _check_compatible(self) -> None:
        cfg = self.cache.config
        for name in self.episodes:  # every episode: a cache may hold episodes cached differently
            views = self.cache.meta["episodes"][name]["views"]
            missing = [v for v in self.spec.views if v not in views]
            if missing:
                where = self.cache.root / "episodes" / f"{name}.h5"
                raise ConfigError(
                    f"{where}: cache lacks views {missing} that the policy uses (this episode has "
                    f"{views}); preprocess again (with views= naming cameras every episode has) or "
                    f"set policy.observation.views"
                )
        if self.spec.use_voxels or self.spec.num_points:
            if cfg.get("pointcloud") is None:
                raise ConfigError(f"{self.cache.root}: cache has no point cloud, the policy needs one")
            if to_dict(self.spec.pointcloud) != cfg["pointcloud"]:
                raise ConfigError(
                    f"{self.cache.root}: cache point cloud settings {cfg['pointcloud']} differ from "
                    f"policy.observation.pointcloud {to_dict(self.spec.pointcloud)}; preprocess again "
                    "with the policy's settings"
                )
            if cfg.get("depth_camera", "head") != self.spec.depth_camera:
                raise ConfigError(
                    f"{self.cache.root}: cache clouds come from camera {cfg.get('depth_camera')!r}, "
                    f"the policy uses {self.spec.depth_camera!r}"
                )
            if self.spec.voxel_colors and not cfg.get("voxel_colors"):
                raise ConfigError(
                    f"{self.cache.root}: policy needs coloured voxels; preprocess with voxel_colors=true"
                )
        if self.spec.use_voxels and self.n_obs != 1:
            raise ConfigError("voxel inputs support n_obs_steps = 1 only")
        moved = self.cfg.pointcloud_augmentation.poses
        pose_names = [c.name for c in self.embodiment.components if c.kind == "pose"]
        if moved is not None and not set(moved) <= set(pose_names):
            raise ConfigError(
                f"dataset.pointcloud_augmentation.poses: {sorted(set(moved) - set(pose_names))} are not "
                f"pose components of embodiment {self.embodiment.name!r} (poses: {pose_names})"
            )
        for name in self.episodes if self.object_names else ():
            have = self.cache.file(name).get("objects")
            missing = [o for o in self.object_names if have is None or o not in have]
            if missing:
                where = self.cache.root / "episodes" / f"{name}.h5"
                raise ConfigError(
                    f"{where}: policy.object_aux needs the poses of {missing}, which this cache entry lacks "
                    f"(has {sorted(have) if have is not None else []}); record episodes with the simulator's "
                    "tracked objects (extras/object_pose_<name>) and preprocess with overwrite=true, or "
                    "set policy.object_aux.weight=0"
                )
        dim = self.embodiment.dim
        first = self.episodes[0] if self.episodes else None
        if first is not None:
            got = self.cache.file(first)["state"].shape[1]
            if got != dim:
                raise ConfigError(
                    f"{self.cache.root}: cached vectors have {got} dims, "
                    f"embodiment {self.embodiment.name!r} has {dim}"
                )

    def __len__(self) -> int:
        return len(self._ep_of)

    @property
    def source_size(self) -> tuple[int, int] | None:
        """(H, W) of the raw frames the cache was built from (None for caches that did not record it)."""
        sizes = {tuple(self.cache.meta["episodes"][n].get("source_size") or ()) for n in self.episodes}
        sizes.discard(())
        return next(iter(sizes)) if len(sizes) == 1 else None

    def batch_augmentation(self) -> nn.Module | None:
        enabled = self.cfg.image_augmentation.enabled and self.policy_config.image_augmentation
        if not (self.train and enabled and OBS_IMAGES in self.keys):
            return None
        return ImageAugmentation(self.cfg.image_augmentation, tuple(self.spec.image_size))

    def episode_of(self, index: int) -> tuple[str, int]:
        return self.episodes[int(self._ep_of[index])], int(self._t_of[index])

    def __getitem__(self, key: int | tuple[int, int]) -> dict[str, Any]:
        index, epoch = key if isinstance(key, tuple) else (key, 0)
        name, t = self.episode_of(index)
        rng = np.random.default_rng([self.seed, epoch, index])
        low = self._low[name]
        n = len(low["state"])
        obs_t = np.clip(np.arange(t - self.n_obs + 1, t + 1), 0, n - 1)
        act_t = np.arange(t + self.action_start, t + self.action_start + self.horizon)
        is_pad = act_t >= n
        action = low["action"][np.clip(act_t, 0, n - 1)].copy()
        if is_pad.any():
            action[is_pad] = _pad_action(low["action"][n - 1], self.embodiment)
        state = low["state"][obs_t].copy()
        sample: dict[str, Any] = {ACTION: action, ACTION_IS_PAD: is_pad}
        f = self.cache.file(name)
        if OBS_IMAGES in self.keys:
            imgs = np.stack([np.stack([f[f"images/{v}"][i] for v in self.spec.views]) for i in obs_t])
            imgs_t = torch.from_numpy(imgs)
            if tuple(imgs_t.shape[-2:]) != tuple(self.spec.image_size):
                imgs_t = resize_images(imgs_t.permute(0, 1, 3, 4, 2), tuple(self.spec.image_size))
            sample[OBS_IMAGES] = imgs_t
        feats_per_frame = []
        if OBS_VOXEL_COORDS in self.keys or OBS_POINTS in self.keys:
            offsets = f["voxels/offsets"]
            for i in obs_t:
                a, b = int(offsets[i]), int(offsets[i + 1])
                coords = f["voxels/coords"][a:b]
                feats = f["voxels/feats"][a:b]
                feats_per_frame.append((coords, feats))
        aug = self.cfg.pointcloud_augmentation
        T = self._random_planar_motion(rng) if (self.train and aug.enabled) else None
        if T is not None:
            state = self._move_poses(state, T)
            sample[ACTION] = action = self._move_poses(action, T)
            vs = self.spec.pointcloud.voxel_size
            moved = []
            box = self.spec.pointcloud
            for _, feats in feats_per_frame:
                xyz = geometry.transform_points(T, feats[:, :3].astype(np.float64))
                keep = crop_mask(xyz, box.crop_low, box.crop_high)  # the crop box stays where it was
                feats = np.concatenate([xyz.astype(np.float32), feats[:, 3:]], 1)[keep]
                moved.append((np.floor(xyz[keep] / vs).astype(np.int32), feats))
            feats_per_frame = moved
        if OBS_VOXEL_COORDS in self.keys:
            coords, feats = feats_per_frame[-1]
            sample[OBS_VOXEL_COORDS], sample[OBS_VOXEL_FEATS] = (
                coords,
                feats[:, :3] if not self.spec.voxel_colors else feats,
            )
        if OBS_POINTS in self.keys:
            pts = []
            cached = "points" in f and f["points"].shape[1] == self.spec.num_points and T is None
            for k, (_, feats) in enumerate(feats_per_frame):
                if cached and self.spec.point_sampling == "fps":
                    p = f["points"][int(obs_t[k])]
                else:
                    p = sample_points(feats, self.spec, rng)
                pts.append(p[:, : self.spec.point_channels])
            sample[OBS_POINTS] = np.stack(pts) if self.n_obs > 1 else pts[0]
        sample[OBS_STATE] = state if self.n_obs > 1 else state[0]
        if OBS_ODOMETRY in self.keys:  # the base's own motion: a scene moved by T leaves it as it is
            odometry = low["odometry"][obs_t]
            sigma_m, sigma_rad = self.cfg.odometry_noise
            if self.train and (sigma_m or sigma_rad):  # one error per sample, as a drifting sensor's
                scale = np.array([sigma_m, sigma_m, sigma_rad])
                odometry = (odometry + rng.normal(size=3) * scale).astype(np.float32)
            sample[OBS_ODOMETRY] = odometry if self.n_obs > 1 else odometry[0]
        if self.object_names:
            poses = low["objects"][int(obs_t[-1])]
            if T is not None:  # the scene moved relative to the base: so did its objects
                poses = geometry.matrix_to_pose(T @ geometry.pose_to_matrix(poses))
            sample[OBS_OBJECT_POSES] = poses.astype(np.float32)
        if OBS_IMAGES in sample and self.n_obs == 1:
            sample[OBS_IMAGES] = sample[OBS_IMAGES][0]
        return sample

    def _random_planar_motion(self, rng: np.random.Generator) -> np.ndarray:
        aug = self.cfg.pointcloud_augmentation
        yaw = math.radians(rng.uniform(-aug.yaw_degrees, aug.yaw_degrees))
        dx, dy = rng.uniform(-aug.translation, aug.translation, size=2)
        return geometry.se2_to_matrix(np.array([dx, dy, yaw]))

    def _move_poses(self, vec: np.ndarray, T: np.ndarray) -> np.ndarray:
        out = vec.astype(np.float64).copy()
        names = self.cfg.pointcloud_augmentation.poses
        for comp in self.embodiment.components:
            if comp.kind == "pose" and (names is None or comp.name in names):
                s = self.embodiment.slice(comp.name)
                out[..., s] = geometry.matrix_to_pose(T @ geometry.pose_to_matrix(out[..., s]))
        return out.astype(np.float32)


def collate_samples(samples: Sequence[dict[str, Any]]) -> dict[str, Any]:
    """Stack dense keys; voxels become one sparse batch whose batch column is the sample's position."""
    if not samples:
        raise ValueError("collate_samples needs at least one sample")
    out: dict[str, Any] = {}
    for key in samples[0]:
        if key in (OBS_VOXEL_COORDS, OBS_VOXEL_FEATS):
            continue
        values = [s[key] for s in samples]
        out[key] = torch.stack([v if isinstance(v, torch.Tensor) else torch.as_tensor(v) for v in values])
    if OBS_VOXEL_COORDS in samples[0]:
        vb = collate_voxels([(s[OBS_VOXEL_COORDS], s[OBS_VOXEL_FEATS]) for s in samples])
        out[OBS_VOXEL_COORDS], out[OBS_VOXEL_FEATS] = vb.coords, vb.feats
    return out


class ImageAugmentation(nn.Module):
    """Batch-level image augmentation on the training device: uint8 (B, [To,] V, 3, H, W) -> float [0, 1]."""

    def __init__(self, cfg: ImageAugmentationConfig, size: tuple[int, int]) -> None:
        super().__init__()
        import kornia.augmentation as K

        aspect = size[1] / size[0]
        ratio = (aspect, aspect) if cfg.crop_ratio is None else tuple(cfg.crop_ratio)
        ops = [
            K.RandomPerspective(distortion_scale=cfg.perspective, p=cfg.perspective_p),
            K.RandomResizedCrop(size, scale=cfg.crop_scale, ratio=ratio),
        ]
        if cfg.illuminant_p > 0:  # the lamp's colour first, then the camera's exposure and contrast
            ops.append(K.RandomPlanckianJitter(mode=cfg.illuminant_mode, p=cfg.illuminant_p))
        ops.append(K.ColorJitter(cfg.brightness, cfg.contrast, cfg.saturation, cfg.hue, p=cfg.jitter_p))
        self.ops = nn.Sequential(*ops)

    def forward(self, batch: dict[str, Any]) -> dict[str, Any]:
        if OBS_IMAGES not in batch:
            return batch
        imgs = batch[OBS_IMAGES]
        shape = imgs.shape
        x = imgs.reshape(-1, *shape[-3:])
        x = x.float() / 255.0 if x.dtype == torch.uint8 else x.float()
        x = self.ops(x).clamp_(0.0, 1.0)
        return {**batch, OBS_IMAGES: x.reshape(shape)}


def split_episodes(names: Sequence[str], cfg: DatasetConfig, seed: int) -> tuple[list[str], list[str]]:
    """Deterministic train/validation split of episode names."""
    names = list(names)
    if cfg.val_episodes is not None:
        unknown = [n for n in cfg.val_episodes if n not in names]
        if unknown:
            raise ConfigError(f"dataset.val_episodes {unknown} are not in the cache")
        val = [n for n in names if n in set(cfg.val_episodes)]
    elif cfg.val_fraction > 0 and len(names) >= 2:
        k = max(1, round(cfg.val_fraction * len(names)))
        order = np.random.default_rng(seed).permutation(len(names))
        val = sorted(names[i] for i in order[:k])
    else:
        val = []
    train = [n for n in names if n not in set(val)]
    if not train:
        raise ConfigError("no training episodes left after the validation split")
    return train, val


def relative_chunk_features(policy_config: Any, state: np.ndarray, action: np.ndarray) -> np.ndarray:
    """Every training target of one episode for ``action_positions='relative'``, flattened (N * T, F):
    the chunk of each frame (clipped at the episode's end) relative to that frame's state."""
    features = policy_config.features
    start, horizon = policy_config.action_window
    n = len(state)
    idx = np.clip(np.arange(n)[:, None] + start + np.arange(horizon)[None], 0, n - 1)
    chunks = features.encode(np.asarray(action, np.float64)[idx])  # (N, T, F)
    rel = features.relative_to(chunks, features.encode(np.asarray(state, np.float64)))
    return rel.reshape(-1, features.dim)


def build_datasets(
    cfg: DatasetConfig, policy_config: Any, seed: int
) -> tuple[ChunkDataset, ChunkDataset | None, NormalizationStats]:
    """Train and validation datasets plus normalization statistics computed on the train split.

    The statistics describe the policy's features (``policy_config.features.encode`` of the state
    and action vectors: rotations in the policy's representation), which is what it normalizes.
    """
    cache = CacheIndex(cfg.cache_dir)
    names = cache.names[: cfg.max_episodes] if cfg.max_episodes else cache.names
    train_names, val_names = split_episodes(names, cfg, seed)
    kept = slice(0, -cfg.drop_tail if cfg.drop_tail else None)  # dropped frames are not described either
    per_episode = [(cache.arrays(n, "state")[kept], cache.arrays(n, "action")[kept]) for n in train_names]
    states = np.concatenate([s for s, _ in per_episode])
    actions = np.concatenate([a for _, a in per_episode])
    lo, hi = policy_config.normalization_quantiles
    stats = feature_stats(policy_config.features, states, actions, lo, hi, cfg.stats_range_floor)
    if getattr(policy_config, "action_positions", "absolute") == "relative":
        # the targets are chunks relative to their frame's state: describe those, not the poses
        rel = [relative_chunk_features(policy_config, s, a) for s, a in per_episode]
        stats.features[ACTION] = compute_stats(
            np.concatenate(rel), low_q=lo, high_q=hi, range_floor=cfg.stats_range_floor
        )
    train = ChunkDataset(cache, train_names, policy_config, cfg, seed, train=True)
    val = ChunkDataset(cache, val_names, policy_config, cfg, seed, train=False) if val_names else None
    return train, val, stats
