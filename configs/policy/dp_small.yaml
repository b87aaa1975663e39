# DP sized for 2 CPU cores (baselines §4 DP-smoke): 84x84 -> 76x76 crops, same encoder, UNet 64-128-256, dsed 64.
type: dp
embodiment: s1
chunk_size: 16
n_action_steps: 8
n_obs_steps: 2
normalization: min_max_11
normalization_quantiles: [0.0, 100.0]
image_augmentation: false
observation:
  views: [head, left_wrist, right_wrist, torso]
  image_size: [84, 84]
  pointcloud: null
  depth_camera: head
  voxel_colors: false
  use_voxels: false
  num_points: null
  point_sampling: fps
optimizer:
  lr: 0.0001
  betas: [0.95, 0.999]
  weight_decay: 1.0e-06
  warmup_steps: 500
  schedule: cosine
  grad_clip_norm: null
  min_lr_ratio: 0.0
crop_shape: [76, 76]
pooling: spatial_softmax
num_keypoints: 32
image_feature_dim: 64
share_image_encoder: false
unet:
  down_dims: [64, 128, 256]
  kernel_size: 5
  n_groups: 8
  diffusion_step_embed_dim: 64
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
