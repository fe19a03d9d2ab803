"""Topic names and QoS of the graph: the one place each is written (README's contract table lists them).

No rclpy import at module level: QoS profiles are built on first use.
"""

from __future__ import annotations

from functools import lru_cache

# Driver side (sim_arm or the real arm's driver and a RealSense driver).
JOINT_STATES = "/joint_states"
ARM_COMMAND = "/arm_controller/joint_trajectory"
GRIPPER_COMMAND = "/gripper_controller/joint_trajectory"
WORKSPACE_COLOR = "/camera/workspace/color/image_raw"
WORKSPACE_COLOR_INFO = "/camera/workspace/color/camera_info"
WORKSPACE_DEPTH = "/camera/workspace/depth/image_raw"
WORKSPACE_DEPTH_INFO = "/camera/workspace/depth/camera_info"
WRIST_COLOR = "/camera/wrist/color/image_raw"
WRIST_COLOR_INFO = "/camera/wrist/color/camera_info"
DIAGNOSTICS = "/diagnostics"

# Simulation ground truth, for evaluation only.
SIM_OBJECTS = "/sim/objects"
SIM_TASK_SUCCESS = "/sim/task_success"
SIM_RESET = "/sim/reset"

# Synchronised observation (camera_bridge) and the task instruction (operator).
OBS_WORKSPACE_RGB = "/skipvla/obs/workspace/rgb"
OBS_WORKSPACE_DEPTH = "/skipvla/obs/workspace/depth"          # 32FC1 metres, registered to the rgb
OBS_WORKSPACE_INFO = "/skipvla/obs/workspace/camera_info"
OBS_WRIST_RGB = "/skipvla/obs/wrist/rgb"
TASK = "/skipvla/task"
# The nodes that read the task: a client that publishes one waits until it has matched each of them that runs
# (a fresh publisher's first task reached the VLA node 2 s after the arbiter, whose first plan then failed).
TASK_READERS = ("arbiter", "vla", "planner", "box_detector", "recorder")

# Box detector: MarkerArray of the object boxes (base frame), and requests for the latest at once.
BOXES = "/skipvla/boxes"
BOXES_REQUEST = "/skipvla/boxes/request"

# VLA node: requests (std_msgs/Header, frame_id = request id) and results carrying the same id.
VLA_REQUEST = "/skipvla/vla/request"
VLA_FEATURES_REQUEST = "/skipvla/vla/features_request"
VLA_ACTION_CHUNK = "/skipvla/vla/action_chunk"
VLA_LATENT = "/skipvla/vla/latent"
VLA_STATUS = "/skipvla/vla/status"

# Planner: requests (sensor_msgs/JointState: header.frame_id = request id, the gripper's position its set-point),
# its trajectory (same id) and a status per request.
PLANNER_REQUEST = "/skipvla/planner/request"
PLANNER_TRAJECTORY = "/skipvla/planner/trajectory"
PLANNER_STATUS = "/skipvla/planner/status"
TARGET_POSE = "/skipvla/target_pose"
TARGET_BOX = "/skipvla/target_box"

# Arbiter: the indicator's mode, the episode metrics, episode control, the e-stop.
MODE = "/skipvla/mode"
METRICS = "/skipvla/metrics"
EPISODE_START = "/skipvla/episode/start"
EPISODE_END = "/skipvla/episode/end"
ESTOP = "/skipvla/estop"                 # std_msgs/Bool: true stops; the arbiter: only ESTOP_RESET clears it
ESTOP_RESET = "/skipvla/estop/reset"     # std_srvs/Trigger


@lru_cache(maxsize=None)
def qos(kind: str):
    """QoS by role:

    - ``sensor``: camera images; best effort, keep last 2 (a late frame is worth nothing).
    - ``state``: joint states and command streams; reliable, keep last 10.
    - ``latched``: status that a late subscriber must still get (mode, task success); reliable,
      transient local, keep last 1.
    - ``events``: requests and results; reliable, keep last 10.
    """
    from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

    if kind == "sensor":
        return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=2, reliability=ReliabilityPolicy.BEST_EFFORT,
                          durability=DurabilityPolicy.VOLATILE)
    if kind in ("state", "events"):
        return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=10, reliability=ReliabilityPolicy.RELIABLE,
                          durability=DurabilityPolicy.VOLATILE)
    if kind == "latched":
        return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1, reliability=ReliabilityPolicy.RELIABLE,
                          durability=DurabilityPolicy.TRANSIENT_LOCAL)
    raise ValueError(f"unknown QoS kind {kind!r}")
