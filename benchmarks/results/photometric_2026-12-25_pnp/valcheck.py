"""A checkpoint's held-out loss recomputed in a fresh process (the trainer's own function, the
run's config and split), to check the values a run logged:

    python benchmarks/results/photometric_2026-12-25_pnp/valcheck.py RUN_DIR STEP
"""

import contextlib
import os
import sys

import torch

from dspv2.configs import load_config
from dspv2.data.dataset import build_datasets
from dspv2.policies.base import get_policy_class
from dspv2.training.config import TrainConfig
from dspv2.training.trainer import DistInfo, evaluate_loss

torch.set_num_threads(1)
run, step = sys.argv[1], sys.argv[2]
cfg = load_config(TrainConfig, os.path.join(run, "config.yaml"))
_, val_ds, _ = build_datasets(cfg.dataset, cfg.policy, seed=cfg.seed)
folder = os.path.join(run, "checkpoints", step, "pretrained")
policy = get_policy_class(cfg.policy.type_name).from_pretrained(folder)
loss = evaluate_loss(policy, val_ds, cfg, torch.device("cpu"), DistInfo.from_env(), contextlib.nullcontext)
print(step, loss)
