"""``dspv2 preprocess``: episodes -> training cache (voxels, resized images, state/action arrays).

The cache is *derived* data: source episodes are only ever read, so running preprocessing again
can never apply a transform twice (the authors' in-place re-delta bug). Each cached episode
records the fingerprint of its source file and the hash of the settings; a re-run skips episodes
that are up to date, redoes those whose source changed, and refuses to mix settings in one cache
folder unless ``--overwrite`` is given. Episodes are processed in parallel and written atomically,
so an interrupted run resumes where it stopped.

Cache layout::

    <out>/meta.json                  settings, embodiment, per-episode index
    <out>/normalization.json         percentile statistics over all cached episodes (for reference;
                                     training recomputes them over its own train split)
    <out>/episodes/<name>.h5         state (N, D), action (N, D), chassis_world (N, 3),
                                     images/<view> (N, 3, h, w) uint8,
                                     voxels/{coords (M, 3) int32, feats (M, C) float32, offsets (N+1,)},
                                     points (N, P, C) float32 (only with fps_points),
                                     objects/<name> (N, 7) base-frame object poses (only where the
                                     episode has extras/object_pose_<name>, e.g. simulated ones)
"""

from __future__ import annotations

import argparse
import dataclasses
import hashlib
import json
import os
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import h5py
import numpy as np
from tqdm.auto import tqdm

from dspv2.configs import ConfigError, load_config, to_dict
from dspv2.constants import SIM_CAMERA_MODEL
from dspv2.data.episode import OBJECT_POSE_PREFIX, EpisodeError, EpisodeReader, list_episodes
from dspv2.normalization import NormalizationStats, compute_stats
from dspv2.observation import ObservationSpec, cloud_voxels, resize_images, sample_points
from dspv2.pointcloud import PointCloudConfig
from dspv2.safe_io import (
    DiskFullError,
    discard,
    ensure_free_space,
    remove_stale_temporaries,
    temp_path,
    writing_h5,
)
from dspv2.workers import parallel_map

CACHE_FORMAT = "dspv2-cache"
CACHE_VERSION = 2  # 2: entries record who recorded the source and its camera model


@dataclass
class PreprocessConfig:
    """Settings of a training cache.

    Args:
        episodes: folder of episode files (``docs/episode_format.md``).
        out: cache folder.
        views: RGB views to keep, in policy order (None = the cameras of the first episode, in the
            embodiment's order). Every episode must have every view: one that lacks a camera is
            reported as failed, never cached without it.
        image_size: (H, W) the images are resized to (the policy's input size).
        pointcloud: depth -> base-frame cloud -> crop -> voxel settings (None = no point cloud).
        depth_camera: which camera's depth becomes the cloud.
        voxel_colors: also store each voxel's mean RGB (for coloured-cloud baselines like WB-VIMA).
        fps_points: also store this many farthest-point-sampled points per frame (DP3, WB-VIMA);
            otherwise point-based policies sample at random from the voxels at load time.
        only_successful: skip episodes whose ``success`` attribute is false.
        workers: parallel processes.
        compression: HDF5 filter for images and voxels (lzf: fast; gzip: portable).
    """

    episodes: str = "data/episodes"
    out: str = "data/cache"
    views: list[str] | None = None
    image_size: tuple[int, int] = (224, 224)
    pointcloud: PointCloudConfig | None = field(default_factory=PointCloudConfig)
    depth_camera: str = "head"
    voxel_colors: bool = False
    fps_points: int | None = None
    only_successful: bool = True
    workers: int = 2
    compression: Literal["lzf", "gzip", "none"] = "lzf"
    overwrite: bool = False
    progress: bool = True

    def __post_init__(self) -> None:
        if self.workers < 1:
            raise ValueError(f"workers must be >= 1, got {self.workers}")
        if len(self.image_size) != 2 or min(self.image_size) < 8:
            raise ValueError(f"image_size must be (H, W) with both >= 8, got {self.image_size}")
        if self.fps_points is not None and (self.fps_points < 1 or self.pointcloud is None):
            raise ValueError("fps_points must be >= 1 and needs a pointcloud config")

    def content_hash(self) -> str:
        """Hash of everything that changes the cached arrays (not paths, workers or progress)."""
        data = to_dict(self)
        for key in ("episodes", "out", "workers", "overwrite", "progress", "only_successful"):
            data.pop(key)
        return hashlib.sha256(json.dumps(data, sort_keys=True).encode()).hexdigest()[:16]


