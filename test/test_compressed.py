"""Compressed camera images: codec round trips and format strings (icdc_ros.data.compressed), bagio's
CompressedImage messages, subscribe_image over both transports, and the player's compressed replay."""
from __future__ import annotations

import numpy as np
import pytest

from icdc_ros.data import bagio
from icdc_ros.data.compressed import decode_image, encode_image, parse_format
from icdc_ros.utils import InputError

pytestmark = pytest.mark.timeout(120, method="thread")


def rgb_image(h: int = 100, w: int = 200) -> np.ndarray:
    """Smooth colour ramps plus a little texture: jpeg reproduces it closely, png exactly."""
    y, x = np.mgrid[0:h, 0:w]
    img = np.stack([(x * 255 // (w - 1)), (y * 255 // (h - 1)), ((x + y) * 127 // (w + h))], axis=-1)
    return img.astype(np.uint8)


def mono_image(h: int = 100, w: int = 200) -> np.ndarray:
    return rgb_image(h, w)[..., 0].copy()


# --- codec ---------------------------------------------------------------------------------------

@pytest.mark.parametrize("kind", ["mono8", "rgb8", "mono16"])
def test_png_round_trip_is_exact(kind):
    img = {"mono8": mono_image(), "rgb8": rgb_image(),
           "mono16": (mono_image().astype(np.uint16) * 257 + 3)}[kind]
    fmt, data = encode_image(img, "png")
    assert fmt == {"mono8": "mono8; png compressed mono8", "rgb8": "rgb8; png compressed bgr8",
                   "mono16": "mono16; png compressed mono16"}[kind]
    assert data[:8] == b"\x89PNG\r\n\x1a\n"
    out, enc = decode_image(fmt, data)
    assert enc == kind and out.dtype == img.dtype
    np.testing.assert_array_equal(out, img)


@pytest.mark.parametrize("kind", ["mono8", "rgb8"])
def test_jpeg_round_trip_is_close(kind):
    img = mono_image() if kind == "mono8" else rgb_image()
    fmt, data = encode_image(img, "jpeg", quality=95)
    assert fmt == ("mono8; jpeg compressed mono8" if kind == "mono8" else "rgb8; jpeg compressed bgr8")
    assert data[:2] == b"\xff\xd8"
    out, enc = decode_image(fmt, data)
    assert enc == kind and out.shape == img.shape
    err = np.abs(out.astype(int) - img.astype(int))
    assert err.mean() < 2.0 and err.max() < 40
    assert len(data) < img.nbytes / 3  # it does compress
    # a lower quality is smaller and further off
    fmt_lo, data_lo = encode_image(img, "jpeg", quality=20)
    assert len(data_lo) < len(data)


def test_other_writers_format_strings():
    """Plain 'png'/'jpeg' (other writers) decode to what the codec holds: colour as bgr8."""
    img = rgb_image()
    _, png = encode_image(img, "png")
    out, enc = decode_image("png", png)
    assert enc == "bgr8"
    np.testing.assert_array_equal(out, img[..., ::-1])
    _, jpg = encode_image(mono_image(), "jpeg")
    out, enc = decode_image("jpeg", jpg)
    assert enc == "mono8" and out.shape == (100, 200)
    # bgr8 source images (what many drivers publish) keep their order
    fmt, data = encode_image(img[..., ::-1], "png", encoding="bgr8")
    assert fmt == "bgr8; png compressed bgr8"
    out, enc = decode_image(fmt, data)
    assert enc == "bgr8"
    np.testing.assert_array_equal(out, img[..., ::-1])
    # image_transport's older mono string has an empty target
    fmt, data = encode_image(mono_image(), "jpeg")
    assert decode_image("mono8; jpeg compressed ", data)[1] == "mono8"
    assert parse_format("rgb8; jpeg compressed bgr8") == ("rgb8", "jpeg")
    assert parse_format("JPG") == (None, "jpeg")


def test_bad_input_raises_input_error():
    with pytest.raises(InputError, match="not a decodable"):
        decode_image("png", b"definitely not an image")
    with pytest.raises(InputError, match="empty"):
        decode_image("jpeg", b"")
    with pytest.raises(InputError, match="format"):
        decode_image("16UC1; compressedDepth png", encode_image(mono_image(), "png")[1])
    with pytest.raises(InputError, match="one of"):
        decode_image("webp", encode_image(mono_image(), "png")[1])
    with pytest.raises(InputError, match="one of"):
        encode_image(mono_image(), "tiff")
    with pytest.raises(InputError, match="8-bit"):
        encode_image(mono_image().astype(np.uint16), "jpeg")
    with pytest.raises(InputError, match="cannot compress"):
        encode_image(np.zeros((4, 4), np.float32), "png")
    with pytest.raises(InputError, match="quality"):
        encode_image(mono_image(), "jpeg", quality=101)


# --- bagio messages ------------------------------------------------------------------------------

def test_bagio_compressed_messages_round_trip():
    img = rgb_image()
    msg = bagio.compressed_image_msg(img, 1_700_000_000_123_456_789, "A_cam0", "png")
    back = bagio.deserialize(bagio.serialize(msg, bagio.COMPRESSED_IMAGE), bagio.COMPRESSED_IMAGE)
    assert back.format == "rgb8; png compressed bgr8"
    raw = bagio.decompress_msg(back)
    assert raw.encoding == "rgb8" and raw.header.frame_id == "A_cam0"
    assert bagio.stamp_ns_of(raw.header) == 1_700_000_000_123_456_789
    np.testing.assert_array_equal(bagio.image_from_msg(raw), img)
    np.testing.assert_array_equal(bagio.image_from_compressed(back), img)
    # the decoded message is a valid bag message, with the bytes of the raw builder's message
    assert bagio.serialize(raw, bagio.IMAGE) == bagio.serialize(
        bagio.image_msg(img, 1_700_000_000_123_456_789, "A_cam0"), bagio.IMAGE)
    # compress_msg: from a raw Image, same header
    again = bagio.compress_msg(bagio.image_msg(img, 5, "f"), "png")
    assert again.header.frame_id == "f" and again.format == back.format
    np.testing.assert_array_equal(bagio.image_from_compressed(again), img)
    # from a bgr8 Image: the format names bgr8 and the pixels keep their meaning
    bgr = bagio.image_msg(img[..., ::-1], 5, "f", encoding="bgr8")
    np.testing.assert_array_equal(bagio.image_from_compressed(bagio.compress_msg(bgr, "png")), img)


# --- subscribe_image ------------------------------------------------------------------------------

def _spin_until(executor, done, timeout_s: float = 10.0) -> None:
    import time

    end = time.monotonic() + timeout_s
    while not done() and time.monotonic() < end:
        executor.spin_once(timeout_sec=0.05)


@pytest.mark.parametrize("transport", ["raw", "compressed"])
def test_subscribe_image_both_transports(transport):
    rclpy = pytest.importorskip("rclpy")
    from rclpy.executors import SingleThreadedExecutor
    from sensor_msgs.msg import CompressedImage, Image

    from icdc_ros.ros import convert
    from icdc_ros.ros.image_transport import TRANSPORTS, subscribe_image
    from icdc_ros.ros.qos import reliable_qos

    assert TRANSPORTS == ("raw", "compressed")
    ctx = rclpy.Context()
    rclpy.init(context=ctx)
    try:
        node = rclpy.create_node("sub_test", namespace="/robot", context=ctx)
        got, errors = [], []
        sub = subscribe_image(node, "camera/image_raw", got.append, reliable_qos(), transport=transport,
                              on_error=lambda kind, text: errors.append((kind, text)))
        expected = "/robot/camera/image_raw" + ("/compressed" if transport == "compressed" else "")
        assert sub.topic_name == expected
        pub = node.create_publisher(CompressedImage if transport == "compressed" else Image, expected,
                                    reliable_qos())
        img = rgb_image()
        if transport == "raw":
            msgs = [convert.to_ros(bagio.image_msg(img, 7, "A_cam0"), bagio.IMAGE)]
        else:
            good = bagio.compressed_image_msg(img, 7, "A_cam0", "png")
            bad = bagio.CompressedImage(header=bagio.header(8, "A_cam0"), format="png",
                                        data=np.frombuffer(b"garbage", np.uint8))
            msgs = [convert.to_ros(bad, bagio.COMPRESSED_IMAGE), convert.to_ros(good, bagio.COMPRESSED_IMAGE)]
        ex = SingleThreadedExecutor(context=ctx)
        ex.add_node(node)
        _spin_until(ex, lambda: pub.get_subscription_count() > 0)
        for m in msgs:
            pub.publish(m)
        _spin_until(ex, lambda: len(got) + len(errors) >= len(msgs))
        assert len(got) == 1 and isinstance(got[0], Image)
        assert got[0].encoding == "rgb8" and got[0].header.frame_id == "A_cam0"
        assert convert.header_stamp_ns(got[0].header) == 7
        np.testing.assert_array_equal(convert.image_from_ros(got[0]), img)
        if transport == "compressed":
            assert len(errors) == 1 and errors[0][0] == "undecodable_compressed"
            assert "/robot/camera/image_raw/compressed" in errors[0][1]
        ex.shutdown()
        node.destroy_node()
    finally:
        rclpy.shutdown(context=ctx)


def test_subscribe_image_unknown_transport():
    pytest.importorskip("rclpy")
    from icdc_ros.ros.image_transport import subscribe_image

    with pytest.raises(InputError, match="image_transport must be one of"):
        subscribe_image(None, "camera/image_raw", print, None, transport="theora")


# --- the player: compressed bags replay as stored, or decoded -----------------------------------

N_FRAMES = 4


def write_compressed_bag(path, traj: str = "A", fmt: str = "png"):
    from icdc_ros.geometry.poses import make_pose

    with bagio.BagWriter(path, {"icdc.trajectory": traj}) as w:
        for i in range(N_FRAMES):
            s = 1_700_000_000_000_000_000 + i * 100_000_000
            fid = bagio.frame_id(traj, "cam0")
            img = np.roll(rgb_image(), 7 * i, axis=1)
            w.write(bagio.topic(traj, "camera/image_raw/compressed"), bagio.COMPRESSED_IMAGE, s,
                    bagio.compressed_image_msg(img, s, fid, fmt))
            w.write(bagio.topic(traj, "camera/pose"), bagio.POSE_STAMPED, s, bagio.pose_msg(make_pose(np.eye(3), [i, 0, 0]), s))
    return path


def frame_pixels(i: int) -> np.ndarray:
    return np.roll(rgb_image(), 7 * i, axis=1)


@pytest.fixture(scope="module")
def compressed_bag(tmp_path_factory):
    return write_compressed_bag(tmp_path_factory.mktemp("cbag") / "A")


def test_player_stream_as_stored_and_decompressed(compressed_bag):
    from icdc_ros.data.player import Player, PlayerConfig

    stored = Player(PlayerConfig([compressed_bag], rate=0.0))
    assert stored.topics == {"/A/camera/image_raw/compressed": (bagio.COMPRESSED_IMAGE, False),
                             "/A/camera/pose": (bagio.POSE_STAMPED, False)}
    items = [it for it in stored if it.msgtype == bagio.COMPRESSED_IMAGE]
    assert len(items) == N_FRAMES
    raw_records = [m.data for m in bagio.iter_bag(compressed_bag, decompress=False) if m.msgtype == bagio.COMPRESSED_IMAGE]
    assert [it.data for it in items] == raw_records  # published as stored, byte for byte
    decoded = Player(PlayerConfig([compressed_bag], rate=0.0, decompress=True))
    assert decoded.topics == {"/A/camera/image_raw": (bagio.IMAGE, False), "/A/camera/pose": (bagio.POSE_STAMPED, False)}
    assert decoded.messages_per_pass == 2 * N_FRAMES
    images = [it for it in decoded if it.topic == "/A/camera/image_raw"]
    for i, it in enumerate(images):
        np.testing.assert_array_equal(bagio.image_from_msg(bagio.deserialize(it.data, bagio.IMAGE)), frame_pixels(i))
    assert len(images) == N_FRAMES
    # a filter naming the image topic selects its compressed twin
    assert set(Player(PlayerConfig([compressed_bag], topics=["camera/image_raw"])).topics) == {
        "/A/camera/image_raw/compressed"}


def test_player_skips_undecodable_records(tmp_path):
    from icdc_ros.data.player import Player, PlayerConfig

    bag = tmp_path / "B"
    with bagio.BagWriter(bag) as w:
        w.write("/B/camera/image_raw/compressed", bagio.COMPRESSED_IMAGE, 1,
                bagio.CompressedImage(header=bagio.header(1, "B_cam0"), format="png", data=np.zeros(5, np.uint8)))
        w.write("/B/camera/image_raw/compressed", bagio.COMPRESSED_IMAGE, 2,
                bagio.compressed_image_msg(mono_image(), 2, "B_cam0", "png"))
    player = Player(PlayerConfig([bag], rate=0.0, decompress=True))
    items = list(player)
    assert [it.stamp_ns for it in items] == [2]
    assert len(player.errors) == 1 and "not a decodable" in player.errors[0]


@pytest.mark.parametrize("decompress", [False, True])
def test_bag_player_node_replays_compressed(compressed_bag, decompress):
    pytest.importorskip("rclpy")
    import rclpy
    from test_bag_player import replay

    from icdc_ros.ros import convert

    topic = "/A/camera/image_raw" if decompress else "/A/camera/image_raw/compressed"
    rclpy.init()
    try:
        rec, node, _ = replay([compressed_bag], {"rate": 0.0, "decompress": decompress, "topics": ["camera/image_raw"]},
                              {topic: bagio.IMAGE if decompress else bagio.COMPRESSED_IMAGE})
        assert node.errors == [] and node.sent == N_FRAMES
        assert [t for t, _ in rec.got] == [topic] * N_FRAMES
        for i, (_, msg) in enumerate(rec.got):
            assert convert.header_stamp_ns(msg.header) == 1_700_000_000_000_000_000 + i * 100_000_000
            assert msg.header.frame_id == "A_cam0"
            if decompress:
                assert type(msg).__name__ == "Image" and msg.encoding == "rgb8"
                np.testing.assert_array_equal(convert.image_from_ros(msg), frame_pixels(i))
            else:
                assert type(msg).__name__ == "CompressedImage" and msg.format == "rgb8; png compressed bgr8"
                np.testing.assert_array_equal(bagio.image_from_compressed(msg), frame_pixels(i))
        node.destroy_node()
        rec.destroy_node()
    finally:
        rclpy.shutdown()
