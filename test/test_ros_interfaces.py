"""The nodes' ROS interfaces (DESIGN §4, revised): sensor-stream subscribers take best-effort and
reliable publishers alike (``qos_profile`` chooses); names are relative to the node's namespace, so the
shipped YAMLs, a namespace and remaps place a node on any robot's topics; parameters are read-only
where a change cannot take effect, else validated and applied at run time. All in process, in seconds."""
from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pytest
import yaml

rclpy = pytest.importorskip("rclpy")
from geometry_msgs.msg import PoseStamped  # noqa: E402
from rclpy.node import Node  # noqa: E402
from rclpy.parameter import Parameter  # noqa: E402
from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy  # noqa: E402
from sensor_msgs.msg import CameraInfo, CompressedImage, Image  # noqa: E402

from icdc_ros.data.compressed import encode_image  # noqa: E402

from icdc_ros.geometry.camera import PinholeCamera  # noqa: E402
from icdc_ros.nodes import bag_player, correspondence_generator, depth_renderer, extractor_trainer, localizer  # noqa: E402
from icdc_ros.sfm.frames import load_trajectory  # noqa: E402
from icdc_ros.ros import convert  # noqa: E402
from icdc_ros.ros.node_base import declare_parameters, make_executor, spin_until  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
BAG = REPO / "bags" / "P1" / "P1_sunny"
MODULES = {m.NODE_NAME: m for m in (bag_player, correspondence_generator, depth_renderer, extractor_trainer, localizer)}
CAM = PinholeCamera(40, 30, 30.0, 30.0, 19.5, 14.5)
STAMP = 1_700_000_000_000_000_000
pytestmark = pytest.mark.timeout(60, method="thread")


def publisher_qos(reliability: str) -> QoSProfile:
    return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=10, reliability=ReliabilityPolicy.BEST_EFFORT
                      if reliability == "best_effort" else ReliabilityPolicy.RELIABLE)


def frame_messages(stamp: int = STAMP, traj: str = "A") -> dict[str, object]:
    """One synthetic frame: image, camera_info, pose and z-depth with one stamp."""
    fid = f"{traj}_cam0"
    img = (np.arange(CAM.width * CAM.height) % 251).astype(np.uint8).reshape(CAM.height, CAM.width)
    return {"camera/image_raw": convert.image_to_ros(img, stamp, fid),
            "camera/camera_info": convert.camera_info_to_ros(CAM, stamp, fid),
            "camera/pose": convert.pose_to_ros(np.eye(4), stamp),
            "camera/depth": convert.image_to_ros(np.full((CAM.height, CAM.width), 5.0, np.float32), stamp, fid),
            "camera/depth/camera_info": convert.camera_info_to_ros(CAM, stamp, fid)}


def compressed(msg: Image, data: bytes | None = None) -> CompressedImage:
    """``msg`` as image_transport's compressed transport sends it (png), or with ``data`` instead."""
    fmt, png = encode_image(convert.image_from_ros(msg), "png")
    return CompressedImage(header=msg.header, format=fmt, data=png if data is None else data)


def feed(node, topics: dict[str, str], reliability: str, received, timeout_s: float = 10.0, msgs=None) -> bool:
    """Publish one frame on ``topics`` (message kind → topic name) from a publisher of ``reliability``,
    again every 50 ms (best effort may drop a message while discovery settles), until ``received()``."""
    msgs = msgs or frame_messages()
    src = Node("camera_driver")
    pubs = {kind: src.create_publisher(type(msgs[kind]), name, publisher_qos(reliability)) for kind, name in topics.items()}
    src.create_timer(0.05, lambda: [p.publish(msgs[k]) for k, p in pubs.items()])
    ex = make_executor("single")
    ex.add_node(node)
    ex.add_node(src)
    try:
        return spin_until(ex, received, timeout_s)
    finally:
        ex.shutdown()
        src.destroy_node()