def _fingerprint(path: Path) -> str:
    st = path.stat()
    return f"{st.st_size}:{st.st_mtime_ns}"


def cache_file(out: Path, source: Path) -> Path:
    return out / "episodes" / (source.stem + ".h5")


def _up_to_date(target: Path, source: Path, config_hash: str) -> bool | None:
    """True: cached and current; False: cached from another source version; None: not cached/broken."""
    if not target.is_file():
        return None
    try:
        with h5py.File(target, "r") as f:
            if f.attrs.get("config_hash") != config_hash:
                raise ConfigError(
                    f"{target} was built with other settings (hash {f.attrs.get('config_hash')}, now "
                    f"{config_hash}); use a new --out folder or --overwrite"
                )
            return bool(f.attrs.get("source_fingerprint") == _fingerprint(source))
    except OSError:
        return None


def check_camera_model(ep: EpisodeReader, source: Path) -> None:
    """Refuse a simulated episode recorded with other simulated cameras than today's."""
    if ep.source != "sim":
        return
    got = ep.metadata.get("camera_model")
    if got != SIM_CAMERA_MODEL:
        old = f"camera model {got!r}" if got else "the old square cameras (camera model v1)"
        raise EpisodeError(
            f"was recorded by the simulator with {old}, not {SIM_CAMERA_MODEL!r}: the simulated cameras now "
            "have the real sensors' 16:9 aspect ratio and fields of view and another torso-camera mount, "
            "so its images and intrinsics cannot be mixed with new episodes; record it again with "
            "`dspv2 collect`",
            source,
            "/metadata/camera_model",
        )


