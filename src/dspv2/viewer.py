"""``dspv2 view``: look at an episode, a cache entry, or what a policy does on an episode, in rerun.

Writes a ``.rrd`` recording (open it with ``rerun FILE.rrd``, or pass ``--spawn`` where a display
exists). On the ``frame`` timeline (and ``time`` in seconds) it logs:

- ``cameras/<cam>``: the colour streams and the head depth; cameras with a known mount also appear
  in 3D as pinhole frustums under ``world/base/cameras/<cam>``;
- ``world/base/cloud``: the base-frame point cloud after the crop, ``world/base/voxels``: the voxel
  centres the sparse encoder gets, ``world/base/tokens/kept|dropped``: its token cells (the first
  ``max_tokens`` in lexicographic order are kept, as the encoder does at test time);
- ``world/base/measured|commanded/<part>``: end-effector, torso and head frames (state / action);
  ``world/base`` moves along ``world/chassis_path``;
- ``plots/gripper/*``, ``plots/stage/*``: grippers and stage flags as time series.

With ``--checkpoint``: ``world/base/predicted|recorded/<part>`` (the predicted action chunk beside
the recorded one), ``plots/error/<component>`` (position error in m, rotation error in rad,
gripper and chassis-step errors of the first executed action), and, for DSPv2, ``attention/<view>/
token_<k>``: the Q-former's cross-attention from chosen voxel tokens to that view's image patches,
as heat maps over the images (last layer, mean over heads), with the tokens marked in 3D.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from dspv2 import geometry
from dspv2 import pointcloud as pc
from dspv2.embodiment import Embodiment, get_embodiment
from dspv2.observation import resize_images

POSE_PARTS = ("torso", "left_arm", "right_arm", "head")


def _rerun() -> Any:
    try:
        import rerun as rr
    except ImportError:  # pragma: no cover - part of the [viz] extra
        raise ImportError("dspv2 view needs rerun: pip install 'dspv2[viz]'") from None
    return rr


@dataclass
class ViewOptions:
    """What to draw. ``stride``: policy predictions every k frames; ``tokens``: voxel tokens whose
    attention is shown (nearest to each gripper, then the most attended-from ones)."""

    start: int = 0
    stop: int | None = None
    stride: int = 1
    tokens: int = 3
    max_points: int = 20000
    pointcloud: pc.PointCloudConfig | None = None
    token_stride: int = 32
    max_tokens: int = 300


# ------------------------------------------------------------------------------- computations


def token_cells(coords: np.ndarray, stride: int, max_tokens: int) -> tuple[np.ndarray, np.ndarray]:
    """Voxel coords (M, 3) -> (kept, dropped) token cells of a sparse encoder of total stride
    ``stride``: each stride-2 level keeps ``unique(floor(c / 2))``, so the cells are
    ``unique(floor(c / stride))``, sorted lexicographically; over ``max_tokens`` the encoder keeps
    its farthest-point subset (:func:`~dspv2.models.sparse_encoder.farthest_point_indices`)."""
    import torch

    from dspv2.models.sparse_encoder import farthest_point_indices

    if len(coords) == 0:
        return np.zeros((0, 3), np.int64), np.zeros((0, 3), np.int64)
    cells = np.unique(np.floor_divide(coords.astype(np.int64), stride), axis=0)  # lexicographic
    keep = np.zeros(len(cells), bool)
    keep[farthest_point_indices(torch.as_tensor(cells), max_tokens).numpy()] = True
    return cells[keep], cells[~keep]


def component_errors(emb: Embodiment, predicted: np.ndarray, recorded: np.ndarray) -> dict[str, float]:
    """Per-component error of one action: position (m) and rotation angle (rad) for poses, the
    absolute difference for scalars, the step's translation (m) and yaw (rad) for the chassis."""
    out: dict[str, float] = {}
    for comp in emb.components:
        s = emb.slice(comp.name)
        p, r = predicted[s], recorded[s]
        if comp.kind == "pose":
            out[f"{comp.name}/position_m"] = float(np.linalg.norm(p[:3] - r[:3]))
            out[f"{comp.name}/rotation_rad"] = float(geometry.quat_angle(p[3:], r[3:]))
        elif comp.kind == "se2_delta":
            out[f"{comp.name}/step_m"] = float(np.linalg.norm(p[:2] - r[:2]))
            out[f"{comp.name}/yaw_rad"] = float(abs(geometry.wrap_angle(p[2] - r[2])))
        else:
            out[comp.name] = float(abs(p[0] - r[0]))
    return out


