#!/bin/bash
# DSPv2 CPU recipe (two stages, 6000 + 1000 steps) + observation.odometry, on the recipe's 200 demos
set -e
cd /work/main
R=benchmarks/results/quickstart_2026-12-24_two_stage_one_command
C=/work/qs4/out/cache
O=/work/odo/out
.venv/bin/dspv2 train --config $R/run_config.yaml --threads 2 dataset.cache_dir=$C output_dir=$O policy.observation.odometry=true
.venv/bin/dspv2 train --config $R/finetune_config.yaml --threads 2 dataset.cache_dir=$C output_dir=$O policy.observation.odometry=true init_from=$O/run/checkpoints/006000
MUJOCO_GL=egl .venv/bin/dspv2 eval --checkpoint $O/finetune --task PickAndPlace --episodes 50 --seed 100000 --executor ensemble --workers 2 --videos 0 --out $O/eval/original
echo DONE