def process_episode(source: Path, cfg: PreprocessConfig, config_hash: str) -> dict[str, Any]:
    """Convert one episode into its cache file; returns its index entry (or a skip/error record)."""
    out = Path(cfg.out)
    target = cache_file(out, source)
    with EpisodeReader(source, validate=False) as ep:
        check_camera_model(ep, source)
    status = None if cfg.overwrite else _up_to_date(target, source, config_hash)
    if status is True:
        with h5py.File(target, "r") as f:
            index = json.loads(f.attrs["index"])
        if not cfg.views or index.get("views") == list(cfg.views):
            return {"name": source.stem, "status": "cached", **index}
        # cached with other views (an older dspv2 dropped missing cameras): derived data, rebuild it
    comp = None if cfg.compression == "none" else cfg.compression
    rng = np.random.default_rng(int(hashlib.sha256(source.stem.encode()).hexdigest()[:8], 16))
    with EpisodeReader(source) as ep:
        if cfg.only_successful and not ep.success:
            return {"name": source.stem, "status": "skipped", "reason": "not successful"}
        views = cfg.views or default_views(ep)
        missing = [v for v in views if v not in ep.camera_names]
        if missing:
            raise EpisodeError(
                f"lacks camera(s) {missing} that the cache holds for every episode (views {views}; "
                f"this file has {ep.camera_names}); drop the file or set views= to the cameras all have",
                source,
                f"/cameras/{missing[0]}",
            )
        n = ep.num_frames
        tmp = temp_path(target)
        target.parent.mkdir(parents=True, exist_ok=True)
        try:
            with writing_h5(tmp, target) as f:
                for key in ("state", "action", "chassis_world"):
                    f.create_dataset(key, data=getattr(ep, key))
                objects = [k for k in ep.extra_names if k.startswith(OBJECT_POSE_PREFIX)]
                for key in objects:  # ground-truth object poses for auxiliary losses (simulated data)
                    pose = np.asarray(ep.extra(key), np.float64)
                    if pose.shape != (n, 7) or not np.isfinite(pose).all():
                        raise EpisodeError(
                            f"/extras/{key} must be ({n}, 7) finite base-frame poses (xyz + quaternion "
                            f"xyzw), got shape {pose.shape}",
                            source,
                            f"/extras/{key}",
                        )
                    f.create_dataset(f"objects/{key[len(OBJECT_POSE_PREFIX) :]}", data=pose)
                h, w = cfg.image_size
                ensure_free_space(target, n * len(views) * 3 * h * w)  # HDF5 cannot survive ENOSPC
                for v in views:
                    d = f.create_dataset(
                        f"images/{v}", (n, 3, h, w), np.uint8, chunks=(1, 3, h, w), compression=comp
                    )
                    for t in range(n):
                        d[t] = resize_images(ep.rgb(v, t), cfg.image_size).numpy()
                voxel_counts: list[int] = []
                if cfg.pointcloud is not None:
                    cam = cfg.depth_camera
                    if not ep.has_depth(cam):
                        raise EpisodeError(f"camera {cam!r} has no depth", source, f"/cameras/{cam}/depth")
                    if not ep.extrinsics_known(cam):
                        raise EpisodeError(
                            f"camera {cam!r} has no known T_base_cam: no base-frame cloud",
                            source,
                            f"/cameras/{cam}/T_base_cam",
                        )
                    intr, T = ep.intrinsics(cam), ep.T_base_cam(cam)
                    if not np.any(intr):
                        raise EpisodeError(
                            f"camera {cam!r} has unknown intrinsics", source, f"/cameras/{cam}/intrinsics"
                        )
                    coords_all, feats_all, points = [], [], []
                    for t in range(n):
                        colour = ep.rgb(cam, t) if cfg.voxel_colors else None
                        c, fe = cloud_voxels(ep.depth(cam, t), intr, T[t], cfg.pointcloud, colour)
                        coords_all.append(c)
                        feats_all.append(fe)
                        voxel_counts.append(len(c))
                        if cfg.fps_points:
                            spec = ObservationSpec(
                                views=[], num_points=cfg.fps_points, voxel_colors=cfg.voxel_colors
                            )
                            points.append(sample_points(fe, spec, rng))
                    chans = 6 if cfg.voxel_colors else 3
                    coords = np.concatenate(coords_all) if coords_all else np.zeros((0, 3), np.int32)
                    feats = np.concatenate(feats_all) if feats_all else np.zeros((0, chans), np.float32)
                    ensure_free_space(target, coords.nbytes + feats.nbytes + sum(p.nbytes for p in points))
                    chunk = (max(1, min(len(coords), 65536)), 3)
                    f.create_dataset("voxels/coords", data=coords, chunks=chunk, compression=comp)
                    f.create_dataset(
                        "voxels/feats", data=feats, chunks=(chunk[0], feats.shape[1]), compression=comp
                    )
                    f.create_dataset(
                        "voxels/offsets", data=np.concatenate([[0], np.cumsum(voxel_counts)]).astype(np.int64)
                    )
                    if cfg.fps_points:
                        f.create_dataset("points", data=np.stack(points), compression=comp)
                index = {
                    "source": str(source),
                    "source_size": list(ep.image_size(cfg.depth_camera if cfg.pointcloud else views[0])),
                    "frames": n,
                    "fps": ep.fps,
                    "task": ep.task,
                    "variant": ep.variant,
                    "success": ep.success,
                    "seed": ep.seed,
                    "recorded_by": ep.source,
                    "camera_model": str(ep.metadata.get("camera_model", "")),
                    "views": views,
                    "objects": [k[len(OBJECT_POSE_PREFIX) :] for k in objects],
                    "mean_voxels": float(np.mean(voxel_counts)) if voxel_counts else 0.0,
                    "empty_clouds": int(sum(c == 0 for c in voxel_counts)),
                }
                f.attrs["config_hash"] = config_hash
                f.attrs["source_fingerprint"] = _fingerprint(source)
                f.attrs["index"] = json.dumps(index)
            os.replace(tmp, target)
        except BaseException:
            discard(tmp)
            raise
    return {"name": source.stem, "status": "written", **index}


