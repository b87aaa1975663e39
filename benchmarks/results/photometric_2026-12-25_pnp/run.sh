#!/bin/bash
# DSPv2 CPU recipe (two stages, 6000 + 1000 steps) with photometric-only image augmentation in both
# stages (no crop, no perspective: the voxel -> pixel projection of the Q-former stays exact):
# Planckian illuminant jitter (p 0.5) + brightness/contrast/saturation jitter (p 0.8), on the
# recipe's 200 demos; evaluated on light first (what it is for), then original and spatial.
set -e
cd /work/main
R=benchmarks/results/quickstart_2026-12-24_two_stage_one_command
C=/work/qs4/out/cache
O=/work/photo/out
AUG="dataset.image_augmentation.enabled=true dataset.image_augmentation.perspective_p=0.0 dataset.image_augmentation.crop_scale=[1.0,1.0] dataset.image_augmentation.jitter_p=0.8 dataset.image_augmentation.brightness=0.7 dataset.image_augmentation.contrast=0.3 dataset.image_augmentation.saturation=0.3 dataset.image_augmentation.hue=0.0 dataset.image_augmentation.illuminant_p=0.5"
.venv/bin/dspv2 train --config $R/run_config.yaml --threads 2 dataset.cache_dir=$C output_dir=$O $AUG
.venv/bin/dspv2 train --config $R/finetune_config.yaml --threads 2 dataset.cache_dir=$C output_dir=$O $AUG init_from=$O/run/checkpoints/006000
for V in light original spatial; do
  VARG=""; [ $V != original ] && VARG="--variant $V"
  MUJOCO_GL=egl .venv/bin/dspv2 eval --checkpoint $O/finetune --task PickAndPlace $VARG --episodes 50 --seed 100000 --executor ensemble --workers 2 --videos 0 --out $O/eval/$V
done
echo DONE
