# The robot profile: the graph on the physical I2RT YAM (CAN) with a RealSense workspace camera and the
# wrist camera (ROS 2 params file, as config/sim.yaml). Top-level keys are node names, which are also the
# executable names: `skipvla run yam.yaml` and `ros2 launch skipvla_ros skipvla.launch.py config:=yam.yaml`
# start each. Every parameter is documented in its node's params dataclass (`ros2 param describe <node>
# <name>`). The RealSense driver itself (realsense2_camera) is started
# beside the graph, not by it: see README, "On the robot".

yam_driver:
  ros__parameters:
    sim: false
    channel: can0                 # SocketCAN at 1 Mbit/s: `sudo ip link set can0 up type can bitrate 1000000`
    rate_hz: 100.0
    # Off: the planner's transits reach the driver as single trajectories of a few seconds, which a
    # receipt-based timeout shorter than them would cut. Set it (e.g. 0.5) once every sender re-sends
    # within it; a stopped stream then holds within that time instead of finishing its chunk.
    cmd_timeout: 0.0
    velocity_tolerance: 0.02
    start_tolerance: 0.01
    # The planner time-parameterises with the robot model's limits: lower these only together with its.
    arm_velocity_limit: 3.141592653589793
    gripper_velocity_limit: 0.2
    gripper_stroke: 0.0939        # fingertip opening at the SDK's gripper command 1 (linear_4310, fully open)
    # Gripper motor positions (closed, open) [rad] from a calibration; [0, 0]: the SDK calibrates at start-up
    # by driving the gripper to both ends (keep the fingers clear). Its log prints the limits it found.
    gripper_limits: [0.0, 0.0]
    # SCHED_FIFO for the control loop: period jitter p99 0.2-0.3 ms instead of 4.5-5 ms on a loaded 2-core
    # machine (skipvla bench driver). Needs root or an rtprio limit (/etc/security/limits.conf); without
    # either the driver warns and runs at normal priority.
    realtime_priority: 20
    hold_before_close_s: 0.5
    rate_warn_below: 0.9
    jitter_warn_ms: 5.0

# Two realsense2_camera instances beside the graph (README, "On the robot"):
#   ros2 launch realsense2_camera rs_launch.py camera_namespace:=camera camera_name:=camera \
#        serial_no:="'<workspace serial>'" align_depth.enable:=true \
#        rgb_camera.color_profile:=640x480x30 depth_module.depth_profile:=640x480x30
#   ros2 launch realsense2_camera rs_launch.py camera_namespace:=camera camera_name:=wrist \
#        serial_no:="'<wrist serial>'" enable_depth:=false rgb_camera.color_profile:=640x480x30
# (realsense-ros 4.54 and later; older releases call the profiles rgb_camera.profile, depth_module.profile.)
# Colour rgb8, aligned depth 16UC1 millimetres: what camera_bridge takes.
camera_bridge:
  ros__parameters:
    workspace_color_topic: /camera/camera/color/image_raw
    workspace_color_info_topic: /camera/camera/color/camera_info
    workspace_depth_topic: /camera/camera/aligned_depth_to_color/image_raw
    workspace_depth_info_topic: /camera/camera/aligned_depth_to_color/camera_info
    wrist_color_topic: /camera/wrist/color/image_raw
    wrist_color_info_topic: /camera/wrist/color/camera_info
    use_wrist: true
    # Colour and aligned depth of one RealSense share a stamp; the two cameras are not synchronised, and
    # at 30 fps the nearest wrist frame is at most 17 ms from a workspace frame.
    max_skew_s: 0.02

box_detector:
  ros__parameters:
    mask_source: fastsam
    fastsam_weights: "~/.cache/skipvla_ros/weights/FastSAM-s.pt"   # put the file there: nothing is downloaded
    fastsam_device: cpu           # cuda on a robot PC with a GPU
    rate_hz: 2.0
    stride: 2                     # 640x480 frames
    # Workspace camera extrinsics T_base_camera_optical (base = the arm's base link, optical = the colour
    # camera's optical frame): the nominal mount, the same as the stand-in's. CALIBRATE on your set-up and
    # replace both (README, "On the robot": hand-eye calibration of the workspace camera).
    camera_translation: [0.58, -0.25, 0.55]
    camera_quaternion: [0.828215, 0.446501, -0.160713, -0.298107]

vla:
  ros__parameters:
    backend: lerobot
    # A lerobot checkpoint folder fine-tuned on YAM demonstrations (lerobot-train writes it as
    # outputs/train/<job>/checkpoints/last/pretrained_model): copy or link it here. An absolute path.
    policy_path: /opt/skipvla/policy/pretrained_model
    device: cuda                  # cpu without a GPU (slow: seconds per chunk)
    control_rate_hz: 30.0

planner:
  ros__parameters:
    # The scorer trained on YOUR demonstrations with YOUR policy's tokens (skipvla record/label or your own
    # LeRobotDataset, then skipvla train-scorer --policy <the vla node's policy_path>): the latent it reads
    # must come from the same checkpoint. An absolute path.
    scorer_path: /opt/skipvla/scorer
    clearance: 0.08               # hover TCP height above the target's top face [m]: a realistic pre-grasp
    # Real boxes are noisier than the stand-in's (depth noise, FastSAM mask edges): a wider margin.
    box_margin: 0.025
    table_height: 0.0             # table top in the base frame [m]: MEASURE on your set-up
    table_margin: 0.02
    check_resolution: 0.06        # margins >= check_resolution / 4 + 0.002 (the planning hulls)
    # An object just let go of is cut out of the points with the gripper: after a release the transit first
    # rises to this TCP height above the surface under it. Your tallest object + 1.5 cm (fingertips) + margin.
    release_clearance: 0.07
    # A first run on hardware: half speed (the planner's transits are then ~0.7x the
    # scripted expert's). Raise both once the trajectories are watched.
    velocity_scale: 0.5
    acceleration_scale: 0.5
    sample_period: 0.02
    torch_threads: 1
    # Each plan waits for the boxes of a camera frame taken after its switch (a detection of the next frame):
    # this must cover a box_detector pass (FastSAM) on this PC. Not measured on the robot.
    boxes_wait_s: 1.0

arbiter:
  ros__parameters:
    mode: skipvla                 # skipvla | vla_only | height
    eps_d: 0.02
    control_rate_hz: 30.0         # the policy's training rate
    n_action_steps: 25
    timeout_s: 90.0               # the paper's real-world single-object timeout
    height_source: boxes          # no ground truth on the robot: the ablation reads the detector's boxes

recorder:
  ros__parameters:
    # Every episode on the robot: ep<number>_<time>/ with an MCAP rosbag2 and summary.json (`skipvla report`
    # tabulates them). To train the scorer on them (`skipvla dataset-from-bags`), keep the whole observation:
    # the workspace rgb, depth and camera_info and the wrist rgb at 5 Hz (README: training the scorer).
    output_dir: ~/.cache/skipvla_ros/episodes
    downsampled_topics: ["/joint_states=20", "/skipvla/obs/workspace/rgb=1", "/skipvla/obs/wrist/rgb=1"]