def default_views(ep: EpisodeReader) -> list[str]:
    """The cameras of an episode in the embodiment's order (what a cache holds when views=None)."""
    order = [c.name for c in ep.embodiment.cameras] if ep.embodiment is not None else []
    return [v for v in order if v in ep.camera_names] + [v for v in ep.camera_names if v not in order]


def _cache_views(cfg: PreprocessConfig, sources: list[Path], meta_path: Path) -> list[str]:
    """The views every episode of the cache must have: configured, kept from the existing cache,
    or those of the first readable episode."""
    if cfg.views:
        return list(cfg.views)
    if meta_path.is_file() and not cfg.overwrite:
        old = json.loads(meta_path.read_text())
        if old.get("views"):
            return list(old["views"])
    for source in sources:
        try:
            with EpisodeReader(source) as ep:
                return default_views(ep)
        except (EpisodeError, OSError):
            continue  # reported when its turn comes
    return []


def _init_pool_worker() -> None:
    import torch

    torch.set_num_threads(1)  # one process per core: no oversubscription


def _worker(args: tuple[Path, PreprocessConfig, str]) -> dict[str, Any]:
    source, cfg, config_hash = args
    try:
        return process_episode(source, cfg, config_hash)
    except DiskFullError:
        raise  # stops the whole run: every further episode would fail the same way
    except (EpisodeError, FileNotFoundError, OSError, ValueError, KeyError) as err:
        return {"name": source.stem, "status": "error", "error": f"{type(err).__name__}: {err}"}


def check_depth_available(source: Path, camera: str) -> None:
    """Fail once, before any work, when the episodes cannot give the point cloud the settings ask
    for (e.g. a LeRobot dataset imported without depth or without camera calibration)."""
    with EpisodeReader(source, validate=False) as ep:
        if camera not in ep.camera_names:
            problem = f"have no camera {camera!r} (cameras: {ep.camera_names})"
        elif not ep.has_depth(camera):
            problem = f"have no depth for camera {camera!r}"
        elif not ep.extrinsics_known(camera) or not np.any(ep.intrinsics(camera)):
            problem = f"have no calibration (intrinsics and T_base_cam) for camera {camera!r}"
        else:
            return
    raise ConfigError(
        f"the episodes ({source.name}, ...) {problem}, but these settings build point clouds from it "
        f"(pointcloud, depth_camera={camera!r}): a policy with 3D input (dspv2, dp3, wbvima) cannot "
        "train on them. Import depth and calibration with the episodes, choose another depth_camera, "
        "or build an image-only cache with pointcloud=null for an image-only policy (dp)."
    )


