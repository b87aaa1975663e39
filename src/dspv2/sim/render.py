"""Look at episodes: an mp4 with all cameras tiled (step index and stage flags overlaid) and a PNG
contact sheet, from an episode file or from a live expert rollout.

Command line (``dspv2 render``)::

    dspv2 render --episode data/episode_000000.hdf5 --out out/
    dspv2 render --task PickAndPlace --seed 0 --out out/ [--variant light] [--image-size 128]
    dspv2 render --task PickAndPlace --settings --out docs/sheets/   # original vs every variant
"""

from __future__ import annotations

import argparse
import math
from collections.abc import Sequence
from pathlib import Path

import numpy as np
from tqdm import tqdm

from dspv2.sim.cameras import VIEW_ORDER, tile_frame

__all__ = [
    "VIEW_ORDER",
    "annotate",
    "contact_sheet",
    "episode_frames",
    "rollout_frames",
    "settings_sheet",
    "tile_frame",
    "write_video",
]


def annotate(
    frame: np.ndarray, lines: Sequence[str], scale: int = 1, font_size: int | None = None
) -> np.ndarray:
    """Overlay text lines at the top-left (Pillow's default font, at ``font_size`` pixels if given;
    no-op without Pillow)."""
    try:
        from PIL import Image, ImageDraw, ImageFont
    except ImportError:  # pragma: no cover - Pillow comes with matplotlib
        return frame
    img = Image.fromarray(frame)
    if scale > 1:
        img = img.resize((img.width * scale, img.height * scale), Image.NEAREST)
    draw = ImageDraw.Draw(img)
    font = None
    if font_size is not None:
        try:
            font = ImageFont.load_default(size=font_size)
        except TypeError:  # pragma: no cover - Pillow < 10.1: the fixed bitmap font
            font = None
    y = 2
    for line in lines:
        box = draw.textbbox((3, y), line, font=font)
        draw.rectangle((box[0] - 2, box[1] - 1, box[2] + 2, box[3] + 1), fill=(0, 0, 0))
        draw.text((3, y), line, fill=(255, 255, 255), font=font)
        y = box[3] + 3
    return np.asarray(img)


def _labels(step: int, stages: dict[str, bool] | None) -> list[str]:
    lines = [f"step {step}"]
    if stages:
        lines.append(" ".join(f"{k}:{'Y' if v else '-'}" for k, v in stages.items()))
    return lines


def _upscale(n: int) -> int:
    """Integer upscale so that small (96 px) tiles leave room for readable overlay text."""
    return max(1, math.ceil(256 / max(n, 1)))


def write_video(
    path: str | Path,
    frames: Sequence[dict[str, np.ndarray]],
    fps: float = 10.0,
    stages: Sequence[dict[str, bool]] | None = None,
) -> Path:
    """mp4 (H.264 via imageio-ffmpeg) of per-step camera dicts, tiled and annotated."""
    import imageio.v2 as imageio

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    if not frames:
        raise ValueError("no frames to write")
    scale = _upscale(next(iter(frames[0].values())).shape[0])
    with imageio.get_writer(path, fps=fps, codec="libx264", quality=7, macro_block_size=16) as writer:
        for t, rgb in enumerate(tqdm(frames, desc=f"video {path.name}", leave=False)):
            tile = annotate(tile_frame(rgb), _labels(t, stages[t] if stages else None), scale)
            pad_h, pad_w = (-tile.shape[0]) % 16, (-tile.shape[1]) % 16
            if pad_h or pad_w:
                tile = np.pad(tile, ((0, pad_h), (0, pad_w), (0, 0)))
            writer.append_data(tile)
    return path


def contact_sheet(
    path: str | Path,
    frames: Sequence[dict[str, np.ndarray]],
    n: int = 8,
    stages: Sequence[dict[str, bool]] | None = None,
    columns: int = 4,
) -> Path:
    """PNG grid of ``n`` evenly spaced steps, each the tiled cameras with step and stage labels."""
    import imageio.v2 as imageio

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    if not frames:
        raise ValueError("no frames for a contact sheet")
    idx = np.unique(np.linspace(0, len(frames) - 1, min(n, len(frames))).round().astype(int))
    scale = _upscale(next(iter(frames[0].values())).shape[0])
    tiles = [
        annotate(tile_frame(frames[i]), _labels(int(i), stages[i] if stages else None), scale) for i in idx
    ]
    h, w = tiles[0].shape[:2]
    cols = min(columns, len(tiles))
    rows = math.ceil(len(tiles) / cols)
    sheet = np.full((rows * (h + 4), cols * (w + 4), 3), 255, dtype=np.uint8)
    for k, tile in enumerate(tiles):
        r, c = divmod(k, cols)
        sheet[r * (h + 4) : r * (h + 4) + h, c * (w + 4) : c * (w + 4) + w] = tile
    imageio.imwrite(path, sheet)
    return path


# ----------------------------------------------------------------------------------- sources


def rollout_frames(
    task: str,
    seed: int,
    variant: str | None = None,
    image_size: int = 128,
    noise: float = 0.5,
    overview: bool = True,
) -> tuple[list[dict[str, np.ndarray]], list[dict[str, bool]], dict]:
    """Run the task's expert with rendering on; returns per-step images, stage flags, final info.

    ``overview`` adds a third-person world camera (not an observation) to each frame.
    """
    from dspv2.sim.cameras import CameraRenderer
    from dspv2.sim.env import make_env

    env = make_env(task, variant, image_size=image_size, render=True)
    h, w = env.config.image_shape
    extra = CameraRenderer(env.sim.model, ("overview",), w, h, ()) if overview else None

    def frame(obs: dict) -> dict[str, np.ndarray]:
        return {**obs["rgb"], **(extra.render(env.sim.data)[0] if extra else {})}

    try:
        obs, info = env.reset(seed=seed)
        expert = env.make_expert(noise=noise)
        expert.reset(obs)
        frames, stages = [frame(obs)], [info["stages"]]
        for _ in tqdm(range(env.max_steps), desc=f"{task} seed {seed}", leave=False):
            obs, _, terminated, truncated, info = env.step(expert.act(obs))
            frames.append(frame(obs))
            stages.append(info["stages"])
            if terminated or truncated:
                break
    finally:
        if extra is not None:
            extra.close()
        env.close()
    return frames, stages, info


