policy:
  type: dp
  embodiment:
    name: s1
    components:
    - name: chassis
      kind: se2_delta
      low: null
      high: null
      limit: null
    - name: torso
      kind: pose
      low: null
      high: null
      limit: null
    - name: left_arm
      kind: pose
      low: null
      high: null
      limit: null
    - name: left_gripper
      kind: scalar
      low: 0.0
      high: 1.0
      limit: null
    - name: right_arm
      kind: pose
      low: null
      high: null
      limit: null
    - name: right_gripper
      kind: scalar
      low: 0.0
      high: 1.0
      limit: null
    - name: head
      kind: pose
      low: null
      high: null
      limit: null
    cameras:
    - name: head
      width: 1280
      height: 720
      fx: 748.029
      fy: 747.688
      cx: 633.376
      cy: 355.198
      has_depth: true
    - name: left_wrist
      width: 640
      height: 360
      fx: 0.0
      fy: 0.0
      cx: 0.0
      cy: 0.0
      has_depth: false
    - name: right_wrist
      width: 640
      height: 360
      fx: 0.0
      fy: 0.0
      cx: 0.0
      cy: 0.0
      has_depth: false
    - name: torso
      width: 1280
      height: 720
      fx: 0.0
      fy: 0.0
      cx: 0.0
      cy: 0.0
      has_depth: false
    depth_camera: head
  chunk_size: 16
  n_action_steps: 8
  n_obs_steps: 2
  rotation: rot6d
  normalization: min_max_11
  normalization_quantiles:
  - 0.0
  - 100.0
  image_augmentation: false
  observation:
    views:
    - head
    - left_wrist
    - right_wrist
    - torso
    image_size:
    - 84
    - 84
    pointcloud: null
    depth_camera: head
    voxel_colors: false
    use_voxels: false
    num_points: null
    point_sampling: fps
    render_size: null
  optimizer:
    lr: 0.0001
    betas:
    - 0.95
    - 0.999
    weight_decay: 1.0e-06
    warmup_steps: 500
    schedule: cosine
    grad_clip_norm: null
    min_lr_ratio: 0.0
  action_positions: absolute
  crop_shape:
  - 76
  - 76
  pooling: spatial_softmax
  num_keypoints: 32
  image_feature_dim: 64
  share_image_encoder: false
  unet:
    down_dims:
    - 64
    - 128
    - 256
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
dataset:
  cache_dir: /work/cmp/out/PickAndPlace/cache-aa3fcd9c2b
  val_fraction: 0.1
  val_episodes: null
  max_episodes: null
  image_augmentation:
    enabled: true
    perspective: 0.2
    perspective_p: 0.5
    crop_scale:
    - 0.6
    - 1.0
    crop_ratio: null
    jitter_p: 0.3
    brightness: 0.4
    contrast: 0.4
    saturation: 0.2
    hue: 0.1
  pointcloud_augmentation:
    enabled: false
    translation: 0.05
    yaw_degrees: 10.0
    poses: null
  stats_range_floor: 0.001
  label_only_tail: 8
  drop_tail: 0
output_dir: /work/cmp/out/PickAndPlace
run_name: dp-small
seed: 0
steps: 1996
batch_size: 16
num_workers: 1
optimizer: null
ema:
  enabled: true
  decay: 0.9999
  power: 0.75
mixed_precision: auto
device: auto
log_freq: 20
save_freq: 399
val_freq: 399
val_batches: 5
keep_last: 3
find_unused_parameters: false
stop_at_step: null
init_from: null
init_from_new_channels: false
init_from_fresh: []
progress: true
