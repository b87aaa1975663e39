# The CPU configuration the quickstart trains (DSPv2 small_config), on any cache built with
#   dspv2 preprocess ... 'image_size=[84,84]' pointcloud.voxel_size=0.01
run_name: small_cpu
output_dir: runs
policy:
  type: dspv2
  dim_model: 128
  observation:
    image_size: [84, 84]
    pointcloud: {voxel_size: 0.01}
  vision: {pretrained: null, finetune: full, hidden_size: 96, num_layers: 3, num_heads: 3, patch_size: 14}
  sparse: {stem_channels: 16, planes: [16, 32, 64, 128], max_tokens: 96}
  qformer: {num_layers: 1, num_heads: 4}
  readout: {num_layers: 1, num_heads: 4}
  head: {num_layers: 2, num_heads: 4}
  optimizer: {lr: 0.0005, warmup_steps: 100}
dataset:
  cache_dir: data/cache
steps: 700
batch_size: 16
num_workers: 1
