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

planner:
  ros__parameters:
    # The trained target scorer (skipvla train-scorer): the one `make demo` builds (its cache's v2: assets.py
    # DEMO_VERSION), trained on the tokens of the demo's tiny SmolVLA below.
    scorer_path: ~/.cache/skipvla_ros/demo/v2/scorer
    clearance: 0.08             # hover TCP height above the target's top face [m] (a realistic pre-grasp)
    box_margin: 0.017
    table_margin: 0.017
    check_resolution: 0.06      # margins >= check_resolution / 4 + 0.002 (the planning hulls)
    planning_time: 0.25         # RRTConnect's limit [s]: at 0.05 it timed out in 1 of 20 e2e plans on 2 loaded cores
    # The stand-in arm's full joint limits (config/yam.yaml starts the real arm at half of them).
    velocity_scale: 1.0
    acceleration_scale: 1.0
    sample_period: 0.02

arbiter:
  ros__parameters:
    mode: skipvla               # skipvla | vla_only | height
    eps_d: 0.02
    control_rate_hz: 30.0
    n_action_steps: 25
    timeout_s: 90.0
    height_source: sim_objects  # the ablation reads the stand-in's object heights
    # The stand-in publishes /joint_states from a Python physics thread: on a loaded 2-core machine its gaps
    # pass 100 ms (93 ms measured here, 256 ms in a CI run, real-time factor 0.3-0.9), which is no dead driver.
    # The robot profile keeps 0.1 s.
    joint_state_timeout_s: 0.5

vla:
  ros__parameters:
    # The sim STAND-IN for a VLA: scripted expert actions charged an emulated pi0.5-class latency, VL tokens
    # from a real lerobot checkpoint: the demo's tiny SmolVLA (512 px, random weights), built by `make demo`, whose
    # tokens the scorer above was trained on (another checkpoint's tokens would not fit it).
    # A real policy instead: backend: lerobot, policy_path: <checkpoint folder> (README: the VLA node).
    backend: scripted
    feature_policy_path: ~/.cache/skipvla_ros/demo/v2/tiny_smolvla/policy
    latency_s: 0.25
    features_latency_frac: 0.6
    control_rate_hz: 30.0
    chunk_size: 50
    torch_threads: 1

recorder:
  ros__parameters:
    # Every episode: ep<number>_<time>/ with an MCAP rosbag2 and summary.json (README: The nodes, recorder).
    output_dir: ~/.cache/skipvla_ros/episodes
    downsampled_topics: ["/joint_states=20", "/skipvla/obs/workspace/rgb=1", "/skipvla/obs/wrist/rgb=1"]
    flush_period_s: 1.0
