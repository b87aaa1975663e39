# The CPU configuration the quickstart trains (dspv2 small_config + quickstart.cpu_dataset), on a
# cache built with
#   dspv2 preprocess --episodes data/pnp/episodes --out data/cache 'image_size=[84,84]' pointcloud.voxel_size=0.02
# docs/dspv2.md "The CPU configuration" says how each choice was measured.
run_name: small_cpu
output_dir: runs
policy:
  type: dspv2
  dim_model: 128
  normalization_quantiles: [0.0, 100.0]
  observation:
    image_size: [84, 84]
    pointcloud: {voxel_size: 0.02}
  vision: {pretrained: null, finetune: full, hidden_size: 96, num_layers: 3, num_heads: 3, patch_size: 14}
  sparse: {stem_channels: 16, planes: [16, 32, 64], blocks: [1, 1, 1], max_tokens: 64}
  qformer: {num_layers: 1, num_heads: 4}
  readout: {mode: all_tokens, num_layers: 0, num_heads: 4}
  state_encoder: {mask_prob: 0.0, dropout_prob: 0.5}
  head: {num_layers: 2, num_heads: 4}
  optimizer: {lr: 0.001, warmup_steps: 100}
dataset:
  cache_dir: data/cache
  stats_range_floor: 0.02
  image_augmentation: {hue: 0.0}
steps: 3000
batch_size: 16
num_workers: 1