def heatmap_overlay(image: np.ndarray, attention: np.ndarray, alpha: float = 0.55) -> np.ndarray:
    """(H, W, 3) uint8 image and an (h, w) attention map -> the image with the map (normalized to
    its maximum, nearest-upsampled to patches) blended on top in a red-yellow colour map."""
    H, W = image.shape[:2]
    a = attention / max(float(attention.max()), 1e-12)
    rows = (np.arange(H) * attention.shape[0] // H)[:, None]
    cols = (np.arange(W) * attention.shape[1] // W)[None, :]
    up = a[rows, cols]
    colour = np.stack([np.ones_like(up), up, np.zeros_like(up)], -1) * 255.0
    weight = alpha * up[..., None]
    return (image * (1 - weight) + colour * weight).round().clip(0, 255).astype(np.uint8)


@contextmanager
def _capture_encoder(policy: Any) -> Iterator[dict[str, Any]]:
    """The sparse encoder's tokens and the Q-former's attention of the forward passes inside."""
    from dspv2.models.qformer import capture_cross_attention

    model = policy.model
    seen: dict[str, Any] = {}

    def keep_tokens(module: Any, args: Any, output: Any) -> None:
        seen["tokens"] = output

    handle = model.sparse_encoder.register_forward_hook(keep_tokens)
    try:
        with capture_cross_attention(model.qformer) as weights:
            seen["weights"] = weights
            yield seen
    finally:
        handle.remove()


def choose_tokens(centers: np.ndarray, targets: list[np.ndarray], k: int) -> list[int]:
    """Token slots nearest to each target point (grippers), then the next slots in order, up to k."""
    chosen: list[int] = []
    for t in targets:
        if len(chosen) < k and len(centers):
            order = np.argsort(np.linalg.norm(centers - t[None], axis=1))
            chosen.append(next(int(i) for i in order if int(i) not in chosen))
    chosen += [i for i in range(len(centers)) if i not in chosen][: max(0, k - len(chosen))]
    return chosen[:k]


# ------------------------------------------------------------------------------- logging


class _Logger:
    def __init__(self, emb: Embodiment, fps: float, opts: ViewOptions) -> None:
        self.rr = _rerun()
        self.emb, self.fps, self.opts = emb, fps, opts

    def time(self, t: int) -> None:
        self.rr.set_time("frame", sequence=t)
        self.rr.set_time("time", duration=t / self.fps)

    def statics(self, world: np.ndarray) -> None:
        rr = self.rr
        rr.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
        path = np.concatenate([world[:, :2], np.zeros((len(world), 1))], 1)
        rr.log("world/chassis_path", rr.LineStrips3D([path], colors=[[120, 120, 255]]), static=True)

    def base(self, world_t: np.ndarray) -> None:
        rr = self.rr
        q = geometry.yaw_to_quat(np.asarray(world_t[2]))
        rr.log("world/base", rr.Transform3D(translation=[world_t[0], world_t[1], 0.0], quaternion=q))
        rr.log("world/base/axes", rr.TransformAxes3D(0.3))

    def poses(self, prefix: str, vec: np.ndarray, axis: float) -> None:
        rr = self.rr
        parts = self.emb.split(vec)
        for name in POSE_PARTS:
            if name in parts:
                p = parts[name]
                rr.log(f"world/base/{prefix}/{name}", rr.Transform3D(translation=p[:3], quaternion=p[3:7]))
                rr.log(f"world/base/{prefix}/{name}/axes", rr.TransformAxes3D(axis))

    def scalars(self, state: np.ndarray, action: np.ndarray, flags: dict[str, bool]) -> None:
        rr = self.rr
        s, a = self.emb.split(state), self.emb.split(action)
        for comp in self.emb.components:
            if comp.kind == "scalar":
                rr.log(f"plots/gripper/{comp.name}/measured", rr.Scalars([float(s[comp.name][0])]))
                rr.log(f"plots/gripper/{comp.name}/commanded", rr.Scalars([float(a[comp.name][0])]))
        for name, value in flags.items():
            rr.log(f"plots/stage/{name}", rr.Scalars([float(value)]))

    def camera(
        self,
        name: str,
        rgb: np.ndarray | None,
        depth: np.ndarray | None,
        intr: np.ndarray,
        T: np.ndarray,
        known: bool,
    ) -> None:
        rr = self.rr
        if rgb is not None:
            rr.log(f"cameras/{name}/rgb", rr.Image(rgb))
        if depth is not None:
            rr.log(f"cameras/{name}/depth", rr.DepthImage(depth, meter=1000.0))
        if known and np.any(intr) and rgb is not None:
            h, w = rgb.shape[:2]
            ent = f"world/base/cameras/{name}"
            rr.log(ent, rr.Transform3D(translation=T[:3, 3], mat3x3=T[:3, :3]))
            rr.log(
                ent,
                rr.Pinhole(
                    focal_length=[intr[0], intr[1]],
                    principal_point=[intr[2], intr[3]],
                    resolution=[w, h],
                    camera_xyz=rr.ViewCoordinates.RDF,
                    image_plane_distance=0.2,
                ),
            )
            rr.log(f"{ent}/image", rr.Image(rgb))

    def cloud(
        self, points: np.ndarray, colours: np.ndarray | None, coords: np.ndarray, cfg: pc.PointCloudConfig
    ):
        rr = self.rr
        step = max(1, len(points) // self.opts.max_points)
        rr.log(
            "world/base/cloud",
            rr.Points3D(points[::step], colors=None if colours is None else colours[::step], radii=0.002),
        )
        vs = cfg.voxel_size
        rr.log("world/base/voxels", rr.Points3D((coords + 0.5) * vs, radii=vs / 2, colors=[[80, 200, 255]]))
        kept, dropped = token_cells(coords, self.opts.token_stride, self.opts.max_tokens)
        size = self.opts.token_stride * vs
        for label, cells, colour in (("kept", kept, [60, 220, 60]), ("dropped", dropped, [150, 150, 150])):
            rr.log(
                f"world/base/tokens/{label}",
                rr.Boxes3D(
                    centers=(cells + 0.5) * size,
                    half_sizes=np.full((len(cells), 3), size / 2),
                    colors=[colour],
                ),
            )


def blueprint(cameras: list[str], attention_views: list[str]) -> Any:
    """The layout: 3D scene over the camera row on the left; plots and attention on the right."""
    import rerun.blueprint as rrb

    right = [
        rrb.TimeSeriesView(origin="plots/gripper", name="grippers"),
        rrb.TimeSeriesView(origin="plots/stage", name="stages"),
    ]
    if attention_views:
        right.append(rrb.TimeSeriesView(origin="plots/error", name="per-component error"))
        right.append(
            rrb.Grid(
                *[rrb.Spatial2DView(origin=f"attention/{v}", name=f"attention {v}") for v in attention_views]
            )
        )
    left = rrb.Vertical(
        rrb.Spatial3DView(origin="world", name="base frame, cloud, voxels, tokens, EE frames"),
        rrb.Horizontal(*[rrb.Spatial2DView(origin=f"cameras/{c}", name=c) for c in cameras]),
        row_shares=[3, 1],
    )
    return rrb.Blueprint(
        rrb.Horizontal(left, rrb.Vertical(*right), column_shares=[3, 2]),
        rrb.BlueprintPanel(state="collapsed"),
        rrb.SelectionPanel(state="collapsed"),
        rrb.TimePanel(state="collapsed"),
    )


def _flags(reader: Any, t: int) -> dict[str, bool]:
    return {
        k[len("stage_") :]: bool(reader.extra(k)[t])
        for k in reader.extra_names
        if k.startswith("stage_") and reader.extra(k).ndim == 1 and len(reader.extra(k)) == reader.num_frames
    }


def view_episode(
    path: str | Path, out: str | Path, opts: ViewOptions | None = None, policy: Any = None
) -> Path:
    """Log an episode file (and, given a policy, its predictions and attention) to ``out`` (.rrd)."""
    from dspv2.data.episode import EpisodeReader

    opts = opts or ViewOptions()
    rr = _rerun()
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    rr.init("dspv2", spawn=False)
    with EpisodeReader(path) as r:
        has_qformer = getattr(getattr(policy, "model", None), "qformer", None) is not None
        views = list(policy.config.observation.views) if has_qformer else []
        rr.save(str(out), default_blueprint=blueprint(r.camera_names, views))
        emb = r.embodiment or get_embodiment("s1")
        log = _Logger(emb, r.fps, opts)
        cfg = opts.pointcloud or (policy.config.observation.pointcloud if policy is not None else None)
        cfg = cfg or pc.PointCloudConfig()
        encoder = getattr(getattr(policy, "model", None), "sparse_encoder", None)
        if encoder is not None:
            opts.token_stride = encoder.cfg.total_stride
            opts.max_tokens = encoder.cfg.max_tokens
        log.statics(r.chassis_world)
        depth_cam = emb.depth_camera if emb.depth_camera in r.camera_names else None
        stop = min(r.num_frames, opts.stop if opts.stop is not None else r.num_frames)
        runner = _PolicyRunner(policy, r, emb, log, opts) if policy is not None else None
        for t in range(opts.start, stop):
            log.time(t)
            log.base(r.chassis_world[t])
            log.poses("measured", r.state[t], 0.08)
            log.poses("commanded", r.action[t], 0.05)
            log.scalars(r.state[t], r.action[t], _flags(r, t))
            for cam in r.camera_names:
                depth = r.depth(cam, t) if r.has_depth(cam) else None
                log.camera(
                    cam,
                    r.rgb(cam, t),
                    depth,
                    r.intrinsics(cam),
                    r.T_base_cam(cam)[t],
                    r.extrinsics_known(cam),
                )
            if depth_cam and r.has_depth(depth_cam) and r.extrinsics_known(depth_cam):
                rgb = r.rgb(depth_cam, t)
                points, colours = pc.depth_to_base_points(
                    r.depth(depth_cam, t), r.intrinsics(depth_cam), r.T_base_cam(depth_cam)[t],
                    cfg.max_depth, cfg.depth_scale, cfg.pixel_stride, rgb=rgb,
                )  # fmt: skip
                keep = pc.crop_mask(points, cfg.crop_low, cfg.crop_high)
                coords, _ = pc.voxelize(points[keep], cfg.voxel_size)
                log.cloud(points[keep], colours[keep], coords, cfg)
            if runner is not None:
                runner.step(t)
    rr.disconnect()
    return out


class _PolicyRunner:
    """Feeds every frame to the policy (its observation history stays right) and logs, every
    ``stride`` frames, the predicted chunk, the errors and the attention maps."""

    def __init__(self, policy: Any, reader: Any, emb: Embodiment, log: _Logger, opts: ViewOptions) -> None:
        from dspv2.observation import ObservationProcessor

        self.policy, self.r, self.emb, self.log, self.opts = policy, reader, emb, log, opts
        self.spec = policy.config.observation
        self.processor = ObservationProcessor(self.spec, policy.device)
        self.attention = getattr(getattr(policy, "model", None), "qformer", None) is not None
        policy.reset()

    def raw(self, t: int) -> dict[str, Any]:
        spec = self.spec
        cams = list(dict.fromkeys([*spec.views, *([spec.depth_camera] if spec.needs_depth else [])]))
        return self.r.observation(t, cams)

    def step(self, t: int) -> None:
        import torch

        policy, rr = self.policy, self.log.rr
        with torch.no_grad():
            batch = policy.observe(self.processor(self.raw(t)))
            if (t - self.opts.start) % self.opts.stride:
                return
            ctx = _capture_encoder(policy) if self.attention else _nothing()
            with ctx as seen:
                chunk = policy.predict_action_chunk(batch)[0, policy.config.first_executed :]
        chunk = chunk.double().cpu().numpy()
        recorded = self.r.action[t : t + len(chunk)]
        for name, value in component_errors(self.emb, chunk[0], self.r.action[t]).items():
            rr.log(f"plots/error/{name}", rr.Scalars([value]))
        for prefix, rows in (("predicted", chunk), ("recorded", recorded)):
            parts = self.emb.split(rows)
            for name in POSE_PARTS:
                if name in parts:
                    colour = [255, 80, 80] if prefix == "predicted" else [80, 255, 80]
                    rr.log(
                        f"world/base/{prefix}/{name}", rr.LineStrips3D([parts[name][:, :3]], colors=[colour])
                    )
        if self.attention and seen.get("weights"):
            self._attention(t, seen)

    def _attention(self, t: int, seen: dict[str, Any]) -> None:
        rr, spec = self.log.rr, self.spec
        tokens = seen["tokens"]
        valid = ~tokens.padding_mask[0].cpu().numpy()
        centers = tokens.centers[0].cpu().numpy()
        slots = np.flatnonzero(valid)
        parts = self.emb.split(self.r.state[t])
        targets = [parts[p][:3] for p in ("left_arm", "right_arm") if p in parts]
        chosen = [int(slots[i]) for i in choose_tokens(centers[slots], targets, self.opts.tokens)]
        weights = seen["weights"][-1][0].mean(0).cpu().numpy()  # last layer, mean over heads: (N, M)
        vision = self.policy.model.vision_encoder
        gh = spec.image_size[0] // vision.patch_size
        gw = spec.image_size[1] // vision.patch_size
        rr.log(
            "world/base/attention_tokens",
            rr.Points3D(centers[chosen], radii=0.03, labels=[f"token_{k}" for k in range(len(chosen))]),
        )
        for v, view in enumerate(spec.views):
            image = self.r.rgb(view, t)
            small = resize_images(image, spec.image_size).permute(1, 2, 0).numpy()
            for k, slot in enumerate(chosen):
                attn = weights[slot, v * gh * gw : (v + 1) * gh * gw].reshape(gh, gw)
                rr.log(f"attention/{view}/token_{k}", rr.Image(heatmap_overlay(small, attn)))


@contextmanager
def _nothing() -> Iterator[dict[str, Any]]:
    yield {}


def view_cache(cache: str | Path, entry: str, out: str | Path, opts: ViewOptions | None = None) -> Path:
    """Log one cached episode: the resized images and the voxels exactly as training reads them."""
    import h5py

    opts = opts or ViewOptions()
    rr = _rerun()
    cache = Path(cache)
    meta = json.loads((cache / "meta.json").read_text())
    path = cache / "episodes" / f"{entry}.h5"
    if not path.is_file():
        raise FileNotFoundError(
            f"no cache entry {entry!r} in {cache} (entries: {sorted(meta.get('episodes', {}))})"
        )
    emb = Embodiment.from_dict(meta["embodiment"]) if meta.get("embodiment") else get_embodiment("s1")
    pcfg = meta["config"].get("pointcloud")
    voxel = float(pcfg["voxel_size"]) if pcfg else 0.005
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    rr.init("dspv2", spawn=False)
    fps = float(meta["episodes"].get(entry, {}).get("fps", 10.0))
    log = _Logger(emb, fps, opts)
    with h5py.File(path, "r") as f:
        views = list(f["images"]) if "images" in f else []
        rr.save(str(out), default_blueprint=blueprint(views, []))
        state, action, world = f["state"][:], f["action"][:], f["chassis_world"][:]
        log.statics(world)
        offsets = f["voxels/offsets"][:] if "voxels" in f else None
        stop = min(len(state), opts.stop if opts.stop is not None else len(state))
        for t in range(opts.start, stop):
            log.time(t)
            log.base(world[t])
            log.poses("measured", state[t], 0.08)
            log.poses("commanded", action[t], 0.05)
            log.scalars(state[t], action[t], {})
            for v in views:
                rr.log(f"cameras/{v}/rgb", rr.Image(np.transpose(f["images"][v][t], (1, 2, 0))))
            if offsets is not None:
                a, b = int(offsets[t]), int(offsets[t + 1])
                coords, feats = f["voxels/coords"][a:b], f["voxels/feats"][a:b]
                rr.log(
                    "world/base/voxels", rr.Points3D(feats[:, :3], radii=voxel / 2, colors=[[80, 200, 255]])
                )
                kept, dropped = token_cells(coords, opts.token_stride, opts.max_tokens)
                size = opts.token_stride * voxel
                for label, cells in (("kept", kept), ("dropped", dropped)):
                    rr.log(
                        f"world/base/tokens/{label}",
                        rr.Boxes3D(
                            centers=(cells + 0.5) * size, half_sizes=np.full((len(cells), 3), size / 2)
                        ),
                    )
    rr.disconnect()
    return out


def main(argv: list[str]) -> int:
    p = argparse.ArgumentParser(
        prog="dspv2 view",
        description=__doc__.split("\n\n")[0],
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--episode", help="an episode file (.hdf5)")
    p.add_argument("--cache", help="a training cache folder (with --entry)")
    p.add_argument("--entry", help="cache entry name (an episode stem)")
    p.add_argument("--checkpoint", help="a policy (run, checkpoint or pretrained folder) to run on --episode")
    p.add_argument("--out", help="the .rrd to write (default: <name>.rrd here)")
    p.add_argument("--frames", default=":", help="START:STOP frames to log (default all)")
    p.add_argument("--stride", type=int, default=1, help="policy predictions every k frames")
    p.add_argument("--tokens", type=int, default=3, help="voxel tokens whose attention is shown")
    p.add_argument("--spawn", action="store_true", help="also open the rerun viewer (needs a display)")
    args = p.parse_args(argv)
    start, _, stop = args.frames.partition(":")
    opts = ViewOptions(start=int(start or 0), stop=int(stop) if stop else None, stride=max(1, args.stride))
    opts.tokens = args.tokens
    try:
        if args.cache:
            if not args.entry:
                p.error("--cache needs --entry")
            out = view_cache(args.cache, args.entry, args.out or f"{args.entry}.rrd", opts)
        elif args.episode:
            policy = None
            if args.checkpoint:
                from dspv2.evaluation.rollout import resolve_checkpoint
                from dspv2.policies.base import Policy

                policy = Policy.from_pretrained(resolve_checkpoint(args.checkpoint))
                policy.eval()
            out = view_episode(args.episode, args.out or f"{Path(args.episode).stem}.rrd", opts, policy)
        else:
            p.error("give --episode (optionally with --checkpoint) or --cache with --entry")
    except (FileNotFoundError, KeyError, ValueError) as err:
        print(f"dspv2 view: {err}", file=sys.stderr)
        return 2
    print(f"wrote {out} (open it with: rerun {out})")
    if args.spawn:
        if not (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")):
            print("dspv2 view: --spawn needs a display; open the .rrd on a machine with one", file=sys.stderr)
            return 0
        import subprocess

        subprocess.Popen([sys.executable, "-m", "rerun", str(out)])
    return 0
