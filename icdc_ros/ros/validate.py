"""The one validation layer for the messages nodes subscribe (images, camera_info, poses, stamps).

Every check takes an rclpy (or rosbags) message and returns None for a good message, else a
``Fault(kind, reason)``: ``kind`` is the counter the node's ``Diagnostics.fault`` raises and
``reason`` the log line. A node drops a message that fails a check (it publishes nothing for it)
and goes on with the next one. The checks only read fields, so a good message is processed exactly
as it was without them.

Kinds (the keys of the ``fault_<kind>`` values on /diagnostics):

- ``image_empty``: no pixels or no data; ``image_size``: data length, step, width and height disagree;
  ``image_encoding``: an encoding the consumer does not read (a camera image in 32FC1, depth not 32FC1);
- ``pose_not_finite``: NaN/inf position or quaternion; ``pose_not_unit``: quaternion norm off 1 by more
  than ``QUAT_TOL``;
- ``camera_info_invalid``: K not finite, zero/negative focal lengths, zero size, principal point outside
  the image; ``camera_info_mismatch``: camera_info size differs from its image's;
- ``stamp_repeated`` / ``stamp_out_of_order``: a stream's stamp equal to / older than its previous one
  (``StampOrder``, one state per stream).
"""
from __future__ import annotations

import math
from typing import Hashable, NamedTuple

from icdc_ros.data import bagio

QUAT_TOL = 1e-3  # |q| - 1; poses written with 9 decimals are within 1e-8
DEPTH_ENCODINGS = ("32FC1",)
CAMERA_ENCODINGS = ("mono8", "rgb8", "bgr8", "mono16", "16UC1")
_BYTES = {"mono8": 1, "rgb8": 3, "bgr8": 3, "32FC1": 4, "mono16": 2, "16UC1": 2}


class Fault(NamedTuple):
    kind: str
    reason: str


def _stamp(msg) -> int:
    return bagio.stamp_ns_of(msg.header)


def check_image(msg, encodings: tuple[str, ...] = CAMERA_ENCODINGS, what: str = "image") -> Fault | None:
    """A sensor_msgs/Image whose pixels can be read: ``encoding`` in ``encodings``, ``step`` ≥ one row,
    ``len(data) == step * height``."""
    h, w, step, n = int(msg.height), int(msg.width), int(msg.step), len(msg.data)
    at = f"{what} at {_stamp(msg)}"
    if n == 0 or h == 0 or w == 0:
        return Fault("image_empty", f"{at}: empty ({w}x{h}, {n} bytes)")
    if msg.encoding not in encodings:
        return Fault("image_encoding", f"{at}: encoding {msg.encoding!r}, expected one of {', '.join(encodings)}")
    row = w * _BYTES[msg.encoding]
    if step < row or n != step * h:
        return Fault("image_size", f"{at}: {w}x{h} {msg.encoding} needs step >= {row} and step*height bytes; "
                                   f"got step {step}, {n} bytes")
    return None


def check_camera_info(msg, width: int | None = None, height: int | None = None) -> Fault | None:
    """A usable sensor_msgs/CameraInfo: finite K with positive focal lengths, a non-zero size with the
    principal point inside; with ``width``/``height`` (its image's), the same size."""
    at = f"camera_info at {_stamp(msg)}"
    k = [float(v) for v in msg.k]
    w, h = int(msg.width), int(msg.height)
    if len(k) != 9 or not all(math.isfinite(v) for v in k):
        return Fault("camera_info_invalid", f"{at}: K is not finite: {k}")
    fx, cx, fy, cy = k[0], k[2], k[4], k[5]
    if w <= 0 or h <= 0 or fx <= 0 or fy <= 0 or not (0 <= cx <= w and 0 <= cy <= h):
        return Fault("camera_info_invalid", f"{at}: size {w}x{h}, fx {fx} fy {fy} cx {cx} cy {cy} "
                                            "(need positive focal lengths, principal point inside the image)")
    if width is not None and height is not None and (w, h) != (int(width), int(height)):
        return Fault("camera_info_mismatch", f"{at}: camera_info is {w}x{h}, its image {int(width)}x{int(height)}")
    return None


def check_pose(msg) -> Fault | None:
    """A geometry_msgs/PoseStamped (or PoseWithCovarianceStamped) with a finite position and a unit
    quaternion."""
    pose = msg.pose.pose if hasattr(msg.pose, "pose") else msg.pose
    p, o = pose.position, pose.orientation
    vals = [float(v) for v in (p.x, p.y, p.z, o.x, o.y, o.z, o.w)]
    at = f"pose at {_stamp(msg)}"
    if not all(math.isfinite(v) for v in vals):
        return Fault("pose_not_finite", f"{at}: not finite: position {vals[:3]}, quaternion {vals[3:]}")
    norm = math.sqrt(sum(v * v for v in vals[3:]))
    if abs(norm - 1.0) > QUAT_TOL:
        return Fault("pose_not_unit", f"{at}: quaternion norm {norm:.6f} (not a rotation)")
    return None


class StampOrder:
    """Per-stream stamp order: ``check(stream, stamp_ns)`` is a Fault when the stamp repeats or goes
    back in time on that stream (the stream's last good stamp stays); None records the stamp. One
    entry per stream (bounded by the subscriptions)."""

    def __init__(self) -> None:
        self.last: dict[Hashable, int] = {}

    def check(self, stream: Hashable, stamp_ns: int) -> Fault | None:
        last = self.last.get(stream)
        if last is not None and stamp_ns <= last:
            kind = "stamp_repeated" if stamp_ns == last else "stamp_out_of_order"
            return Fault(kind, f"{stream}: stamp {stamp_ns} {'repeats' if stamp_ns == last else 'is older than'} "
                               f"the previous {last}")
        self.last[stream] = int(stamp_ns)
        return None

    def reset(self) -> None:
        self.last.clear()
