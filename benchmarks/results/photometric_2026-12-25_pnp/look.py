"""The figure light_variant_and_augmentation.png: the four views (head, left wrist, right wrist,
torso) of seed 100000 in the original setting, of seeds 100001-100003 under the light variant, and
three draws of run.sh's photometric augmentation applied to the original frame.

    MUJOCO_GL=egl python benchmarks/results/photometric_2026-12-25_pnp/look.py OUT.png
"""

import sys

import gymnasium as gym
import imageio.v3 as iio
import numpy as np
import torch

import dspv2.sim  # noqa: F401  (registers the environments)
from dspv2.constants import OBS_IMAGES
from dspv2.data.dataset import ImageAugmentation, ImageAugmentationConfig

VIEWS = ["head", "left_wrist", "right_wrist", "torso"]
rows = []
for i, variant in enumerate(["original", "light", "light", "light"]):
    name = None if variant == "original" else variant
    env = gym.make("dspv2/PickAndPlace-v0", variant=name, image_size=128)
    obs, _ = env.reset(seed=100000 + i)
    rows.append(np.concatenate([obs["rgb"][k] for k in VIEWS], axis=1))
    env.close()
torch.manual_seed(1)
cfg = ImageAugmentationConfig(
    perspective_p=0.0,
    crop_scale=(1.0, 1.0),
    jitter_p=0.8,
    brightness=0.7,
    contrast=0.3,
    saturation=0.3,
    hue=0.0,
    illuminant_p=0.5,
)
frame = torch.from_numpy(rows[0]).permute(2, 0, 1)[None].repeat(3, 1, 1, 1)
augmented = ImageAugmentation(cfg, tuple(rows[0].shape[:2]))({OBS_IMAGES: frame})[OBS_IMAGES]
rows += [(a.permute(1, 2, 0).numpy() * 255).astype(np.uint8) for a in augmented]
iio.imwrite(sys.argv[1], np.concatenate(rows, axis=0))
