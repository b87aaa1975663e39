# Diffusion Policy (CNN) for the S1 as the baseline notes adapt it: 4 views 180x320 -> random crop 162x288,
# ResNet-18 (GroupNorm) + spatial softmax per view, UNet 256-512-1024 (71 M), eps, DDIM 16, To/Tp/Ta 2/16/8.
# Train with ema.enabled=true ema.decay=0.9999 and dataset.image_augmentation.enabled=false (DP: crop only).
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
  image_size: [180, 320]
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
crop_shape: [162, 288]
pooling: spatial_softmax
num_keypoints: 32
image_feature_dim: 64
share_image_encoder: false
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
