# The first row of the paper's table on 2 CPU cores: DSPv2 (the CPU benchmark recipe) and the
# baselines on PickAndPlace, trained on the same 200 demonstrations (recorded 8 frames past the
# success; those frames are label-only) with the same training time each (the recipe's two stages
# took 2427 s = 40 min in configs/quickstart/cpu_benchmark_two_stage.yaml), evaluated on 50 unseen
# scenes (seeds 100000-100049, temporal ensembling) of the original setting and of each
# generalization variant (light, spatial).
#   dspv2 compare --config configs/compare/pick_and_place_cpu.yaml --threads 2
# A subset of the table from the same file: add e.g. 'policies=[dp,wbvima]' (the other methods'
# settings below are kept for them, unused).
# The campaign records its 200 demonstrations first (about 4 min with 2 workers); `episodes=DIR`
# trains on ones recorded before (e.g. the recipe's: runs/cpu_benchmark_two_stage/episodes).
# About 8 h on 2 CPU cores (per method 40 min of training, then 35-60 min of evaluations with 2
# processes: DP3's took 17 / 14 / 28 min for original / spatial / light); an interrupted campaign
# resumes where it stopped (training from its checkpoints, evaluations episode by episode).
tasks: [PickAndPlace]
policies: [dspv2, dspv2_diffusion, dp3, dp, wbvima]
size: small
out: runs/compare_pick_and_place_cpu
demos: 200
after_success_steps: 8
label_only_tail: 8
train_minutes: 40
batch_size: 16
num_workers: 1
eval_episodes: 50
eval_workers: 2
videos: 0
execution: ensemble
seed: 0
# DSPv2's CPU recipe (dspv2.quickstart.cpu_policy and cpu_dataset, and the two stages of
# configs/quickstart/cpu_benchmark_two_stage.yaml: 6/7 of the steps with the tail left out, then
# 1/7 from there with the tail as labels at lr 1e-4)
policy_overrides:
  dspv2: [vision.backbone=conv, "object_aux.names=[basket]", object_aux.weight=1.0, object_aux.yaw_symmetry=2]
train_overrides:
  dspv2: [dataset.stats_range_floor=0.02, dataset.image_augmentation.enabled=false, dataset.image_augmentation.hue=0.0]
finetune:
  dspv2: {share: 0.14285714285714285, lr: 0.0001, warmup_steps: 50}