class FakeRenderer:
    """Stands in for a NeRF block renderer: a constant depth (the test is about the subscriptions)."""

    last_status, last_block = "", "b0"

    def render_depth(self, T_w_c, cam, frame):
        return np.full((cam.height, cam.width), 2.0, np.float32)


def make_renderer(monkeypatch, tmp_path, **params) -> depth_renderer.DepthRendererNode:
    monkeypatch.setattr(depth_renderer, "load_renderer", lambda nerf, traj: FakeRenderer())
    overrides = dict(nerf_dir=str(tmp_path), trajectories=["A"], **params)
    return depth_renderer.DepthRendererNode(parameter_overrides=[Parameter(k, value=v) for k, v in overrides.items()])


def make_generator(tmp_path, **params) -> correspondence_generator.CorrespondenceGeneratorNode:
    overrides = dict(trajectories=["A"], places=["A=X"], output_dir=str(tmp_path / "pairs"), **params)
    return correspondence_generator.CorrespondenceGeneratorNode(
        parameter_overrides=[Parameter(k, value=v) for k, v in overrides.items()])


def make_localizer(tmp_path, cli_args=None, **params) -> localizer.LocalizerNode:
    overrides = dict(map_dir=str(tmp_path / "no_map"), **params)   # no map: each frame gets an error status
    return localizer.LocalizerNode(parameter_overrides=[Parameter(k, value=v) for k, v in overrides.items()],
                                   cli_args=cli_args)


# --- QoS ----------------------------------------------------------------------------------------

@pytest.mark.parametrize("reliability", ["best_effort", "reliable"])
def test_depth_renderer_receives_from_any_publisher(ros, monkeypatch, tmp_path, reliability):
    node = make_renderer(monkeypatch, tmp_path)
    assert node.p["qos_profile"] == "sensor_data"
    topics = {k: f"/A/{k}" for k in ("camera/image_raw", "camera/camera_info", "camera/pose")}
    assert feed(node, topics, reliability, lambda: node.rendered >= 1), node.errors
    node.destroy_node()


@pytest.mark.parametrize("reliability", ["best_effort", "reliable"])
def test_correspondence_generator_receives_from_any_publisher(ros, tmp_path, reliability):
    node = make_generator(tmp_path)
    topics = {k: f"/A/{k}" for k in frame_messages()}
    assert feed(node, topics, reliability, lambda: node.frames_in >= 1), node.errors
    assert set(node.errors) <= {"stamp_repeated"}  # feed() resends its one frame: repeats are dropped, counted
    node.destroy_node()


@pytest.mark.parametrize("reliability", ["best_effort", "reliable"])
def test_localizer_receives_from_any_publisher(ros, tmp_path, reliability):
    node = make_localizer(tmp_path, trajectory="query")
    topics = {k: f"/query/{k}" for k in ("camera/image_raw", "camera/camera_info")}
    assert feed(node, topics, reliability, lambda: node._seen >= 1)
    node.destroy_node()


def test_reliable_profile_is_chosen_by_parameter(ros, tmp_path):
    """qos_profile: reliable subscribes reliably: a best-effort publisher then never matches (the
    default's point), a reliable one does."""
    node = make_localizer(tmp_path, trajectory="query", qos_profile="reliable")
    src = Node("camera_driver")
    best = src.create_publisher(Image, "/query/camera/image_raw", publisher_qos("best_effort"))
    rel = src.create_publisher(CameraInfo, "/query/camera/camera_info", publisher_qos("reliable"))
    ex = make_executor("single")
    ex.add_node(node), ex.add_node(src)
    assert spin_until(ex, lambda: rel.get_subscription_count() == 1, 5.0)
    assert best.get_subscription_count() == 0
    ex.shutdown()
    src.destroy_node(), node.destroy_node()


