"""Bag IO: message builders/decoders round-trip; the writer is atomic; the mcap library reads our bags."""
from __future__ import annotations

import numpy as np
import pytest

from icdc_ros.data import bagio
from icdc_ros.geometry import PinholeCamera, pose_from_tq
from icdc_ros.utils import InputError

CAM = PinholeCamera(64, 32, 40.0, 41.0, 31.5, 15.5)


def test_image_roundtrip_all_encodings():
    rng = np.random.default_rng(1)
    for arr in [rng.integers(0, 255, (32, 64), dtype=np.uint8), rng.integers(0, 255, (32, 64, 3), dtype=np.uint8),
                rng.normal(size=(32, 64)).astype(np.float32), rng.integers(0, 60000, (32, 64), dtype=np.uint16)]:
        msg = bagio.image_msg(arr, 123, "A_cam0")
        back = bagio.image_from_msg(bagio.deserialize(bagio.serialize(msg, bagio.IMAGE), bagio.IMAGE))
        assert back.dtype == arr.dtype
        np.testing.assert_array_equal(back, arr)
    depth = np.full((4, 4), np.nan, np.float32)
    assert np.isnan(bagio.image_from_msg(bagio.image_msg(depth, 0, "f"))).all()
    with pytest.raises(InputError):
        bagio.image_msg(np.zeros((4, 4), np.int64), 0, "f")


def test_camera_info_pose_and_stamps():
    info = bagio.camera_info_msg(CAM, 1_602_143_852_213_626_880, "A_cam1", baseline_m=0.3)
    assert info.header.stamp.sec == 1_602_143_852 and info.header.stamp.nanosec == 213_626_880
    assert bagio.stamp_ns_of(info.header) == 1_602_143_852_213_626_880
    assert bagio.camera_from_info(info) == CAM
    assert bagio.baseline_from_info(info) == pytest.approx(0.3)
    T = pose_from_tq([1.0, -2.0, 3.5], [0.1, 0.2, 0.3, 0.9])
    np.testing.assert_allclose(bagio.pose_from_msg(bagio.pose_msg(T, 5)), T, atol=1e-12)
    assert bagio.frame_identity("BC1", "cam0", 42) == "BC1/cam0/42"
    assert bagio.parse_frame_identity("BC1/cam0/42") == ("BC1", "cam0", 42)
    with pytest.raises(InputError):
        bagio.parse_frame_identity("BC1/42")


def write_small_bag(path, n=5):
    with bagio.BagWriter(path, {"icdc.trajectory": "A", "icdc.domain": '{"weather": "snow"}'}) as w:
        for i in range(n):
            s = 1_000_000_000 + i * 100_000_000
            w.write(bagio.topic("A", "camera/image_raw"), bagio.IMAGE, s,
                    bagio.image_msg(np.full((32, 64), i, np.uint8), s, "A_cam0"))
            w.write(bagio.topic("A", "camera/pose"), bagio.POSE_STAMPED, s,
                    bagio.pose_msg(pose_from_tq([i, 0, 0], [0, 0, 0, 1]), s))
        w.write(bagio.topic("A", "domain"), bagio.STRING, s, bagio.string_msg('{"weather": "snow"}'), latched=True)


def test_writer_reader_and_metadata(tmp_path):
    bag = tmp_path / "A"
    write_small_bag(bag)
    assert sorted(p.name for p in bag.iterdir()) == ["A.mcap", "metadata.yaml"]
    assert [p.name for p in tmp_path.iterdir()] == ["A"]  # no staging left behind
    assert bagio.bag_trajectory(bag) == "A"
    assert bagio.domain_labels(bag) == {"weather": "snow"}
    msgs = list(bagio.iter_bag(bag, topics=["/A/camera/image_raw"]))
    assert [bagio.image_from_msg(m.decode())[0, 0] for m in msgs] == [0, 1, 2, 3, 4]
    assert [m.stamp_ns for m in msgs] == sorted(m.stamp_ns for m in msgs)


def test_mcap_library_reads_the_same_content(tmp_path):
    from mcap_ros2.reader import read_ros2_messages

    bag = tmp_path / "A"
    write_small_bag(bag)
    ours = [(m.topic, m.stamp_ns) for m in bagio.iter_bag(bag)]
    theirs = [(m.channel.topic, m.log_time_ns) for m in read_ros2_messages(str(bag / "A.mcap"))]
    assert sorted(ours) == sorted(theirs)
    poses = [m.ros_msg.pose.position.x for m in read_ros2_messages(str(bag / "A.mcap"), topics=["/A/camera/pose"])]
    assert poses == [0, 1, 2, 3, 4]


def test_failed_write_leaves_nothing(tmp_path):
    bag = tmp_path / "B"
    with pytest.raises(RuntimeError):
        with bagio.BagWriter(bag) as w:
            w.write("/B/domain", bagio.STRING, 1, bagio.string_msg("x"))
            raise RuntimeError("crash mid-write")
    assert list(tmp_path.iterdir()) == []


def test_not_a_bag_is_a_clear_error(tmp_path):
    with pytest.raises(InputError, match="not a rosbag2"):
        list(bagio.iter_bag(tmp_path))


def test_absent_topic_yields_nothing(tmp_path):
    bag = tmp_path / "A"
    write_small_bag(bag)
    assert list(bagio.iter_bag(bag, topics=["/A/camera1/image_raw"])) == []


def test_atomic_write_gives_normal_file_mode(tmp_path):
    import os
    import stat

    from icdc_ros.utils import atomic_write_text

    atomic_write_text(tmp_path / "x.txt", "hi")
    umask = os.umask(0)
    os.umask(umask)
    assert stat.S_IMODE(os.stat(tmp_path / "x.txt").st_mode) == 0o666 & ~umask


