"""The online graph, each node with its config/ YAML:

    ros2 launch icdc_ros icdc_graph.launch.py [namespace:=/robot] [qos_profile:=sensor_data]
        [query_trajectory:=query] [use_sim_time:=true]

Edit the YAMLs (bags, nerf_dir, map_dir, ...) or pass a copy. The in-process path, with every frame
counted, is launch_scripts/pipeline.py.
"""
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))  # icdc_launch.py beside this file
from icdc_launch import graph_description  # noqa: E402


def generate_launch_description():
    return graph_description()
