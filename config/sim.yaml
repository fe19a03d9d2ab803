# The graph on the PyBullet stand-in (ROS 2 params file). Top-level keys are node names, which are also
# the executable names: `skipvla run sim.yaml` and `ros2 launch skipvla_ros skipvla.launch.py` start each.
# Every parameter is documented in its node's params dataclass (`ros2 param describe <node> <name>`).

sim_arm:
  ros__parameters:
    task: single
    colour: red
    seed: 0
    physics_rate_hz: 240.0
    joint_state_rate_hz: 100.0
    camera_rate_hz: 5.0
    workspace_width: 320
    workspace_height: 240
    wrist_width: 160
    wrist_height: 120
    # Workspace camera extrinsics T_base_camera_optical, as a calibration gives them (box_detector reads
    # the same numbers: a test checks they agree).
    workspace_camera_translation: [0.58, -0.25, 0.55]
    workspace_camera_quaternion: [0.828215, 0.446501, -0.160713, -0.298107]
    workspace_fov_deg: 55.0

camera_bridge:
  ros__parameters:
    # sim_arm stamps the three images of a frame alike; a RealSense pair is within a few ms.
    max_skew_s: 0.02

box_detector:
  ros__parameters:
    mask_source: geometric      # the robot profile uses fastsam with a weights file
    rate_hz: 2.0
    stride: 1                   # 320x240 frames: every pixel (2 for 640x480)
    # The same T_base_camera_optical as sim_arm's workspace camera (calibration).
    camera_translation: [0.58, -0.25, 0.55]
    camera_quaternion: [0.828215, 0.446501, -0.160713, -0.298107]
