"""The live view: a Foxglove WebSocket client (the SDK's protocol) subscribes to every channel of a
LiveView and decodes one message of each with the advertised schema; the MCAP recording holds the same
channels with their schemas; drawing helpers; the ``live_view`` node forwards ROS topics, in process."""
from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader

from icdc_ros.data import bagio
from icdc_ros.geometry.camera import PinholeCamera
from icdc_ros.geometry.poses import pose_from_tq, pose_to_tq
from icdc_ros.sfm.frames import load_trajectory
from icdc_ros.utils import InputError
from icdc_ros.view import LiveView, ViewConfig
from icdc_ros.view.client import FoxgloveClient, ProtoSchema
from icdc_ros.view.feed import Feeder
from icdc_ros.view.layout import layout_json
from icdc_ros.view.render import colorize_depth, colormap_lut, covariance_ellipsoid, draw_pair

REPO = Path(__file__).resolve().parents[1]
pytestmark = pytest.mark.timeout(120, method="thread")

STAMP = 1_600_000_000_123_456_789
CAM = PinholeCamera(20, 10, 15.0, 16.0, 9.5, 4.5)
COV = np.diag([0.04, 0.01, 0.09, 1e-4, 2e-4, 3e-4])
T_CAM = pose_from_tq(np.array([1.0, 2.0, 3.0]), np.array([0.0, 0.0, np.sin(0.25), np.cos(0.25)]))
T_TRUTH = T_CAM.copy()
T_TRUTH[:3, 3] += [0.3, 0.0, 0.4]   # 0.5 m from T_CAM, same rotation
MATCHES = np.array([[2.0, 3.0, 5.0, 6.0], [10.0, 4.0, 1.0, 8.0]])


def image() -> np.ndarray:
    return (np.arange(200) % 251).astype(np.uint8).reshape(10, 20)


def depth() -> np.ndarray:
    d = np.full((10, 20), 25.0, np.float32)
    d[0, 0], d[0, 1], d[0, 2] = np.nan, 0.5, 80.0   # invalid, nearer than near, beyond far
    return d


def feed(view: LiveView, stamp: int) -> None:
    """One message on every channel of the view."""
    view.image("A", stamp, image())
    view.depth("A", stamp, depth())
    view.camera_info("A", stamp, CAM)
    view.camera_pose("A", stamp, T_CAM)
    view.truth_pose("A", stamp, T_TRUTH)
    view.map_poses(stamp, np.stack([T_CAM, T_TRUTH]))
    view.localized(stamp, T_CAM, COV)
    view.correspondences(stamp, image(), image()[:, ::-1].copy(), MATCHES, np.array([0.1, 5.0]),
                         {"frame_i": f"A/cam0/{stamp}", "frame_j": "B/cam0/7", "count": 2, "intra": False})
    view.trainer_progress(stamp, 7, 0.25, float("nan"))
    view.checkpoint(stamp, {"path": "/tmp/ck.pt", "step": 7, "sha256": "ab" * 32, "extractor": "r2d2"})
    view.diagnostics(stamp, "/localizer", 1, "A/cam0/5: not localized: 3 inliers", {"frame": "A/cam0/5"})


EXPECTED = {"/A/camera/image_raw", "/A/camera/depth", "/A/camera/camera_info", "/A/camera/pose",
            "/A/camera/pose/path", "/tf", "/A/ground_truth/pose", "/A/ground_truth/pose/path", "/map/poses",
            "/localization/pose", "/localization/pose/path", "/localization/pose/covariance",
            "/localization/pose/odometry", "/localization/errors", "/correspondences/image",
            "/correspondences/pairs", "/extractor/progress", "/extractor/checkpoint", "/diagnostics"}


def xyz(v: dict) -> np.ndarray:
    return np.array([v.get("x", 0.0), v.get("y", 0.0), v.get("z", 0.0)])


def xyzw(q: dict) -> np.ndarray:
    return np.array([q.get("x", 0.0), q.get("y", 0.0), q.get("z", 0.0), q.get("w", 0.0)])


def stamp_of(msg: dict) -> int:
    ts = msg["timestamp"]
    return int(ts.get("seconds", 0)) * 1_000_000_000 + int(ts.get("nanos", 0))


