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
    # Workspace camera extrinsics (calibration), base frame: position and the point it looks at.
    workspace_camera_xyz: [0.75, 0.0, 0.65]
    workspace_camera_target: [0.3, 0.0, 0.0]
