# dspv2 import lerobot --config: a Galaxea R1 whole-body recording (the BRS / WB-VIMA robot) with
# end-effector poses in the base frame (x, y, z, qx, qy, qz, qw), LeKiwi-style base velocities
# (x.vel, y.vel, theta.vel in the body frame), 0..100 grippers (100 = open) and head + wrist cameras
# with no depth and no calibration (equals --preset r1). Rename the features to your dataset's.
embodiment: r1
state:
  chassis:
    feature: observation.state
    names: [x.vel, y.vel, theta.vel]
    chassis: body_velocity
  torso:
    feature: observation.state
    names: [torso_ee.x, torso_ee.y, torso_ee.z, torso_ee.qx, torso_ee.qy, torso_ee.qz, torso_ee.qw]
  left_arm:
    feature: observation.state
    names: [left_ee.x, left_ee.y, left_ee.z, left_ee.qx, left_ee.qy, left_ee.qz, left_ee.qw]
  left_gripper:
    feature: observation.state
    names: [left_gripper.pos]
    raw_open: 100.0
  right_arm:
    feature: observation.state
    names: [right_ee.x, right_ee.y, right_ee.z, right_ee.qx, right_ee.qy, right_ee.qz, right_ee.qw]
  right_gripper:
    feature: observation.state
    names: [right_gripper.pos]
    raw_open: 100.0
action:
  chassis:
    feature: action
    names: [x.vel, y.vel, theta.vel]
    chassis: body_velocity
  torso:
    feature: action
    names: [torso_ee.x, torso_ee.y, torso_ee.z, torso_ee.qx, torso_ee.qy, torso_ee.qz, torso_ee.qw]
  left_arm:
    feature: action
    names: [left_ee.x, left_ee.y, left_ee.z, left_ee.qx, left_ee.qy, left_ee.qz, left_ee.qw]
  left_gripper:
    feature: action
    names: [left_gripper.pos]
    raw_open: 100.0
  right_arm:
    feature: action
    names: [right_ee.x, right_ee.y, right_ee.z, right_ee.qx, right_ee.qy, right_ee.qz, right_ee.qw]
  right_gripper:
    feature: action
    names: [right_gripper.pos]
    raw_open: 100.0
chassis_world: null
cameras:
  head: {rgb: observation.images.head_rgb}
  left_wrist: {rgb: observation.images.left_wrist_rgb}
  right_wrist: {rgb: observation.images.right_wrist_rgb}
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
