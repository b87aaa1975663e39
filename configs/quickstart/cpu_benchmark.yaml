# The CPU benchmark recipe in one command (issue 8's "<= 2 h of collection + training"):
#   dspv2 quickstart --config configs/quickstart/cpu_benchmark.yaml
# The quickstart's policy (quickstart.cpu_policy) on 200 PickAndPlace demonstrations recorded 8 frames
# past the success, whose last 8 frames are labels only, trained 6000 steps on two threads, then
# evaluated on 50 unseen scenes of the original setting and of each variant. It is the cell
# lo8_s0:200:6000 of benchmarks/learning_curve.py (same data, configuration and seed), measured on
# 2 CPU cores (2026-12-24): 40/50 picks, 5/50 places on the original setting, 85 min of training;
# benchmarks/results/learning_curve_2026-12-24_pnp_200demos/README.md. The two-stage recipe there
# (this training on the default data, then a 1000-step fine-tune with the label-only tail) placed 19/50.
out: runs/cpu_benchmark
task: PickAndPlace
episodes: 200
after_success_steps: 8
label_only_tail: 8
steps: 6000
seed: 0
torch_threads: 2
eval_episodes: 50
eval_variants: [light, spatial]
