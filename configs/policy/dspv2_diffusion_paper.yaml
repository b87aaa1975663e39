# DSPv2 w. Diff Head (the paper's ablation): the DSPv2 encoder of dspv2_paper.yaml, the Dense Head replaced
# by a 1-D UNet (256-512-1024) on the flattened [readout, state] tokens, eps, DDIM 16, T = 16.
type: dspv2_diffusion
embodiment: s1
chunk_size: 16
n_action_steps: 16
n_obs_steps: 1
normalization: min_max_11
normalization_quantiles: [0.0, 100.0]
image_augmentation: true
observation:
  views: [head, left_wrist, right_wrist, torso]
  image_size: [224, 224]
  pointcloud:
    crop_low: [0.0, -1.0, -0.2]
    crop_high: [3.0, 1.0, 1.5]
    voxel_size: 0.005
    max_depth: 3.5
    depth_scale: 1000.0
    pixel_stride: 1
  depth_camera: head
  voxel_colors: false
  use_voxels: true
  num_points: null
  point_sampling: fps
optimizer:
  lr: 0.0003
  betas: [0.95, 0.999]
  weight_decay: 1.0e-06
  warmup_steps: 2000
  schedule: cosine
  grad_clip_norm: null
  min_lr_ratio: 0.0
dim_model: 512
vision:
  pretrained: facebook/dinov2-base
  finetune: lora
  num_views: 4
  image_size: [224, 224]
  hidden_size: 768
  num_layers: 12
  num_heads: 12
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
  stem_channels: 64
  planes: [64, 128, 256, 512]
  blocks: [1, 1, 1, 1]
  stem_bn_momentum: 0.02
  bn_momentum: 0.1
  max_tokens: 300
  voxel_size: 0.005
  pos_temperature: 10000.0
  pos_offset: 400
  pos_max: 800
  backend: spconv
qformer:
  num_layers: 2
  num_heads: 8
  dim_feedforward: null
  dropout: 0.1
  activation: gelu
  norm_first: false
  layer_norm_eps: 1.0e-05
  num_queries: 300
  query_init_std: 1.0
readout:
  num_layers: 4
  num_heads: 8
  dim_feedforward: null
  dropout: 0.1
  activation: relu
  norm_first: false
  layer_norm_eps: 1.0e-05
  mode: detr
  num_decoder_layers: 1
  num_readout_queries: 1
  all_tokens_add_pos: true
state_encoder:
  mask_prob: 0.3
  hidden_dims: []
  activation: gelu
head:
  unet:
    down_dims: [256, 512, 1024]
    kernel_size: 5
    n_groups: 8
    diffusion_step_embed_dim: 128
    blocks_per_level: 2
    mid_blocks: 2
    film_scale: true
  diffusion:
    num_train_timesteps: 100
    beta_start: 0.0001
    beta_end: 0.02
    beta_schedule: squaredcos_cap_v2
    clip_sample: true
    clip_sample_range: 1.0
    prediction_type: epsilon
    sampler: ddim
    num_inference_steps: 16
    ddim_eta: 0.0
    set_alpha_to_one: true
    steps_offset: 0
    timestep_spacing: leading
    variance_type: fixed_small