def settings_sheet(task: str, seed: int, path: str | Path, image_size: int = 224, noise: float = 0.5) -> Path:
    """PNG of a task in its original setting and every variant (same seed), all four cameras.

    One row per setting and moment (the first frame, the step the first stage is done, the last
    step), the robot's cameras side by side, labelled with the setting, step and stage flags.
    """
    import imageio.v2 as imageio

    from dspv2.sim import robot as R
    from dspv2.sim.cameras import CameraRenderer
    from dspv2.sim.env import make_env
    from dspv2.sim.tasks import get_task

    rows = []
    for variant in (None, *get_task(task).variants):
        env = make_env(task, variant, image_size=image_size, render=False)
        h, w = env.config.image_shape
        renderer = CameraRenderer(env.sim.model, R.CAMERAS, w, h, ())
        try:
            obs, info = env.reset(seed=seed)
            expert = env.make_expert(noise=noise)
            expert.reset(obs)
            shots = [(0, renderer.render(env.sim.data)[0], info["stages"])]
            first_stage = env.task.stages[0]
            for _ in range(env.max_steps):
                obs, _, terminated, truncated, info = env.step(expert.act(obs))
                if info["stages"][first_stage] and len(shots) == 1:
                    shots.append((info["step"], renderer.render(env.sim.data)[0], info["stages"]))
                if terminated or truncated:
                    break
            shots.append((info["step"], renderer.render(env.sim.data)[0], info["stages"]))
        finally:
            renderer.close()
            env.close()
        for step, rgb, stages in shots:
            strip = np.concatenate([rgb[c] for c in R.CAMERAS], axis=1)
            flags = " ".join(f"{k}:{'Y' if v else '-'}" for k, v in stages.items())
            rows.append(annotate(strip, [f"{task} / {variant or 'original'}  step {step}  {flags}"]))
    header = np.full((18, rows[0].shape[1], 3), 255, np.uint8)
    header = annotate(header, ["   |   ".join(f"{c} ({w}x{h})" for c in R.CAMERAS)])
    sheet = np.concatenate(
        [header, *[np.pad(r, ((0, 3), (0, 0), (0, 0)), constant_values=255) for r in rows]]
    )
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    imageio.imwrite(path, sheet)
    return path


def episode_frames(
    path: str | Path,
) -> tuple[list[dict[str, np.ndarray]], list[dict[str, bool]] | None, float]:
    """Per-step images (and stage flags if the collector stored ``extras/stage_<name>``) of a file."""
    from dspv2.data.episode import read_episode

    ep = read_episode(path)
    names = [c for c in ep.cameras if ep.cameras[c].rgb is not None]
    n = ep.num_frames
    frames = [{c: np.asarray(ep.cameras[c].rgb[t]) for c in names} for t in range(n)]
    keys = sorted(k for k in ep.extras if k.startswith("stage_"))
    stages = [{k[6:]: bool(ep.extras[k][t]) for k in keys} for t in range(n)] if keys else None
    return frames, stages, float(ep.fps)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="dspv2 render", description=__doc__.split("\n\n")[0])
    src = parser.add_mutually_exclusive_group(required=True)
    src.add_argument("--episode", type=Path, help="episode file (.hdf5) to render")
    src.add_argument("--task", help="run this task's expert live instead, e.g. PickAndPlace")
    parser.add_argument("--seed", type=int, default=0, help="seed of the live rollout")
    parser.add_argument("--variant", default=None, help="variant of the live rollout (default: original)")
    parser.add_argument(
        "--image-size", type=int, default=128, help="camera image width of the live rollout (16:9)"
    )
    parser.add_argument("--noise", type=float, default=0.5, help="expert action-noise scale")
    parser.add_argument("--out", type=Path, required=True, help="output folder")
    parser.add_argument("--frames", type=int, default=8, help="frames on the contact sheet")
    parser.add_argument("--no-video", action="store_true", help="contact sheet only")
    parser.add_argument(
        "--settings", action="store_true", help="with --task: one sheet of the original and every variant"
    )
    args = parser.parse_args(argv)
    if args.settings:
        if args.task is None:
            parser.error("--settings needs --task")
        sheet = settings_sheet(args.task, args.seed, args.out / f"{args.task}_settings.png", args.image_size)
        print(f"wrote {sheet}")
        return 0

    if args.episode is not None:
        frames, stages, fps = episode_frames(args.episode)
        stem = args.episode.stem
    else:
        from dspv2.sim.tasks import get_task

        try:
            get_task(args.task)
        except ValueError as err:
            parser.error(str(err))
        frames, stages, info = rollout_frames(args.task, args.seed, args.variant, args.image_size, args.noise)
        fps = 10.0
        stem = f"{args.task}_{args.variant or 'original'}_seed{args.seed}"
        print(f"{stem}: {len(frames) - 1} steps, stages {info['stages']}, success {info['success']}")
    sheet = contact_sheet(args.out / f"{stem}.png", frames, args.frames, stages)
    print(f"wrote {sheet}")
    if not args.no_video:
        print(f"wrote {write_video(args.out / f'{stem}.mp4', frames, fps, stages)}")
    return 0
