"""skipvla_ros: SkipVLA (a VLA for contact-rich skills, a classical planner for free-space transit) on ROS 2."""
