# The two-stage CPU benchmark recipe in one command:
#   dspv2 quickstart --config configs/quickstart/cpu_benchmark_two_stage.yaml
# 200 PickAndPlace demonstrations recorded 8 frames past the success; the quickstart's policy
# (quickstart.cpu_policy) trained 6000 steps on them with those 8 frames left out (dataset.drop_tail:
# the same frames, split and statistics as demonstrations recorded without them), then fine-tuned
# 1000 steps from that checkpoint with the 8 frames as a label-only tail (lr 1e-4, 50 warm-up steps),
# then evaluated on 50 unseen scenes of the original setting and of each variant. Both stages are
# the cells of benchmarks/learning_curve.py measured on 2 CPU cores (2026-12-24, two commands there):
# objaux_s0:200:6000 (48/50 picks, 2/50 places; 76 min of training) and its fine-tune ftlo8:200:1000
# (46/50 picks, 19/50 places; 13 min); benchmarks/results/learning_curve_2026-12-24_pnp_200demos/.
# About 95 min of collection, preprocessing and training in all on that machine, then the evaluations.
# Run end to end as this one command (2026-12-24, a faster 2-core EPYC with AVX-512: 45 min, then 33
# min of evaluations): 38/50 picks, 17/50 places; spatial 29/50, 13/50; light 1/50, 0/50
# (benchmarks/results/quickstart_2026-12-24_two_stage_one_command/).
out: runs/cpu_benchmark_two_stage
task: PickAndPlace
episodes: 200
after_success_steps: 8
label_only_tail: 8
steps: 6000
finetune_steps: 1000
finetune_lr: 0.0001
finetune_warmup_steps: 50
seed: 0
torch_threads: 2
eval_episodes: 50
eval_variants: [light, spatial]
