"""live_view alone, with config/live_view.yaml:

    ros2 launch icdc_ros live_view.launch.py [namespace:=/robot] [use_sim_time:=true] [qos_profile:=reliable]

Remaps and other parameters: ``ros2 run icdc_ros live_view --ros-args --params-file ... -r FROM:=TO -p NAME:=VALUE``.
"""
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))  # icdc_launch.py beside this file
from icdc_launch import node_description  # noqa: E402


def generate_launch_description():
    return node_description("live_view")
