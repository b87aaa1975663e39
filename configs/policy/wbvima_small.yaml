# WB-VIMA sized for 2 CPU cores (baselines §4 WB-VIMA-smoke): 1024 random points, unchanged trunk and heads.
type: wbvima
embodiment: s1
chunk_size: 8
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
  voxel_colors: true
  use_voxels: false
  num_points: 1024
  point_sampling: random
optimizer:
  lr: 0.0007
  betas: [0.9, 0.999]
  weight_decay: 0.1
  warmup_steps: 1000
  schedule: cosine
  grad_clip_norm: 1.0
  min_lr_ratio: 0.0071428571428571435
parts:
- name: base
  components: [chassis]
- name: torso
  components: [torso, head]
- name: arms
  components: [left_arm, left_gripper, right_arm, right_gripper]
proprio_chassis: false
point_normalization: crop_box
dim_model: 256
num_layers: 2
num_heads: 8
mlp_ratio: 4
dropout: 0.1
max_positions: 512
unet:
  down_dims: [64, 128]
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
loss_reduction: sum_dims
