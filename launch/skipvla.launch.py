"""Start the skipvla_ros graph on a ROS 2 Jazzy install (the pip-install equivalent is `skipvla run`).

    ros2 launch skipvla_ros skipvla.launch.py                      # config/sim.yaml: the PyBullet stand-in
    ros2 launch skipvla_ros skipvla.launch.py config:=yam.yaml     # the robot profile
    ros2 launch skipvla_ros skipvla.launch.py nodes:=sim_arm,vla   # a subset, in this order

Like `skipvla run`, it starts one process per top-level key of the params file (node name = executable
name) with that file as parameters. Set ROS_AUTOMATIC_DISCOVERY_RANGE and the FastDDS profile
(FASTRTPS_DEFAULT_PROFILES_FILE=$(ros2 pkg prefix skipvla_ros)/share/skipvla_ros/config/fastdds.xml) in
the shell as README.md says.
"""

import os

import yaml
from ament_index_python.packages import get_package_share_directory
from launch import LaunchDescription
from launch.actions import DeclareLaunchArgument, OpaqueFunction
from launch.substitutions import LaunchConfiguration
from launch_ros.actions import Node


def _nodes(context):
    share = get_package_share_directory("skipvla_ros")
    config = LaunchConfiguration("config").perform(context)
    path = config if os.path.isfile(config) else os.path.join(share, "config", config)
    with open(path) as f:
        names = [n.lstrip("/") for n in (yaml.safe_load(f) or {}) if n not in ("/**", "**")]
    wanted = [n for n in LaunchConfiguration("nodes").perform(context).split(",") if n]
    unknown = sorted(set(wanted) - set(names))
    if unknown:   # it would run on its defaults alone (yam_driver's: the real arm on can0)
        raise RuntimeError(f"nodes:={','.join(unknown)} not in {path} (its nodes: {', '.join(names)})")
    return [Node(package="skipvla_ros", executable=name, name=name, parameters=[path], output="screen",
                 emulate_tty=True)
            for name in (wanted or names)]


def generate_launch_description():
    return LaunchDescription([
        DeclareLaunchArgument("config", default_value="sim.yaml", description="params file in config/ or a path"),
        DeclareLaunchArgument("nodes", default_value="", description="comma-separated subset of the file's nodes"),
        OpaqueFunction(function=_nodes),
    ])
