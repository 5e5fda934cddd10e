"""bag_player alone, with config/bag_player.yaml:

    ros2 launch icdc_ros bag_player.launch.py [namespace:=/robot] [use_sim_time:=true]

Remaps and other parameters: ``ros2 run icdc_ros bag_player --ros-args --params-file ... -r FROM:=TO -p NAME:=VALUE``.
"""
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))  # icdc_launch.py beside this file
from icdc_launch import node_description  # noqa: E402


def generate_launch_description():
    return node_description("bag_player")
