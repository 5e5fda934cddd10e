"""QoS per topic kind (docs/design.md §4).

- sensor streams a node subscribes (images, rendered depth, camera_info, poses): ``sensor_data`` =
  best-effort keep-last by default, which matches best-effort drivers and reliable publishers alike
  (a reliable subscription never matches a best-effort publisher); ``qos_profile: reliable`` where
  every message must arrive (the main job, launch scripts, node-vs-twin tests);
- what the nodes publish (replay, rendered depth, correspondences, poses, /diagnostics, /clock):
  reliable, keep-last with a bounded depth, volatile — it matches either kind of subscriber; the
  player paces itself so that a reliable subscriber can count every message;
- latched topics (``domain``, ``extractor/checkpoint``): reliable, transient-local, depth 1, under
  either profile, so a late subscriber still gets the last value;
- announcements (``correspondences/pairs``): reliable both ways.
"""
from __future__ import annotations

from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

from icdc_ros.utils import InputError

DEFAULT_DEPTH = 10
PROFILES = ("reliable", "sensor_data")
SUBSCRIBER_DEFAULT = "sensor_data"  # qos_profile of the sensor-stream subscriptions


def reliable_qos(depth: int = DEFAULT_DEPTH) -> QoSProfile:
    """Replay and pipeline topics: reliable, keep-last ``depth``, volatile."""
    return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=int(depth),
                      reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.VOLATILE)


def latched_qos() -> QoSProfile:
    """Latched topics: reliable, transient-local, keep-last 1."""
    return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1,
                      reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.TRANSIENT_LOCAL)


def sensor_data_qos(depth: int = 5) -> QoSProfile:
    """Live-like: best-effort, keep-last ``depth``, volatile (as rclpy's qos_profile_sensor_data)."""
    return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=int(depth),
                      reliability=ReliabilityPolicy.BEST_EFFORT, durability=DurabilityPolicy.VOLATILE)


def qos_for(profile: str = "reliable", latched: bool = False, depth: int = DEFAULT_DEPTH) -> QoSProfile:
    """QoS of a topic: latched topics stay latched under either profile."""
    if profile not in PROFILES:
        raise InputError(f"qos_profile must be one of {PROFILES}, got {profile!r}")
    if latched:
        return latched_qos()
    return reliable_qos(depth) if profile == "reliable" else sensor_data_qos(depth)