def preprocess(cfg: PreprocessConfig) -> dict[str, Any]:
    """Build or update the cache; returns the summary written to ``meta.json``."""
    out = Path(cfg.out)
    sources = list_episodes(cfg.episodes)
    if not sources:
        raise FileNotFoundError(f"no episode files in {cfg.episodes}")
    if cfg.pointcloud is not None:
        check_depth_available(sources[0], cfg.depth_camera)
    config_hash = cfg.content_hash()
    meta_path = out / "meta.json"
    if meta_path.is_file() and not cfg.overwrite:
        old = json.loads(meta_path.read_text())
        if old.get("config_hash") != config_hash:
            raise ConfigError(
                f"{out} holds a cache built with other settings (hash {old.get('config_hash')}, now "
                f"{config_hash}); use a new --out folder or --overwrite"
            )
    out.mkdir(parents=True, exist_ok=True)
    remove_stale_temporaries(out / "episodes")  # left by a killed run
    views = _cache_views(cfg, sources, meta_path)
    job_cfg = dataclasses.replace(cfg, views=views or None)  # same hash: views=None resolves to these
    jobs = [(s, job_cfg, config_hash) for s in sources]
    results: list[dict[str, Any]] = []
    with tqdm(total=len(jobs), desc="preprocess", unit="ep", disable=not cfg.progress) as bar:
        if cfg.workers == 1:
            for job in jobs:
                results.append(_worker(job))
                bar.update(1)
        else:
            for _, res in parallel_map(_worker, jobs, cfg.workers, _init_pool_worker, what="episode"):
                results.append(res)
                bar.update(1)
    results.sort(key=lambda r: r["name"])
    episodes = {
        r["name"]: {k: v for k, v in r.items() if k not in ("name", "status")}
        for r in results
        if r["status"] in ("written", "cached")
    }
    errors = {r["name"]: r["error"] for r in results if r["status"] == "error"}
    meta = {
        "format": CACHE_FORMAT,
        "version": CACHE_VERSION,
        "config_hash": config_hash,
        "config": to_dict(cfg),
        "views": views,
        "episodes": episodes,
        "errors": errors,
        "counts": {
            s: sum(r["status"] == s for r in results) for s in ("written", "cached", "skipped", "error")
        },
    }
    if episodes:
        embodiment_name = None
        states, actions = [], []
        for name in episodes:
            with h5py.File(out / "episodes" / f"{name}.h5", "r") as f:
                states.append(f["state"][:])
                actions.append(f["action"][:])
        with EpisodeReader(Path(episodes[next(iter(episodes))]["source"]), validate=False) as ep:
            embodiment_name = ep.embodiment_name
            meta["embodiment"] = to_dict(ep.embodiment) if ep.embodiment is not None else None
        meta["embodiment_name"] = embodiment_name
        NormalizationStats(
            {"state": compute_stats(np.concatenate(states)), "action": compute_stats(np.concatenate(actions))}
        ).save(out / "normalization.json")
    if not episodes and meta_path.is_file():
        return meta  # nothing usable was built: keep the existing index rather than emptying it
    tmp = meta_path.with_suffix(".json.tmp")
    tmp.write_text(json.dumps(meta, indent=1))
    tmp.replace(meta_path)
    return meta


def main(argv: list[str]) -> int:
    p = argparse.ArgumentParser(prog="dspv2 preprocess", description=__doc__.split("\n\n")[0])
    p.add_argument("--episodes", help="episode folder (= episodes=DIR)")
    p.add_argument("--out", help="cache folder (= out=DIR)")
    p.add_argument("--config", help="YAML with PreprocessConfig fields")
    p.add_argument("--workers", type=int)
    p.add_argument("--overwrite", action="store_true", help="rebuild cache files even if up to date")
    p.add_argument(
        "overrides", nargs="*", help="dotted overrides, e.g. image_size=[96,96] pointcloud.voxel_size=0.01"
    )
    args = p.parse_args(argv)
    overrides = list(args.overrides)
    for key in ("episodes", "out", "workers"):
        if getattr(args, key) is not None:
            overrides.append(f"{key}={getattr(args, key)}")
    if args.overwrite:
        overrides.append("overwrite=true")
    try:
        cfg = load_config(PreprocessConfig, args.config, overrides)
        meta = preprocess(cfg)
    except (ConfigError, FileNotFoundError) as err:
        print(f"dspv2 preprocess: {err}", file=sys.stderr)
        return 2
    c = meta["counts"]
    print(
        f"cache {cfg.out}: {c['written']} written, {c['cached']} up to date, "
        f"{c['skipped']} skipped, {c['error']} failed"
    )
    for name, err in meta["errors"].items():
        print(f"  FAILED {name}: {err}", file=sys.stderr)
    return 1 if meta["errors"] else 0