def check_messages(got: dict[str, dict], stamp: int) -> None:
    """Values of one decoded message per channel (as sent by ``feed``)."""
    raw = got["/A/camera/image_raw"]
    assert (raw["width"], raw["height"], raw["encoding"], raw["step"]) == (20, 10, "mono8", 20)
    assert raw["data"] == image().tobytes() and raw["frame_id"] == "A_cam0" and stamp_of(raw) == stamp

    d = got["/A/camera/depth"]
    rgb = np.frombuffer(d["data"], np.uint8).reshape(10, 20, 3)
    lut = colormap_lut("turbo")
    assert d["encoding"] == "rgb8" and (rgb[0, 0] == 0).all()            # NaN black
    assert (rgb[0, 1] == lut[255]).all() and (rgb[0, 2] == lut[0]).all()  # clipped to near / far
    assert (rgb[5, 5] == colorize_depth(np.array([[25.0]]), 1.0, 50.0)[0, 0]).all()

    info = got["/A/camera/camera_info"]
    assert (info["width"], info["height"]) == (20, 10)
    np.testing.assert_allclose(np.reshape(info["K"], (3, 3)), CAM.K)

    t, q = pose_to_tq(T_CAM)
    pose = got["/A/camera/pose"]
    assert pose["frame_id"] == "map" and stamp_of(pose) == stamp
    np.testing.assert_allclose(xyz(pose["pose"]["position"]), t)
    np.testing.assert_allclose(xyzw(pose["pose"]["orientation"]), q)
    tf = got["/tf"]
    assert (tf["parent_frame_id"], tf["child_frame_id"]) == ("map", "A_cam0")
    np.testing.assert_allclose(xyz(tf["translation"]), t)
    assert len(got["/A/camera/pose/path"]["poses"]) >= 1
    np.testing.assert_allclose(xyz(got["/A/ground_truth/pose"]["pose"]["position"]), T_TRUTH[:3, 3])
    assert len(got["/map/poses"]["poses"]) == 2

    np.testing.assert_allclose(xyz(got["/localization/pose"]["pose"]["position"]), t)
    odo = got["/localization/pose/odometry"]
    np.testing.assert_allclose(np.reshape(odo["pose_covariance"], (6, 6)), COV)
    sphere = got["/localization/pose/covariance"]["entities"][0]["spheres"][0]
    np.testing.assert_allclose(sorted(xyz(sphere["size"])), sorted(6 * np.sqrt([0.04, 0.01, 0.09])), rtol=1e-9)
    np.testing.assert_allclose(xyz(sphere["pose"]["position"]), t)

    pair = got["/correspondences/image"]
    assert (pair["width"], pair["height"], pair["encoding"]) == (40, 10, "rgb8")
    assert got["/correspondences/pairs"]["frame_j"] == "B/cam0/7"
    assert got["/extractor/progress"] == {"step": 7, "loss": 0.25, "held_out_loss": None, "values": {}}
    assert got["/extractor/checkpoint"]["step"] == 7
    log = got["/diagnostics"]
    assert log["name"] == "/localizer" and log["level"] == 3 and "not localized" in log["message"]


