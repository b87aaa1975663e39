# DP3 sized for 2 CPU cores (baselines §4 DP3-smoke): 512 FPS points, Simple-DP3 UNet 128-256-384 (1 block/level).
type: dp3
embodiment: s1
chunk_size: 16
n_action_steps: 8
n_obs_steps: 2
normalization: min_max_11
normalization_quantiles: [0.0, 100.0]
image_augmentation: true
observation:
  views: []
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
  use_voxels: false
  num_points: 512
  point_sampling: fps
optimizer:
  lr: 0.0001
  betas: [0.95, 0.999]
  weight_decay: 1.0e-06
  warmup_steps: 500
  schedule: cosine
  grad_clip_norm: null
  min_lr_ratio: 0.0
point_normalization: crop_box
point_channels: [64, 128, 256]
encoder_dim: 64
state_hidden: 64
state_dim_out: 64
unet:
  down_dims: [128, 256, 384]
  kernel_size: 5
  n_groups: 8
  diffusion_step_embed_dim: 128
  blocks_per_level: 1
  mid_blocks: 1
  film_scale: true
diffusion:
  num_train_timesteps: 100
  beta_start: 0.0001
  beta_end: 0.02
  beta_schedule: squaredcos_cap_v2
  clip_sample: true
  clip_sample_range: 1.0
  prediction_type: sample
  sampler: ddim
  num_inference_steps: 10
  ddim_eta: 0.0
  set_alpha_to_one: true
  steps_offset: 0
  timestep_spacing: leading
  variance_type: fixed_small
