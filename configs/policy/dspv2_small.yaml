# DSPv2 sized for 2 CPU cores (small_config): random-init tiny ViT at 84 px, width 128, 2 cm voxels,
# 3 sparse stages, 64 tokens, all-tokens readout, whole-state dropout 0.5 (docs/dspv2.md).
# Use as the policy of a training run: `dspv2 train --config <train.yaml>` with `policy:` set to this.
type: dspv2
embodiment: s1
chunk_size: 16
n_action_steps: 16
n_obs_steps: 1
rotation: rot6d
action_positions: absolute  # relative: pose positions learned relative to the current state (docs/dspv2.md)
normalization: min_max_01
normalization_quantiles: [0.0, 100.0]
image_augmentation: true
observation:
  views: [head, left_wrist, right_wrist, torso]
  image_size: [84, 84]
  pointcloud:
    crop_low: [0.0, -1.0, -0.2]
    crop_high: [3.0, 1.0, 1.5]
    voxel_size: 0.02
    max_depth: 3.5
    depth_scale: 1000.0
    pixel_stride: 1
  depth_camera: head
  voxel_colors: false
  use_voxels: true
  num_points: null
  point_sampling: fps
  render_size: null
optimizer:
  lr: 0.001
  betas: [0.95, 0.999]
  weight_decay: 1.0e-06
  warmup_steps: 100
  schedule: cosine
  grad_clip_norm: null
  min_lr_ratio: 0.0
dim_model: 128
vision:
  backbone: dinov2
  conv_channels: [32, 64, 128]
  pretrained: null
  finetune: full
  num_views: 4
  image_size: [84, 84]
  hidden_size: 96
  num_layers: 3
  num_heads: 3
  mlp_ratio: 4
  patch_size: 14
  lora_r: 16
  lora_alpha: 16.0
  lora_dropout: 0.1
  lora_use_rslora: true
  lora_target_modules: null
  pos_init_std: 1.0
sparse:
  in_channels: 3
  stem_channels: 16
  planes: [16, 32, 64]
  blocks: [1, 1, 1]
  stem_bn_momentum: 0.02
  bn_momentum: 0.1
  max_tokens: 64
  voxel_size: 0.02
  pos_temperature: 10000.0
  pos_offset: 400
  pos_max: 800
  backend: spconv
qformer:
  num_layers: 1
  num_heads: 4
  dim_feedforward: null
  dropout: 0.1
  activation: gelu
  norm_first: false
  layer_norm_eps: 1.0e-05
  num_queries: 64
  query_init_std: 1.0
readout:
  num_layers: 0
  num_heads: 4
  dim_feedforward: null
  dropout: 0.1
  activation: relu
  norm_first: false
  layer_norm_eps: 1.0e-05
  mode: all_tokens
  num_decoder_layers: 1
  num_readout_queries: 1
  all_tokens_add_pos: true
state_encoder:
  mask_prob: 0.0
  dropout_prob: 0.5
  hidden_dims: []
  activation: gelu
head:
  num_layers: 2
  num_heads: 4
  dim_feedforward: null
  dropout: 0.1
  activation: gelu
  norm_first: false
  layer_norm_eps: 1.0e-05
  start_token: zeros
  level_embedding: false
  loss: final
vision_backbone: null
