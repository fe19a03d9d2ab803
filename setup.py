from glob import glob

from setuptools import find_packages, setup

PACKAGE = "skipvla_ros"

# One entry per node: `ros2 run skipvla_ros <name>` on a ROS install, `<name>` on a pip install.
NODES = {
    "sim_arm": "skipvla_ros.nodes.sim_arm:main",
    "camera_bridge": "skipvla_ros.nodes.camera_bridge:main",
    "box_detector": "skipvla_ros.nodes.box_detector:main",
    "yam_driver": "skipvla_ros.nodes.yam_driver:main",
    "vla": "skipvla_ros.nodes.vla:main",
    "arbiter": "skipvla_ros.nodes.arbiter:main",
    "planner": "skipvla_ros.nodes.planner:main",
    "recorder": "skipvla_ros.nodes.recorder:main",
}

setup(
    name=PACKAGE,
    version="0.1.0",
    packages=find_packages(exclude=["test", "test.*"]),
    data_files=[
        ("share/ament_index/resource_index/packages", [f"resource/{PACKAGE}"]),
        (f"share/{PACKAGE}", ["package.xml"]),
        (f"share/{PACKAGE}/config", glob("config/*.yaml") + glob("config/*.xml")),
        (f"share/{PACKAGE}/launch", glob("launch/*.py")),
    ],
    install_requires=["setuptools"],
    zip_safe=False,
    maintainer="skipvla_ros developers",
    description="SkipVLA for ROS 2: classical planning for free-space transit, a VLA for contact-rich skills.",
    license="MIT",
    entry_points={
        "console_scripts": [f"{name} = {target}" for name, target in NODES.items()]
        + ["skipvla = skipvla_ros.cli:main"],
    },
)