@pytest.mark.parametrize("data", [None, b"not a png"], ids=["png", "undecodable"])
def test_compressed_images_over_image_transport(ros, monkeypatch, tmp_path, data):
    """image_transport: compressed: every image subscriber takes <image topic>/compressed (decoded to the
    raw image it stands for); one that does not decode is reported, never raised."""
    nodes = {"renderer": make_renderer(monkeypatch, tmp_path, image_transport="compressed"),
             "generator": make_generator(tmp_path, image_transport="compressed"),
             "localizer": make_localizer(tmp_path, trajectory="A", image_transport="compressed")}
    frames = {"renderer": lambda n: n.rendered, "generator": lambda n: n.frames_in, "localizer": lambda n: n._seen}
    errors = {"renderer": lambda n: n.undecodable, "generator": lambda n: n.errors.get("undecodable_compressed", 0),
              "localizer": lambda n: sum("does not decode" in e or "compressed" in e for e in n.errors)}
    msgs = frame_messages()
    msgs["compressed"] = compressed(msgs["camera/image_raw"], data)
    kinds = {"renderer": ("camera/camera_info", "camera/pose"), "generator": tuple(k for k in msgs if k.startswith(
        "camera/") and k != "camera/image_raw"), "localizer": ("camera/camera_info",)}
    for name, node in nodes.items():
        topics = {"compressed": "/A/camera/image_raw/compressed", **{k: f"/A/{k}" for k in kinds[name]}}
        if data is None:
            assert feed(node, topics, "best_effort", lambda: frames[name](node) >= 1, msgs=msgs), name
        else:
            assert feed(node, topics, "reliable", lambda: errors[name](node) >= 1, msgs=msgs), name
            assert frames[name](node) == 0
        node.destroy_node()


# --- names ----------------------------------------------------------------------------------------

def topics_of(node: Node) -> tuple[set[str], set[str]]:
    """(subscribed, published) fully resolved topic names of ``node``."""
    subs = {s.topic_name for s in node.subscriptions}
    pubs = {p.topic_name for p in node.publishers}
    return subs, pubs


@pytest.mark.parametrize("name", sorted(MODULES))
def test_shipped_yaml_applies_in_any_namespace(ros, name):
    """``--params-file config/<node>.yaml`` with ``__ns:=/robot``: every parameter of the file arrives."""
    path = REPO / "config" / f"{name}.yaml"
    expected = yaml.safe_load(path.read_text())["/**"]["ros__parameters"]
    assert set(expected) == set(MODULES[name].PARAMS)
    node = Node(name, cli_args=["--ros-args", "-r", "__ns:=/robot", "--params-file", str(path)])
    values = declare_parameters(node, MODULES[name].PARAMS)  # what the node itself declares, without its inputs
    assert node.get_namespace() == "/robot"
    assert values == expected
    node.destroy_node()


def test_namespaced_generator_gets_its_yaml_and_names(ros, tmp_path):
    path = REPO / "config" / "correspondence_generator.yaml"
    node = correspondence_generator.CorrespondenceGeneratorNode(
        cli_args=["--ros-args", "-r", "__ns:=/robot", "--params-file", str(path)],
        parameter_overrides=[Parameter("output_dir", value=str(tmp_path / "pairs"))])
    assert sorted(node.syncs) == ["P1_dusk", "P1_snow", "P1_sunny"] and node.p["beta_m"] == 0.15
    subs, pubs = topics_of(node)
    assert {"/robot/P1_dusk/camera/image_raw", "/robot/P1_snow/camera/depth", "/robot/P1_sunny/camera/pose",
            "/robot/P1_dusk/domain"} <= subs
    assert {"/robot/correspondences", "/robot/correspondences/pairs", "/diagnostics"} <= pubs
    node.destroy_node()


