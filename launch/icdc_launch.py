"""Shared pieces of the icdc_ros launch files (not a launch file itself): one ``launch_ros`` Node action
per node with its ``config/<node>.yaml``, and the launch arguments every file takes.

The YAMLs are found next to this file (``../config``), which holds in the source tree and in the
colcon install (``share/icdc_ros/launch`` and ``share/icdc_ros/config``).
"""
from __future__ import annotations

from pathlib import Path

from launch import LaunchDescription
from launch.actions import DeclareLaunchArgument
from launch.substitutions import LaunchConfiguration
from launch_ros.actions import Node

PACKAGE = "icdc_ros"
CONFIG = Path(__file__).resolve().parent.parent / "config"
NODES = ("bag_player", "depth_renderer", "correspondence_generator", "extractor_trainer", "localizer")
# nodes that subscribe sensor streams (images, depth, camera_info, poses) and so take qos_profile
STREAM_NODES = ("depth_renderer", "correspondence_generator", "localizer", "live_view")


def params_file(node: str) -> Path:
    """The shipped parameter YAML of ``node`` (``/**:`` keys: it applies under any namespace)."""
    return CONFIG / f"{node}.yaml"


def common_arguments(qos_default: str) -> list:
    """Launch arguments: ``namespace`` (every node's), ``use_sim_time`` (follow the player's /clock),
    ``qos_profile`` of the sensor-stream subscriptions."""
    return [
        DeclareLaunchArgument("namespace", default_value="", description="namespace of the nodes (e.g. /robot)"),
        DeclareLaunchArgument("use_sim_time", default_value="false", description="follow /clock (bag replay time)"),
        DeclareLaunchArgument("qos_profile", default_value=qos_default,
                              description="sensor-stream subscriptions: sensor_data (best effort) | reliable"),
    ]


def node_action(node: str, overrides: dict | None = None) -> Node:
    """The Node action of ``node``: its YAML, then the launch arguments, then ``overrides``."""
    params = {"use_sim_time": LaunchConfiguration("use_sim_time")}
    if node in STREAM_NODES:
        params["qos_profile"] = LaunchConfiguration("qos_profile")
    params.update(overrides or {})
    return Node(package=PACKAGE, executable=node, name=node, namespace=LaunchConfiguration("namespace"),
                parameters=[str(params_file(node)), params], output="screen", emulate_tty=True)


def node_description(node: str, qos_default: str = "sensor_data") -> LaunchDescription:
    """One node alone, with its YAML (the shipped best-effort default for sensor streams)."""
    return LaunchDescription([*common_arguments(qos_default), node_action(node)])


def graph_description() -> LaunchDescription:
    """The online graph: player → depth_renderer → correspondence_generator → extractor_trainer, and the
    localizer on the query trajectory (``query_trajectory``, topics ``<query>/camera/...``), reliable by
    default as the main job (every replayed frame counted)."""
    query = DeclareLaunchArgument("query_trajectory", default_value="query",
                                  description="the localizer's trajectory: topics <query_trajectory>/camera/...")
    nodes = [node_action(n, {"trajectory": LaunchConfiguration("query_trajectory")} if n == "localizer" else None)
             for n in NODES]
    return LaunchDescription([*common_arguments("reliable"), query, *nodes])
