# The quickstart's recipe (dspv2 quickstart): quickstart.cpu_policy + quickstart.cpu_dataset without
# image augmentation, on PickAndPlace demonstrations whose expert stops off the basket's centre line:
#   dspv2 collect --task PickAndPlace --episodes 100 --out data/pnp/episodes --image-size 150 --workers 2 --clean-labels \
#     --expert stop_spread=[0.08,0.10] --expert standoff=[0.45,0.57]
#   dspv2 preprocess --episodes data/pnp/episodes --out data/pnp/cache 'image_size=[84,84]' pointcloud.voxel_size=0.02
#   dspv2 train --config configs/train/pick_and_place_cpu.yaml
# docs/dspv2.md "The CPU configuration" says how each choice was measured.
run_name: pick_and_place_cpu
output_dir: runs
policy:
  type: dspv2
  dim_model: 128
  normalization_quantiles: [0.0, 100.0]
  observation:
    image_size: [84, 84]
    pointcloud: {voxel_size: 0.02}
  vision: {backbone: conv, pretrained: null, finetune: full, hidden_size: 96, num_layers: 3, num_heads: 3, patch_size: 14}
  sparse: {stem_channels: 16, planes: [16, 32, 64], blocks: [1, 1, 1], max_tokens: 64}
  qformer: {num_layers: 1, num_heads: 4}
  readout: {mode: all_tokens, num_layers: 0, num_heads: 4}
  state_encoder: {mask_prob: 0.0, dropout_prob: 0.5}
  head: {num_layers: 2, num_heads: 4}
  optimizer: {lr: 0.001, warmup_steps: 100}
  object_aux: {names: [basket], weight: 1.0, yaw_symmetry: 2}
dataset:
  cache_dir: data/pnp/cache
  stats_range_floor: 0.02
  image_augmentation: {hue: 0.0, enabled: false}
steps: 1500
batch_size: 16
num_workers: 1