def test_root_namespace_keeps_todays_names(ros, tmp_path, monkeypatch):
    gen = make_generator(tmp_path)
    loc = make_localizer(tmp_path, trajectory="query")
    ren = make_renderer(monkeypatch, tmp_path)
    subs, pubs = topics_of(gen)
    assert "/A/camera/image_raw" in subs and {"/correspondences", "/correspondences/pairs"} <= pubs
    subs, pubs = topics_of(loc)
    assert {"/query/camera/image_raw", "/query/camera/camera_info", "/extractor/checkpoint"} <= subs
    assert "/localization/pose" in pubs
    subs, pubs = topics_of(ren)
    assert "/A/camera/pose" in subs and {"/A/camera/depth", "/A/camera/depth/camera_info"} <= pubs
    for n in (gen, loc, ren):
        n.destroy_node()


def test_remapped_localizer_receives_on_the_robots_topic(ros, tmp_path):
    """A single-trajectory node uses ``camera/...``: ``__ns:=/robot -r camera/image_raw:=/cam/left/image_raw``."""
    node = make_localizer(tmp_path, cli_args=["--ros-args", "-r", "__ns:=/robot",
                                              "-r", "camera/image_raw:=/cam/left/image_raw"])
    subs, pubs = topics_of(node)
    assert {"/cam/left/image_raw", "/robot/camera/camera_info", "/robot/extractor/checkpoint"} <= subs
    assert "/robot/localization/pose" in pubs and "/diagnostics" in pubs
    topics = {"camera/image_raw": "/cam/left/image_raw", "camera/camera_info": "/robot/camera/camera_info"}
    assert feed(node, topics, "best_effort", lambda: node._seen >= 1)
    node.destroy_node()


def test_namespaced_player_publishes_under_the_namespace(ros):
    player = bag_player.BagPlayerNode(
        cli_args=["--ros-args", "-r", "__ns:=/robot"],
        parameter_overrides=[Parameter("bags", value=[str(BAG)]), Parameter("rate", value=0.0),
                             Parameter("topics", value=["camera/image_raw"]), Parameter("wait_for_subscribers", value=1),
                             Parameter("decompress", value=True)])  # the bag's png images replayed as raw Image
    _, pubs = topics_of(player)
    assert {"/robot/P1_sunny/camera/image_raw", "/clock", "/diagnostics"} <= pubs
    assert list(player._pubs) == ["/P1_sunny/camera/image_raw"]  # the bag's own name is unchanged
    got = []
    probe = Node("probe")
    probe.create_subscription(Image, "/robot/P1_sunny/camera/image_raw", got.append, publisher_qos("reliable"))
    ex = make_executor("single")
    ex.add_node(player), ex.add_node(probe)
    assert spin_until(ex, lambda: player.done.done() and len(got) == player.sent, 30.0)
    assert player.sent == len(load_trajectory(BAG, images=False)) and convert.header_stamp_ns(got[0].header) > 0
    ex.shutdown()
    player.destroy_node(), probe.destroy_node()


def test_namespaced_trainer_names(ros, tmp_path):
    node = extractor_trainer.ExtractorTrainerNode(
        cli_args=["--ros-args", "-r", "__ns:=/robot"],
        parameter_overrides=[Parameter(k, value=v) for k, v in dict(
            data_dirs=[str(tmp_path / "data")], out_dir=str(tmp_path / "ckpt"), extractor="silk", silk_width=0.25,
            device="cpu").items()])
    subs, pubs = topics_of(node)
    assert "/robot/correspondences/pairs" in subs and "/robot/extractor/checkpoint" in pubs
    node.destroy_node()


# --- parameters -----------------------------------------------------------------------------------

def cheap_nodes(monkeypatch, tmp_path) -> dict[str, Node]:
    """One node of each kind, built without heavy inputs (bad or stand-in ones where allowed)."""
    return {
        "bag_player": bag_player.BagPlayerNode(parameter_overrides=[Parameter("bags", value=[str(BAG)])]),
        "depth_renderer": make_renderer(monkeypatch, tmp_path),
        "correspondence_generator": make_generator(tmp_path),
        "extractor_trainer": extractor_trainer.ExtractorTrainerNode(parameter_overrides=[
            Parameter(k, value=v) for k, v in dict(data_dirs=[str(tmp_path / "data")], out_dir=str(tmp_path / "ckpt"),
                                                   extractor="silk", silk_width=0.25, device="cpu").items()]),
        "localizer": make_localizer(tmp_path),
    }