def test_client_decodes_every_channel_and_mcap_holds_them(tmp_path):
    record = tmp_path / "view.mcap"
    view = LiveView(port=0, record=record, cfg=ViewConfig(path_every=1))
    try:
        assert view.url == f"ws://127.0.0.1:{view.port}"
        feed(view, STAMP - 1)  # creates every channel (recorded; no client yet)
        assert set(view.topics) == EXPECTED
        with FoxgloveClient(view.url) as client:
            assert client.subprotocol in ("foxglove.sdk.v1", "foxglove.websocket.v1")
            assert client.wait_for(lambda: set(client.topics()) >= EXPECTED, 10)
            assert client.server_info is not None and client.server_info["op"] == "serverInfo"
            client.subscribe_all()
            for _ in range(20):  # the server applies the subscription asynchronously: feed until all arrive
                feed(view, STAMP)
                if client.wait_for(lambda: set(client.received) >= EXPECTED, 0.5):
                    break
            assert set(client.received) >= EXPECTED, EXPECTED - set(client.received)
            first = {t: client.received[t][0] for t in EXPECTED}
            assert all(m.log_time_ns == STAMP for m in first.values())
            topics = client.topics()
            for t in EXPECTED:
                enc = topics[t]["encoding"]
                assert enc == ("json" if topics[t]["schemaName"].startswith("icdc.") else "protobuf"), t
            got = {t: client.decode(t, m.payload) for t, m in first.items()}
        check_messages(got, STAMP)
        errors = [client.decode("/localization/errors", m.payload) for m in client.received["/localization/errors"]]
        truth = next(e for e in errors if e["ok"])
        assert truth["frame"] == f"A/cam0/{STAMP}" and truth["translation_error_m"] == pytest.approx(0.5)
        assert truth["rotation_error_deg"] == pytest.approx(0.0, abs=1e-6)
        assert any(not e["ok"] and e["frame"] == "A/cam0/5" for e in errors)   # the localizer's WARN
        assert view.stats()["failed"] == {}
    finally:
        view.close()
    view.close()  # idempotent

    with open(record, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        chans = {c.topic: c for c in summary.channels.values()}
        assert set(chans) == EXPECTED
        for topic, c in chans.items():
            schema = summary.schemas[c.schema_id]
            assert schema.encoding == ("jsonschema" if schema.name.startswith("icdc.") else "protobuf"), topic
            assert schema.data, topic
            assert summary.statistics.channel_message_counts[c.id] >= 2, topic  # before and after the client
        decoded = {}
        for schema, channel, message in reader.iter_messages(topics=["/A/camera/image_raw", "/extractor/progress"]):
            decoded[channel.topic] = (message.log_time, ProtoSchema(schema.data).decode(schema.name, message.data)
                                      if schema.encoding == "protobuf" else json.loads(message.data))
    assert decoded["/A/camera/image_raw"][1]["data"] == image().tobytes()
    assert decoded["/extractor/progress"][1]["loss"] == 0.25


def test_view_is_idle_without_listeners_and_never_raises(tmp_path):
    with LiveView(port=0) as view:
        assert view.image("A", 1, image()) is False            # nobody subscribed: skipped, not encoded
        assert view.stats()["skipped"] == 1
        with pytest.raises(InputError, match="cannot serve"):
            LiveView(port=view.port)                            # the port is taken
    record = tmp_path / "only.mcap"
    with LiveView(port=None, record=record) as rec:
        assert rec.url is None
        assert rec.image("A", 1, np.zeros((4, 4), np.float32)) is False    # bad input: counted, no raise
        assert rec.camera_pose("A", 1, np.eye(3)) is False
        assert rec.localized(2, T_CAM, np.full((6, 6), np.nan)) is True    # pose sent, ellipsoid refused
        assert rec.image("A", 3, image()) is True
        st = rec.stats()
        assert st["failed"] == {"/A/camera/image_raw": 1, "/A/camera/pose": 1, "/localization/pose/covariance": 1}
    assert rec.image("A", 4, image()) is False                  # closed
    assert record.is_file()
    with pytest.raises(InputError, match="exists"):
        LiveView(port=None, record=record)
    with pytest.raises(InputError, match="port to serve on or a file"):
        LiveView(port=None)


def test_drawing_helpers():
    rgb = colorize_depth(np.array([[1.0, 50.0, np.nan, -1.0, np.inf]]), 1.0, 50.0)
    lut = colormap_lut("turbo")
    assert (rgb[0, 0] == lut[255]).all() and (rgb[0, 1] == lut[0]).all() and (rgb[0, 2:] == 0).all()
    with pytest.raises(InputError):
        colorize_depth(np.ones((2, 2)), 5.0, 1.0)

    R, size = covariance_ellipsoid(np.diag([4.0, 1.0, 9.0, 1, 1, 1]), sigma=1.0)
    assert np.linalg.det(R) == pytest.approx(1.0)
    np.testing.assert_allclose(size, [2.0, 4.0, 6.0])                      # diameters, ascending variance
    np.testing.assert_allclose(np.abs(R), np.eye(3)[:, [1, 0, 2]], atol=1e-12)
    assert covariance_ellipsoid(-np.eye(6)) is None

    a = np.zeros((10, 20), np.uint8)
    b = np.full((6, 10), 200, np.uint8)
    canvas = draw_pair(a, b, np.array([[2.0, 5.0, 3.0, 5.0]]), max_lines=10)
    assert canvas.shape == (10, 30, 3)
    assert (canvas[:6, 27:] == 200).all() and (canvas[6:, 27:] == 0).all()  # j top-aligned, black padding
    assert canvas[5, 10, 1] > 100 and canvas[5, 10, 0] == 0                 # green line along row 5
    assert canvas[2, 10].max() == 0                                         # nothing off the line
    many = np.tile([[1.0, 1.0, 1.0, 1.0]], (1000, 1))
    assert draw_pair(a, b, many, max_lines=0).sum() == draw_pair(a, b, np.zeros((0, 4))).sum()


def test_bag_replay_routes_every_stream_to_its_channel(tmp_path):
    """A short replay of a sample bag (rosbags messages) through Feeder.route into a recording."""
    bag = REPO / "bags" / "P1" / "P1_sunny"
    record = tmp_path / "replay.mcap"
    counts: dict[str, int] = {}
    n_frames = len(load_trajectory(bag, images=False))
    with LiveView(port=None, record=record) as view:
        feed = Feeder(view)
        for m in bagio.iter_bag(bag):  # png camera images decoded to sensor_msgs/Image (the default)
            if feed.route(m.topic, m.decode(), m.stamp_ns):
                counts[m.topic] = counts.get(m.topic, 0) + 1
        assert view.stats()["failed"] == {}
    assert counts["/P1_sunny/camera/image_raw"] == n_frames and counts["/P1_sunny/ground_truth/pose"] == n_frames
    assert len(feed.images) == n_frames
    with open(record, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        n = {summary.channels[k].topic: v for k, v in summary.statistics.channel_message_counts.items()}
        first_stamp = next(msg.log_time for _, _, msg in reader.iter_messages(topics=["/P1_sunny/camera/image_raw"]))
    for topic in ("/P1_sunny/camera/image_raw", "/P1_sunny/camera/camera_info", "/P1_sunny/camera/pose",
                  "/P1_sunny/ground_truth/pose", "/tf"):
        assert n[topic] == n_frames, topic
    assert first_stamp == min(m.stamp_ns for m in bagio.iter_bag(bag, ["/P1_sunny/camera/image_raw"]))
    with LiveView(port=None, record=tmp_path / "x.mcap") as other:
        assert Feeder(other).route("/P1_sunny/domain", None) is False   # a topic the view does not show


def test_committed_layout_is_the_generated_one():
    text = (REPO / "config" / "foxglove_layout.json").read_text()
    assert text == layout_json(), "regenerate: python -c 'from icdc_ros.view.layout import write_layout; " \
                                  "write_layout(\"config/foxglove_layout.json\")'"
    layout = json.loads(text)
    panels = []

    def walk(node):
        if node.get("type") == "panel":
            panels.append(node)
        for item in node.get("items", []):
            walk(item["content"])
    walk(layout["content"])
    kinds = {p["panelType"] for p in panels}
    assert {"Image", "ThreeDee", "Plot", "RawMessages", "Log"} <= kinds
    image_topics = {p["config"]["imageMode"]["imageTopic"] for p in panels if p["panelType"] == "Image"}
    assert image_topics == {"/P1_sunny/camera/image_raw", "/P1_sunny/camera/depth", "/correspondences/image"}


# --- the node, in process ------------------------------------------------------------------------
rclpy = pytest.importorskip("rclpy")
from geometry_msgs.msg import PoseStamped, PoseWithCovarianceStamped  # noqa: E402
from rclpy.node import Node  # noqa: E402
from rclpy.parameter import Parameter  # noqa: E402
from sensor_msgs.msg import Image, PointCloud2, PointField  # noqa: E402
from std_msgs.msg import String  # noqa: E402

from icdc_ros.nodes.live_view import LiveViewNode  # noqa: E402
from icdc_ros.ros import convert  # noqa: E402
from icdc_ros.ros.node_base import load_parameter_file, make_executor, spin_until  # noqa: E402
from icdc_ros.ros.qos import qos_for, sensor_data_qos  # noqa: E402


def cloud(frame: str, stamp: int, m: np.ndarray) -> PointCloud2:
    data = np.concatenate([m, np.zeros((len(m), 2))], 1).astype("<f4")
    msg = PointCloud2()
    msg.header.stamp = convert.stamp_to_ros(stamp)
    msg.header.frame_id = frame
    msg.height, msg.width = 1, len(m)
    msg.fields = [PointField(name=n, offset=4 * k, datatype=PointField.FLOAT32, count=1)
                  for k, n in enumerate(("x_i", "y_i", "x_j", "y_j", "loop_err_px", "depth_err_m"))]
    msg.is_bigendian, msg.point_step, msg.row_step, msg.is_dense = False, 24, 24 * len(m), True
    msg.data = data.tobytes()
    return msg


@pytest.mark.parametrize("profile", ["sensor_data", "reliable"])
def test_node_forwards_ros_topics(ros, tmp_path, profile):
    record = tmp_path / "node.mcap"
    params = load_parameter_file(REPO / "config" / "live_view.yaml", "live_view") + [
        Parameter("port", value=0), Parameter("record", value=str(record)),
        Parameter("trajectories", value=["A", "B"]), Parameter("cache_width", value=16)]
    view_node = LiveViewNode(namespace="/robot", parameter_overrides=params)
    assert view_node.errors == [] and view_node.view.port
    pub = Node("probe", namespace="/robot")
    q = qos_for(profile, depth=10)
    p_img = {t: pub.create_publisher(Image, f"{t}/camera/image_raw", q) for t in ("A", "B")}
    p_pose = pub.create_publisher(PoseStamped, "A/camera/pose", sensor_data_qos() if profile == "sensor_data" else q)
    p_truth = pub.create_publisher(PoseStamped, "A/ground_truth/pose", q)
    p_cloud = pub.create_publisher(PointCloud2, "correspondences", qos_for("reliable"))
    p_pairs = pub.create_publisher(String, "correspondences/pairs", qos_for("reliable"))
    p_loc = pub.create_publisher(PoseWithCovarianceStamped, "localization/pose", qos_for("reliable"))
    ex = make_executor("single")
    ex.add_node(view_node)
    ex.add_node(pub)
    img = np.tile(np.arange(32, dtype=np.uint8) * 8, (8, 1))   # 32×8: kept shrunk to 16×4
    stamp_b = STAMP - 10
    want = {"/A/camera/image_raw", "/A/camera/pose", "/correspondences/image", "/localization/errors"}
    client = FoxgloveClient(view_node.view.url)
    try:
        client.subscribe_all()
        deadline = time.monotonic() + 30
        while time.monotonic() < deadline and not want <= set(client.received):
            p_img["B"].publish(convert.image_to_ros(img, stamp_b, "B_cam0"))
            p_img["A"].publish(convert.image_to_ros(img, STAMP, "A_cam0"))
            p_pose.publish(convert.pose_to_ros(T_CAM, STAMP))
            p_truth.publish(convert.pose_to_ros(T_TRUTH, STAMP))
            spin_until(ex, lambda: {f"A/cam0/{STAMP}", f"B/cam0/{stamp_b}"} <= set(view_node.feed.images), 1)
            # the pair record first, its cloud second: the node pairs them either way
            p_pairs.publish(String(data=json.dumps({"frame_i": f"A/cam0/{STAMP}", "frame_j": f"B/cam0/{stamp_b}",
                                                    "count": 2, "intra": False})))
            spin_until(ex, lambda: bool(view_node.feed.pairs), 1)
            p_cloud.publish(cloud("A_cam0", STAMP, np.array([[4.0, 2.0, 30.0, 6.0], [31.0, 7.0, 0.0, 0.0]])))
            p_loc.publish(convert.pose_cov_to_ros(T_CAM, COV, STAMP))
            t_end = time.monotonic() + 0.5
            while time.monotonic() < t_end and not want <= set(client.received):
                ex.spin_once(timeout_sec=0.01)
                client.poll(0.01)
        assert want <= set(client.received), want - set(client.received)
        got = {t: client.decode(t, client.received[t][-1].payload) for t in want}
        assert got["/A/camera/image_raw"]["data"] == img.tobytes()
        np.testing.assert_allclose(xyz(got["/A/camera/pose"]["pose"]["position"]), T_CAM[:3, 3])
        pair = got["/correspondences/image"]
        assert (pair["width"], pair["height"]) == (32, 4)          # both frames as kept: 16×4 each
        err = got["/localization/errors"]
        assert err["ok"] and err["translation_error_m"] == pytest.approx(0.5)
        assert view_node.feed.pairs == [] and view_node.feed.clouds == [] and view_node.feed.pairs_without_images == 0
    finally:
        client.close()
        ex.shutdown()
        pub.destroy_node()
        view_node.destroy_node()
    with open(record, "rb") as f:
        summary = make_reader(f).get_summary()
    assert want <= {c.topic for c in summary.channels.values()}



@pytest.mark.timeout(120, method="thread")
def test_icdc_play_record_holds_the_replayed_streams(tmp_path):
    """`icdc play --record`: the live view in the player's executor records every replayed trajectory's
    camera and pose channels (the same view `--view` serves)."""
    from icdc_ros.cli import main

    bag = REPO / "bags" / "P1" / "P1_sunny"
    out = tmp_path / "play.mcap"
    assert main(["play", str(bag), "--rate", "0", "--topics", "camera/image_raw", "camera/pose",
                 "--wait-for-subscribers", "2", "--executor", "single", "--decompress", "--record", str(out)]) == 0
    with open(out, "rb") as f:
        counts: dict[str, int] = {}
        for _, ch, _ in make_reader(f).iter_messages():
            counts[ch.topic] = counts.get(ch.topic, 0) + 1
    frames = len(list(bagio.iter_bag(bag, topics=["/P1_sunny/camera/image_raw"])))
    assert counts.get("/P1_sunny/camera/image_raw") == frames > 0, counts
    assert counts.get("/P1_sunny/camera/pose", 0) > 0 and counts.get("/P1_sunny/camera/pose/path", 0) > 0, counts
