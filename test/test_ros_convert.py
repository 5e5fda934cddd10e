"""icdc_ros.ros: message conversion (rclpy ↔ numpy/geometry), type lookup, QoS, time sync."""
from __future__ import annotations

import numpy as np
import pytest

from icdc_ros.data import bagio
from icdc_ros.geometry.camera import PinholeCamera
from icdc_ros.geometry.poses import make_pose
from icdc_ros.utils import InputError

pytest.importorskip("rclpy")
from rclpy.qos import DurabilityPolicy, ReliabilityPolicy  # noqa: E402
from sensor_msgs.msg import CameraInfo, Image  # noqa: E402

from icdc_ros.ros import convert  # noqa: E402
from icdc_ros.ros.qos import qos_for  # noqa: E402
from icdc_ros.data.sync import TimeSynchronizer  # noqa: E402
from icdc_ros.ros.types import msg_class, msgtype_of  # noqa: E402

STAMP = 1_700_000_123_456_789_012
pytestmark = pytest.mark.timeout(60, method="thread")


@pytest.mark.parametrize("array,encoding", [
    (np.arange(200 * 100, dtype=np.uint32).reshape(100, 200).astype(np.uint8), "mono8"),
    ((np.arange(40 * 30 * 3) % 251).astype(np.uint8).reshape(30, 40, 3), "rgb8"),
    (np.where(np.arange(84).reshape(7, 12) % 5 == 0, np.nan, np.arange(84.0).reshape(7, 12) / 7).astype(np.float32),
     "32FC1"),
])
def test_image_round_trip(array, encoding):
    msg = convert.image_to_ros(array, STAMP, "A_cam0")
    assert isinstance(msg, Image) and msg.header.frame_id == "A_cam0" and msg.encoding == encoding
    assert convert.header_stamp_ns(msg.header) == STAMP
    back = convert.image_from_ros(msg)
    assert back.dtype == array.dtype
    np.testing.assert_array_equal(back, array)  # NaN positions compare equal too
    # rclpy's CDR bytes decode with rosbags to the same image (alignment padding bytes may differ)
    np.testing.assert_array_equal(bagio.image_from_msg(bagio.deserialize(convert.to_cdr(msg), bagio.IMAGE)), array)
    assert len(convert.to_cdr(msg)) == len(bagio.serialize(bagio.image_msg(array, STAMP, "A_cam0"), bagio.IMAGE))


def test_depth_image_is_32fc1():
    msg = convert.image_to_ros(np.full((4, 5), 2.5, np.float32), STAMP, "A_cam0")
    assert msg.encoding == "32FC1" and msg.step == 20


def test_camera_info_round_trip_with_baseline():
    cam = PinholeCamera(640, 480, 500.0, 501.0, 319.5, 239.5)
    msg = convert.camera_info_to_ros(cam, STAMP, "A_cam1", baseline_m=0.3)
    assert isinstance(msg, CameraInfo)
    np.testing.assert_allclose(np.asarray(msg.k).reshape(3, 3), cam.K)
    assert msg.p[3] == pytest.approx(-500.0 * 0.3)
    assert convert.camera_from_ros(msg) == cam and convert.baseline_from_ros(msg) == pytest.approx(0.3)


def test_pose_and_pose_with_covariance():
    a = 0.7
    T = make_pose(np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]]), [1.0, -2.0, 3.5])
    msg = convert.pose_to_ros(T, STAMP)
    assert msg.header.frame_id == "map" and convert.header_stamp_ns(msg.header) == STAMP
    np.testing.assert_allclose(convert.pose_from_ros(msg), T, atol=1e-12)
    cov = np.diag([0.01, 0.02, 0.03, 0.001, 0.002, 0.003]) + 1e-4
    msg = convert.pose_cov_to_ros(T, cov, STAMP)
    assert msgtype_of(msg) == convert.POSE_COV
    T2, cov2 = convert.pose_cov_from_ros(msg)
    np.testing.assert_allclose(T2, T, atol=1e-12)
    np.testing.assert_array_equal(cov2, cov)
    # rclpy → rosbags (e.g. to write a bag) keeps the values
    np.testing.assert_allclose(bagio.pose_from_msg(convert.to_bagio(convert.pose_to_ros(T, STAMP))), T, atol=1e-12)


def test_stamps():
    t = convert.stamp_to_ros(STAMP)
    assert (t.sec, t.nanosec) == (1_700_000_123, 456_789_012) and convert.stamp_from_ros(t) == STAMP


def test_types_and_qos():
    assert msg_class("sensor_msgs/msg/Image") is Image and msg_class("sensor_msgs/Image") is Image
    assert msgtype_of(Image) == "sensor_msgs/msg/Image"
    with pytest.raises(InputError, match="not installed"):
        msg_class("no_such_pkg/msg/Thing")
    with pytest.raises(InputError, match="pkg/msg/Name"):
        msg_class("Image")
    q = qos_for("reliable", depth=7)
    assert q.reliability == ReliabilityPolicy.RELIABLE and q.depth == 7 and q.durability == DurabilityPolicy.VOLATILE
    q = qos_for("sensor_data", latched=True)
    assert q.durability == DurabilityPolicy.TRANSIENT_LOCAL and q.depth == 1 and q.reliability == ReliabilityPolicy.RELIABLE
    assert qos_for("sensor_data").reliability == ReliabilityPolicy.BEST_EFFORT
    with pytest.raises(InputError):
        qos_for("fast")


def test_exact_sync_groups_by_stamp():
    out = []
    sync = TimeSynchronizer(["image", "info", "pose"], lambda s, m: out.append((s, m)))
    sync.add("image", 10, "i10")
    sync.add("image", 20, "i20")
    sync.add("info", 20, "c20")
    assert not out
    assert sync.add("pose", 20, "p20")
    assert out == [(20, {"image": "i20", "info": "c20", "pose": "p20"})]
    sync.add("info", 10, "c10")  # older than the emitted set: never completes
    sync.add("pose", 10, "p10")
    assert len(out) == 1
    for k in ("pose", "info", "image"):  # arrival order does not matter
        sync.add(k, 30, k + "30")
    assert out[-1] == (30, {"image": "image30", "info": "info30", "pose": "pose30"}) and sync.emitted == 2
    assert sync.dropped >= 1  # i10 was dropped when 20 was emitted


def test_approximate_sync_and_queue_bound():
    out = []
    sync = TimeSynchronizer(["a", "b"], lambda s, m: out.append((s, m)), slop_ns=5, queue_size=3)
    sync.add("a", 100, "a100")
    sync.add("b", 110, "b110")  # 10 apart > slop
    assert not out
    sync.add("a", 108, "a108")
    assert out == [(108, {"a": "a108", "b": "b110"})]
    for t in range(200, 260, 10):
        sync.add("a", t, t)
    assert len(sync._queues["a"]) == 3  # bounded
    with pytest.raises(ValueError):
        TimeSynchronizer(["x", "x"], print)
