# The first row of the paper's table on 2 CPU cores: the baselines on PickAndPlace, trained on the
# CPU benchmark recipe's 200 demonstrations (recorded 8 frames past the success; those frames are
# label-only, as in the recipe's fine-tune) with the recipe's training time each (DSPv2's two stages
# took 2427 s), evaluated on 50 unseen scenes (seeds 100000-100049, temporal ensembling) of the
# original setting and of each generalization variant.
#   dspv2 compare --config configs/compare/pick_and_place_cpu.yaml --threads 2
# Without `episodes` the campaign records its own 200 demonstrations first (about 4 min with 2 workers).
tasks: [PickAndPlace]
policies: [dp3, dp, wbvima, dspv2_diffusion]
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
