"""rclpy messages ↔ numpy / geometry (docs/design.md §3 conventions).

Decoders are bagio's: they read fields by name, so they work on rclpy messages as on rosbags
ones. Encoders build the rosbags message with bagio's builder and hand its CDR bytes to rclpy —
one builder per message kind in the whole package, and the bytes are exactly what a bag holds.

- images: mono8 / rgb8 (uint8), 32FC1 (float32 z-depth in metres, NaN = invalid), mono16;
- CameraInfo ↔ PinholeCamera (pixel centres at integer coordinates; baseline in P, REP 104);
- PoseStamped ↔ T_w_c (camera-to-world 4×4, frame ``map``); PoseWithCovarianceStamped ↔ (T_w_c, 6×6
  covariance, row-major, order x y z rotX rotY rotZ);
- stamps: int nanoseconds since epoch ↔ builtin_interfaces/Time.
"""
from __future__ import annotations

import numpy as np
from builtin_interfaces.msg import Time
from rclpy.serialization import deserialize_message, serialize_message

from icdc_ros.data import bagio
from icdc_ros.geometry.camera import PinholeCamera
from icdc_ros.ros.types import msg_class, msgtype_of

POSE_COV = "geometry_msgs/msg/PoseWithCovarianceStamped"

# Decoders (shared with bagio; any object with the message's fields).
image_from_ros = bagio.image_from_msg
camera_from_ros = bagio.camera_from_info
baseline_from_ros = bagio.baseline_from_info
pose_from_ros = bagio.pose_from_msg
header_stamp_ns = bagio.stamp_ns_of


def to_ros(rosbags_msg, msgtype: str):
    """rclpy message equal to a rosbags typestore message (through its CDR bytes)."""
    return deserialize_message(bagio.serialize(rosbags_msg, msgtype), msg_class(msgtype))


def to_cdr(msg) -> bytes:
    """CDR bytes of an rclpy message (``Publisher.publish`` accepts them as they are)."""
    return serialize_message(msg)


def to_bagio(msg):
    """rosbags typestore message equal to an rclpy message (e.g. to write it into a bag)."""
    return bagio.deserialize(serialize_message(msg), msgtype_of(msg))


def stamp_to_ros(stamp_ns: int) -> Time:
    return Time(sec=int(stamp_ns // 1_000_000_000), nanosec=int(stamp_ns % 1_000_000_000))


def stamp_from_ros(t) -> int:
    return int(t.sec) * 1_000_000_000 + int(t.nanosec)


def image_to_ros(array: np.ndarray, stamp_ns: int, frame: str):
    """sensor_msgs/Image from H×W uint8 (mono8), H×W×3 uint8 (rgb8), H×W float32 (32FC1)."""
    return to_ros(bagio.image_msg(array, stamp_ns, frame), bagio.IMAGE)


def camera_info_to_ros(cam: PinholeCamera, stamp_ns: int, frame: str, baseline_m: float = 0.0):
    return to_ros(bagio.camera_info_msg(cam, stamp_ns, frame, baseline_m), bagio.CAMERA_INFO)


def pose_to_ros(T_w_c: np.ndarray, stamp_ns: int, frame: str = bagio.WORLD_FRAME):
    return to_ros(bagio.pose_msg(T_w_c, stamp_ns, frame), bagio.POSE_STAMPED)


def pose_cov_to_ros(T_w_c: np.ndarray, covariance: np.ndarray, stamp_ns: int, frame: str = bagio.WORLD_FRAME):
    """PoseWithCovarianceStamped; ``covariance`` is 6×6 (or 36) in x y z rotX rotY rotZ order."""
    cov = np.asarray(covariance, dtype=np.float64).reshape(36)
    stamped = bagio.pose_msg(T_w_c, stamp_ns, frame)
    T = bagio.TYPESTORE.types
    msg = T[POSE_COV](header=stamped.header,
                      pose=T["geometry_msgs/msg/PoseWithCovariance"](pose=stamped.pose, covariance=cov))
    return to_ros(msg, POSE_COV)


def pose_cov_from_ros(msg) -> tuple[np.ndarray, np.ndarray]:
    """(T_w_c 4×4, covariance 6×6) of a PoseWithCovarianceStamped."""
    return bagio.pose_from_msg(msg.pose), np.asarray(msg.pose.covariance, dtype=np.float64).reshape(6, 6)
