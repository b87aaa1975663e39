# Import config for the DSPv2 authors' raw Astribot S1 recordings (`dspv2 import astribot`).
# Values from the authors' code (shared/reference/dspv2_reference.md §1); a file given with
# --config is the complete specification (missing keys take the built-in defaults, which equal
# this file; a `cameras:` block lists every camera to import).
embodiment: s1
fps: null                  # null = 1 / median step of /time (Astribot records at 30 fps)
time_unit: auto            # unit of /time: auto | s | ms | us | ns
task: ''                   # e.g. bowling; override per folder: task=bowling
variant: ''
success: true              # teleoperated demonstrations are successes
chassis_joints: [0, 1, 2]  # joints_position_state columns with the chassis world x, y, yaw
parts:                     # our component -> /poses_dict dataset
  torso: astribot_torso
  left_arm: astribot_arm_left
  left_gripper: astribot_gripper_left
  right_arm: astribot_arm_right
  right_gripper: astribot_gripper_right
  head: astribot_head
poses_frame: chassis       # poses_dict parts are chassis-relative (README); `world` converts them
chassis_pose: astribot_chassis
action_source: auto        # command_poses_dict if present, else the next frame's measured poses
gripper:                   # raw -> [0, 1] opening with 1 = open
  raw_open: 0.0            # assumption: Astribot 0 = open, 100 = closed (S1 MJCF actuator sense);
  raw_closed: 100.0        # swap the two if your recordings use the opposite sense
  clip: true
cameras:
  head:                    # Orbbec Femto Bolt RGB-D; the only depth used
    raw_name: head
    intrinsics: [748.029, 747.688, 633.376, 355.198]   # fx, fy, cx, cy at width x height
    width: 1280
    height: 720
    mount: head            # T_base_cam(t) = T_base_head(t) . T_mount_cam
    # T_HEAD_CAM of the authors' dataset/constants.py, rounded to 4 decimals in the reference;
    # the importer re-orthonormalizes the rotation. Replace with the full-precision calibration.
    T_mount_cam:
      - [-0.0135, -0.1932,  0.9811,  0.0649]
      - [-0.0131,  0.9811,  0.1930, -0.2112]
      - [-0.9998, -0.0103, -0.0158, -0.0296]
      - [ 0.0,     0.0,     0.0,     1.0   ]
    depth: true
    resize: null           # e.g. [640, 360] to store smaller frames (intrinsics are scaled)
  # Wrist (RealSense D401, 640x360) and torso (Orbbec Gemini 335) cameras: the authors' code has
  # no intrinsics or mount calibration for them, so they are stored with intrinsics 0 (unknown)
  # and identity T_base_cam flagged extrinsics_known = false. Add intrinsics / mount +
  # T_mount_cam (e.g. mount: left_arm) if you have them.
  left_wrist:
    raw_name: left
  right_wrist:
    raw_name: right
  torso:
    raw_name: torso
missing_cameras: error     # error | skip
rgb_channel_order: rgb     # of decoded raw arrays (compressed frames always decode to RGB)
depth_unit_mm: 1.0         # raw depth is uint16 millimetres
truncate_to_shortest: false
keep_raw_joints: true      # keep joints_position_state as /extras/raw_joints_position_state
compression: gzip          # gzip (portable) | lzf (faster, h5py only) | none
compression_level: 1