def test_read_only_parameters_are_refused_at_run_time(ros, monkeypatch, tmp_path):
    nodes = cheap_nodes(monkeypatch, tmp_path)
    for name, node in nodes.items():
        table = MODULES[name].PARAMS
        assert any(p.read_only for p in table.values()) and any(not p.read_only for p in table.values()), name
        for key, spec in table.items():
            assert node.describe_parameter(key).read_only == spec.read_only, (name, key)
            if spec.read_only:  # the current value, so that only read-only-ness can refuse it
                res = node.set_parameters([node.get_parameter(key)])[0]
                assert not res.successful and "read-only" in res.reason, (name, key, res.reason)
        node.destroy_node()


@pytest.mark.parametrize("name, key, bad, good", [
    ("bag_player", "progress_period_s", 0.0, 1.5),
    ("bag_player", "start_delay_s", -1.0, 0.0),
    ("depth_renderer", "render_scale", -0.5, 0.25),
    ("correspondence_generator", "sync_slop_s", -0.1, 0.02),
    ("correspondence_generator", "diagnostics_period_s", 0.0, 0.5),
    ("extractor_trainer", "checkpoint_every_steps", 0, 7),
    ("localizer", "every", 0, 3),
])
def test_bad_values_are_refused_with_a_reason_good_ones_applied(ros, monkeypatch, tmp_path, name, key, bad, good):
    node = cheap_nodes(monkeypatch, tmp_path)[name]
    before = node.p[key]
    res = node.set_parameters([Parameter(key, value=bad)])[0]
    assert not res.successful and key in res.reason and repr(bad) in res.reason, res.reason
    assert node.p[key] == before and node.get_parameter(key).value == before
    res = node.set_parameters([Parameter(key, value=good)])[0]
    assert res.successful, res.reason
    assert node.p[key] == good and node.get_parameter(key).value == good
    node.destroy_node()


def test_changes_take_effect(ros, monkeypatch, tmp_path):
    nodes = cheap_nodes(monkeypatch, tmp_path)
    gen, ren, player, trainer = (nodes[k] for k in ("correspondence_generator", "depth_renderer", "bag_player",
                                                     "extractor_trainer"))
    assert gen.set_parameters([Parameter("sync_slop_s", value=0.02), Parameter("diagnostics_period_s", value=0.5)])[0].successful
    assert gen.syncs["A"].slop_ns == 20_000_000 and gen._diag_timer.timer_period_ns == 500_000_000
    assert ren.set_parameters([Parameter("slop_s", value=0.01)])[0].successful and ren.syncs["A"].slop_ns == 10_000_000
    assert player.set_parameters([Parameter("rate", value=2.5)])[0].successful and player.pacer.rate == 2.5
    res = player.set_parameters([Parameter("rate", value="fast")])[0]  # a wrong type, refused by rclpy
    assert not res.successful and player.pacer.rate == 2.5
    assert trainer.set_parameters([Parameter("poll_period_s", value=0.25)])[0].successful
    assert trainer._poll_timer.timer_period_ns == 250_000_000
    for n in nodes.values():
        n.destroy_node()


def test_docs_list_each_nodes_dynamic_parameters():
    """docs/ros_interfaces.md's table names exactly the parameters that are not read-only."""
    rows = {}
    for line in (REPO / "docs" / "ros_interfaces.md").read_text().splitlines():
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        if len(cells) == 2 and cells[0].strip("`") in MODULES:
            rows[cells[0].strip("`")] = set(re.findall(r"`(\w+)`", cells[1]))
    for name, module in MODULES.items():
        assert rows[name] == {k for k, p in module.PARAMS.items() if not p.read_only}, name
