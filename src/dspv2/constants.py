"""Batch keys shared by datasets, policies, the simulator and the server.

Observation batches are flat dicts of tensors. A policy declares which keys it consumes.
"""

OBS_IMAGES = "images"  # (B, V, 3, H, W) float in [0, 1] or uint8, views in embodiment order
OBS_STATE = "state"  # (B, D) the embodiment vector at the current step, robot units
OBS_VOXEL_COORDS = "voxel_coords"  # (M, 4) int32 [batch, x, y, z] voxel indices — the sparse "voxels" batch
OBS_VOXEL_FEATS = "voxel_feats"  # (M, C) float32 per-voxel features (xyz in metres)
# (B, 3) float32 the base's planar pose since the episode started: x, y (m), yaw (rad) in the frame of
# its pose at the first frame (wheel odometry reset at the episode start); for policies with
# ``observation.odometry`` (the state's chassis entries are only the last step's motion)
OBS_ODOMETRY = "odometry"
OBS_POINTS = "points"  # (B, N, C) float32 sampled point cloud (xyz [+ rgb]) for DP3 / WB-VIMA
# (B, K, 7) training-only target: the tracked objects' base-frame poses (xyz + quaternion xyzw) of
# the observed frame, from simulated episodes' ``extras/object_pose_<name>`` (see models/object_head.py)
OBS_OBJECT_POSES = "object_poses"
ACTION = "action"  # (B, T, D) target chunk, robot units
ACTION_IS_PAD = "action_is_pad"  # (B, T) bool, True where the chunk runs past the episode end

# file names inside a pretrained folder (see dspv2.training.checkpoint)
CONFIG_NAME = "config.json"
WEIGHTS_NAME = "model.safetensors"
NORMALIZATION_NAME = "normalization.json"

# The simulated cameras' model, stored with every simulated episode (episode metadata ``camera_model``)
# and every cache entry built from one. v2: the real sensors' 16:9 aspect ratio and fields of view and
# the torso camera looking over the forearms; v1 (no entry) were square images. Preprocessing and
# training refuse simulated data recorded with another camera model.
SIM_CAMERA_MODEL = "s1-16x9-v2"
