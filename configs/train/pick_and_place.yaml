# DSPv2 (paper size) on simulated PickAndPlace demonstrations.
#   dspv2 collect --task PickAndPlace --episodes 100 --out data/pnp/episodes --image-size 224 --workers 4
#   dspv2 preprocess --episodes data/pnp/episodes --out data/pnp/cache 'image_size=[224,224]'
#   torchrun --nproc-per-node 4 $(which dspv2) train --config configs/train/pick_and_place.yaml
# The authors trained 300 epochs at a global batch of 160 on 4 GPUs (40 per GPU).
run_name: pick_and_place
output_dir: runs
policy:
  type: dspv2          # every field defaults to the paper (configs/policy/dspv2_paper.yaml)
dataset:
  cache_dir: data/pnp/cache
  val_fraction: 0.05
  max_episodes: 100
steps: 60000
batch_size: 40
num_workers: 8
save_freq: 5000
val_freq: 1000
