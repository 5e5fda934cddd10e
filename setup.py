"""icdc_ros: an ament_python package (colcon) that is also a plain pip-installable package."""
from glob import glob

from setuptools import find_packages, setup

PACKAGE = "icdc_ros"

# One executable per ROS 2 node (`ros2 run icdc_ros <node>`); each node module has a main().
NODES = ["bag_player", "correspondence_generator", "depth_renderer", "extractor_trainer", "live_view", "localizer"]

setup(
    name=PACKAGE,
    version="0.1.0",
    packages=find_packages(include=[PACKAGE, f"{PACKAGE}.*"]),
    data_files=[
        ("share/ament_index/resource_index/packages", [f"resource/{PACKAGE}"]),
        (f"share/{PACKAGE}", ["package.xml"]),
        (f"share/{PACKAGE}/config", glob("config/*.yaml")),
        (f"share/{PACKAGE}/launch", glob("launch/*.py")),  # ros2 launch icdc_ros <file>.launch.py (+ icdc_launch.py)
        (f"share/{PACKAGE}/launch_scripts", glob("launch_scripts/*.py")),
    ],
    install_requires=["setuptools"],
    zip_safe=True,
    maintainer="icdc_ros developers",
    maintainer_email="icdc-ros@example.org",
    description="iCDC: implicit cross-domain correspondences for long-term invariant local features (ROS 2)",
    license="Apache-2.0",
    python_requires=">=3.10",
    entry_points={
        "console_scripts": [f"{node} = {PACKAGE}.nodes.{node}:main" for node in NODES]
        + [f"icdc = {PACKAGE}.cli:main"],
    },
)