def _ramp(i: int, color: bool) -> np.ndarray:
    y, x = np.mgrid[0:32, 0:64]
    mono = ((x * 3 + y * 5 + 11 * i) % 256).astype(np.uint8)
    return np.stack([mono, 255 - mono, (mono // 2)], axis=-1) if color else mono


def test_compressed_topics_read_as_raw_images(tmp_path):
    """A bag recorded compressed reads like a raw one: X/compressed comes as sensor_msgs/Image on X
    (png pixels exact, same header); decompress=False or naming X/compressed gives it as stored."""
    bag = tmp_path / "C"
    with bagio.BagWriter(bag, {"icdc.trajectory": "C"}) as w:
        for i in range(3):
            s = 1_000 + i
            w.write("/C/camera/image_raw/compressed", bagio.COMPRESSED_IMAGE, s,
                    bagio.compressed_image_msg(_ramp(i, True), s, "C_cam0", "png"))
            w.write("/C/camera1/image_raw/compressed", bagio.COMPRESSED_IMAGE, s,
                    bagio.compressed_image_msg(_ramp(i, False), s, "C_cam1", "jpeg"))
            w.write("/C/camera/pose", bagio.POSE_STAMPED, s, bagio.pose_msg(np.eye(4), s))
    assert bagio.bag_topics(bag) == {"/C/camera/image_raw": bagio.IMAGE, "/C/camera1/image_raw": bagio.IMAGE,
                                     "/C/camera/pose": bagio.POSE_STAMPED}
    assert bagio.bag_topics(bag, decompress=False)["/C/camera/image_raw/compressed"] == bagio.COMPRESSED_IMAGE
    msgs = list(bagio.iter_bag(bag, ["/C/camera/image_raw"]))
    assert [m.stamp_ns for m in msgs] == [1_000, 1_001, 1_002]
    for i, m in enumerate(msgs):
        assert (m.topic, m.msgtype) == ("/C/camera/image_raw", bagio.IMAGE)
        img = m.decode()
        assert img.encoding == "rgb8" and img.header.frame_id == "C_cam0" and bagio.stamp_ns_of(img.header) == 1_000 + i
        np.testing.assert_array_equal(bagio.image_from_msg(img), _ramp(i, True))
        assert m.data == bagio.serialize(bagio.image_msg(_ramp(i, True), 1_000 + i, "C_cam0"), bagio.IMAGE)
    jpeg = [bagio.image_from_msg(m.decode()) for m in bagio.iter_bag(bag, ["/C/camera1/image_raw"])]
    assert len(jpeg) == 3 and all(np.abs(a.astype(int) - _ramp(i, False)).mean() < 3 for i, a in enumerate(jpeg))
    # as stored
    stored = list(bagio.iter_bag(bag, ["/C/camera/image_raw/compressed"]))
    assert len(stored) == 3 and all(m.msgtype == bagio.COMPRESSED_IMAGE for m in stored)
    assert stored[0].decode().format == "rgb8; png compressed bgr8"
    assert {m.topic for m in bagio.iter_bag(bag, decompress=False)} == {
        "/C/camera/image_raw/compressed", "/C/camera1/image_raw/compressed", "/C/camera/pose"}
    assert {m.topic for m in bagio.iter_bag(bag)} == {"/C/camera/image_raw", "/C/camera1/image_raw", "/C/camera/pose"}


def test_raw_topic_wins_over_its_compressed_twin(tmp_path):
    """A bag with both X and X/compressed yields X once as raw, X/compressed only when asked for."""
    bag = tmp_path / "D"
    with bagio.BagWriter(bag) as w:
        w.write("/D/camera/image_raw", bagio.IMAGE, 5, bagio.image_msg(_ramp(0, False), 5, "D_cam0"))
        w.write("/D/camera/image_raw/compressed", bagio.COMPRESSED_IMAGE, 5,
                bagio.compressed_image_msg(_ramp(1, False), 5, "D_cam0", "png"))
    msgs = list(bagio.iter_bag(bag))
    assert [(m.topic, m.msgtype) for m in msgs] == [("/D/camera/image_raw", bagio.IMAGE),
                                                    ("/D/camera/image_raw/compressed", bagio.COMPRESSED_IMAGE)]
    np.testing.assert_array_equal(bagio.image_from_msg(msgs[0].decode()), _ramp(0, False))
    assert len(list(bagio.iter_bag(bag, ["/D/camera/image_raw"]))) == 1


def test_undecodable_compressed_record_is_an_input_error(tmp_path):
    bag = tmp_path / "E"
    with bagio.BagWriter(bag) as w:
        w.write("/E/camera/image_raw/compressed", bagio.COMPRESSED_IMAGE, 7,
                bagio.CompressedImage(header=bagio.header(7, "E_cam0"), format="jpeg",
                                      data=np.frombuffer(b"\xff\xd8 not really", np.uint8)))
    (m,) = bagio.iter_bag(bag, ["/E/camera/image_raw"])
    with pytest.raises(InputError, match=r"/E/camera/image_raw/compressed at 7 ns: .*not a decodable"):
        m.decode()


def test_image_msg_named_layouts():
    rgb = _ramp(0, True)
    bgr = bagio.image_msg(rgb[..., ::-1], 1, "f", encoding="bgr8")
    assert bgr.encoding == "bgr8"
    np.testing.assert_array_equal(bagio.image_from_msg(bgr), rgb)
    assert bagio.image_msg(np.zeros((2, 2), np.uint16), 1, "f", encoding="16UC1").encoding == "16UC1"
    with pytest.raises(InputError, match="does not fit"):
        bagio.image_msg(np.zeros((2, 2), np.uint8), 1, "f", encoding="rgb8")
