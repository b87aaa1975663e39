# dspv2 import lerobot --config: the layout `dspv2 export lerobot` writes for the s1 embodiment
# (equals the built-in default, --preset s1). Field reference: docs/lerobot.md
embodiment: s1
state:
  chassis:
    feature: observation.state
    names: [chassis.dx, chassis.dy, chassis.dyaw]
  torso:
    feature: observation.state
    names: [torso.x, torso.y, torso.z, torso.qx, torso.qy, torso.qz, torso.qw]
  left_arm:
    feature: observation.state
    names: [left_arm.x, left_arm.y, left_arm.z, left_arm.qx, left_arm.qy, left_arm.qz, left_arm.qw]
  left_gripper:
    feature: observation.state
    names: [left_gripper.pos]
  right_arm:
    feature: observation.state
    names: [right_arm.x, right_arm.y, right_arm.z, right_arm.qx, right_arm.qy, right_arm.qz, right_arm.qw]
  right_gripper:
    feature: observation.state
    names: [right_gripper.pos]
  head:
    feature: observation.state
    names: [head.x, head.y, head.z, head.qx, head.qy, head.qz, head.qw]
action:
  chassis:
    feature: action
    names: [chassis.dx, chassis.dy, chassis.dyaw]
  torso:
    feature: action
    names: [torso.x, torso.y, torso.z, torso.qx, torso.qy, torso.qz, torso.qw]
  left_arm:
    feature: action
    names: [left_arm.x, left_arm.y, left_arm.z, left_arm.qx, left_arm.qy, left_arm.qz, left_arm.qw]
  left_gripper:
    feature: action
    names: [left_gripper.pos]
  right_arm:
    feature: action
    names: [right_arm.x, right_arm.y, right_arm.z, right_arm.qx, right_arm.qy, right_arm.qz, right_arm.qw]
  right_gripper:
    feature: action
    names: [right_gripper.pos]
  head:
    feature: action
    names: [head.x, head.y, head.z, head.qx, head.qy, head.qz, head.qw]
chassis_world:
  feature: dspv2.chassis_world
  names: [x, y, yaw]
  chassis: world_pose
cameras:
  head: {rgb: observation.images.head, depth: observation.images.head_depth, T_base_cam_feature: dspv2.T_base_cam.head}
  left_wrist: {rgb: observation.images.left_wrist, T_base_cam_feature: dspv2.T_base_cam.left_wrist}
  right_wrist: {rgb: observation.images.right_wrist, T_base_cam_feature: dspv2.T_base_cam.right_wrist}
  torso: {rgb: observation.images.torso, T_base_cam_feature: dspv2.T_base_cam.torso}
missing_cameras: error
extras: {}
dspv2_extras: true
use_dspv2_metadata: true
episodes: null
task: ''
variant: ''
success: true
compression: gzip
compression_level: 1
