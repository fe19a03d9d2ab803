# The robot profile: the graph on the physical I2RT YAM (CAN) with a RealSense workspace camera and the
# wrist camera (ROS 2 params file, as config/sim.yaml). Top-level keys are node names, which are also the
# executable names: `skipvla run yam.yaml` and `ros2 launch skipvla_ros skipvla.launch.py
# params_file:=<this file>` start each. Every parameter is documented in its node's params dataclass
# (`ros2 param describe <node> <name>`). The RealSense driver itself (realsense2_camera) is started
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
    hold_before_close_s: 0.5
    rate_warn_below: 0.9
    jitter_warn_ms: 5.0
