policy:
  type: dspv2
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
  n_action_steps: 16
  n_obs_steps: 1
  rotation: rot6d
  normalization: min_max_01
  normalization_quantiles:
  - 0.0
  - 100.0
  image_augmentation: true
  observation:
    views:
    - head
    - left_wrist
    - right_wrist
    - torso
    image_size:
    - 84
    - 84
    pointcloud:
      crop_low:
      - 0.0
      - -1.0
      - -0.2
      crop_high:
      - 3.0
      - 1.0
      - 1.5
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
    odometry: false
  optimizer:
    lr: 0.001
    betas:
    - 0.95
    - 0.999
    weight_decay: 1.0e-06
    warmup_steps: 100
    schedule: cosine
    grad_clip_norm: null
    min_lr_ratio: 0.0
  action_positions: absolute
  dim_model: 128
  vision:
    backbone: conv
    conv_channels:
    - 32
    - 64
    - 128
    pretrained: null
    finetune: full
    num_views: 4
    image_size:
    - 84
    - 84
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
    planes:
    - 16
    - 32
    - 64
    blocks:
    - 1
    - 1
    - 1
    stem_bn_momentum: 0.02
    bn_momentum: 0.1
    max_tokens: 64
    voxel_size: 0.02
    pos_temperature: 10000.0
    pos_offset: 400
    pos_max: 800
    backend: spconv
    token_geometry: false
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
  object_aux:
    names:
    - basket
    weight: 1.0
    yaw_symmetry: 2
    position_scale: 0.5
    as_condition: false
    position_only: []
    visible_only: []
    visible_radius: 0.3
    visible_min_voxels: 10
    detached: []
  action_loss_weights: {}
  vision_backbone: null
dataset:
  cache_dir: /work/qs4/out/cache
  val_fraction: 0.1
  val_episodes: null
  max_episodes: null
  image_augmentation:
    enabled: true
    perspective: 0.2
    perspective_p: 0.0
    crop_scale:
    - 1.0
    - 1.0
    crop_ratio: null
    jitter_p: 0.8
    brightness: 0.7
    contrast: 0.3
    saturation: 0.3
    hue: 0.0
    illuminant_p: 0.5
    illuminant_mode: blackbody
  pointcloud_augmentation:
    enabled: false
    translation: 0.05
    yaw_degrees: 10.0
    poses: null
  stats_range_floor: 0.02
  label_only_tail: 0
  drop_tail: 8
  odometry_noise:
  - 0.0
  - 0.0
output_dir: /work/photo/out
run_name: run
seed: 0
steps: 6000
batch_size: 16
num_workers: 1
optimizer: null
ema:
  enabled: false
  decay: 0.999
  power: 0.75
mixed_precision: auto
device: auto
log_freq: 10
save_freq: 1500
val_freq: 1500
val_batches: 5
keep_last: 3
find_unused_parameters: false
stop_at_step: null
init_from: null
init_from_new_channels: false
init_from_fresh: []
progress: true
