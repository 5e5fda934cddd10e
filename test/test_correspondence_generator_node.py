"""correspondence_generator node, in process: the bag_player replays committed sample bags (truth depth
as the node's depth topic); the node's pairs and matches equal the offline twin's on the same bags;
its messages follow DESIGN §4; bad messages never kill it."""
from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np
import pytest

from icdc_ros.cli import main as icdc
from icdc_ros.sfm.frames import load_trajectory
from icdc_ros.correspondence.generate import CorrespondenceGenerator
from icdc_ros.features.dataset import CorrespondenceDataset

rclpy = pytest.importorskip("rclpy")
from rclpy.node import Node  # noqa: E402
from rclpy.parameter import Parameter  # noqa: E402
from sensor_msgs.msg import Image, PointCloud2  # noqa: E402
from std_msgs.msg import String  # noqa: E402

from icdc_ros.nodes.bag_player import BagPlayerNode, play  # noqa: E402
from icdc_ros.nodes.correspondence_generator import CorrespondenceGeneratorNode  # noqa: E402
from icdc_ros.ros.node_base import load_parameter_file, make_executor, spin_until  # noqa: E402
from icdc_ros.ros.qos import reliable_qos  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
BAGS = [REPO / "bags" / "P1" / "P1_dusk", REPO / "bags" / "P1" / "P1_snow"]
TRAJS = ["P1_dusk", "P1_snow"]
SPACING = "12.0"  # fewer references than the paper's 6 m keeps the test fast; the rule is the same
pytestmark = pytest.mark.timeout(120, method="thread")


def read(data_dir: Path) -> dict[tuple[str, str], np.ndarray]:
    ds = CorrespondenceDataset([data_dir])
    return {(s.frame_i, s.frame_j): s.matches for s in (ds.load(i) for i in range(len(ds)))}


def write_truth_depth_files(out: Path) -> Path:
    """The bags' ground_truth/depth as DESIGN §5 depth files (what icdc render-depth writes)."""
    from icdc_ros.evaluation.truth_map import truth_depths
    from icdc_ros.nerf.render import write_depth, write_intrinsics
    from icdc_ros.sfm.frames import load_trajectory

    for bag in BAGS:
        tr = load_trajectory(bag, images=False)
        write_intrinsics(out, tr.traj, "cam0", tr.camera, 1.0)
        for stamp, D in truth_depths(bag).items():
            write_depth(out, f"{tr.traj}/cam0/{stamp}", D)
    return out


@pytest.mark.parametrize("kind", ["truth", "depth"])
def test_node_equals_offline_twin(ros, tmp_path, kind):
    """truth: the oracle (no edge filter); depth: rendered-depth files for the twin, the same depth on the
    node's depth topic, both with the depth-edge filter on (edge_ratio 1.2): both keep the same subset of
    the unfiltered matches."""
    twin = tmp_path / "twin"
    spec = "truth" if kind == "truth" else f"depth:{write_truth_depth_files(tmp_path / 'depth')}"
    args = ["correspondences", "--bags", *map(str, BAGS), "--source", spec, "--ref-spacing-m", SPACING,
            "--pose-topic", "ground_truth/pose"]
    edges = ["--edge-ratio", "1.2"] if kind == "depth" else []
    assert icdc([*args, *edges, "--out", str(twin)]) == 0
    if kind == "depth":   # the same depth without the edge filter is the oracle's, and keeps more
        assert icdc([*args, "--out", str(tmp_path / "unfiltered")]) == 0
        assert icdc(["correspondences", "--bags", *map(str, BAGS), "--source", "truth", "--ref-spacing-m", SPACING,
                     "--out", str(tmp_path / "oracle")]) == 0
        full, oracle, kept = read(tmp_path / "unfiltered"), read(tmp_path / "oracle"), read(twin)
        assert sorted(full) == sorted(oracle) and all(np.array_equal(full[k], oracle[k]) for k in full)
        assert sum(map(len, kept.values())) < 0.95 * sum(map(len, full.values()))
        for k in kept:   # a subset, row for row
            assert {tuple(r) for r in kept[k]} <= {tuple(r) for r in full[k]}
    node = CorrespondenceGeneratorNode(parameter_overrides=[
        Parameter("trajectories", value=TRAJS), Parameter("output_dir", value=str(tmp_path / "node")),
        Parameter("depth_topic", value="ground_truth/depth"), Parameter("depth_info_topic", value=""),
        Parameter("pose_topic", value="ground_truth/pose"), Parameter("source_name", value=kind),
        Parameter("edge_ratio", value=1.2),
        Parameter("ref_spacing_m", value=float(SPACING)), Parameter("flush_idle_s", value=0.5),
        Parameter("diagnostics_period_s", value=0.2), Parameter("qos_profile", value="reliable"),  # every frame
        Parameter("image_transport", value="compressed")])  # the committed bags' png camera images
    got: dict[str, list] = {"cloud": [], "pairs": []}
    probe = Node("probe")
    probe.create_subscription(PointCloud2, "/correspondences", got["cloud"].append, reliable_qos(100))
    probe.create_subscription(String, "/correspondences/pairs", got["pairs"].append, reliable_qos(100))
    player = BagPlayerNode(parameter_overrides=[
        Parameter("bags", value=[str(b) for b in BAGS]), Parameter("rate", value=0.0),
        Parameter("topics", value=["camera/image_raw", "camera/camera_info", "ground_truth/pose", "ground_truth/depth",
                                   "domain"]),
        Parameter("wait_for_subscribers", value=2 * 5), Parameter("qos_depth", value=30)])
    ex = make_executor("events")
    for n in (node, probe, player):
        ex.add_node(n)
    play(ex, player)
    assert spin_until(ex, lambda: node.flushed and len(got["pairs"]) == node.published, 30.0)
    ex.shutdown()
    assert node.frames_in == sum(len(load_trajectory(b, images=False)) for b in BAGS) and not node.errors
    ours, theirs = read(tmp_path / "node"), read(twin)
    assert len(ours) > 20 and sorted(ours) == sorted(theirs)
    for k in ours:
        np.testing.assert_array_equal(ours[k], theirs[k])
    report = json.loads((twin / "report.json").read_text())
    assert report["intra"] + report["cross"] == len(ours) and report["cross"] > 0 and report["intra"] > 0
    # DESIGN §4 messages
    assert len(got["cloud"]) == len(got["pairs"]) == len(ours)
    c, meta = got["cloud"][0], json.loads(got["pairs"][0].data)
    assert [f.name for f in c.fields] == ["x_i", "y_i", "x_j", "y_j", "loop_err_px", "depth_err_m"]
    pts = np.frombuffer(bytes(c.data), "<f4").reshape(-1, 6)
    key = (meta["frame_i"], meta["frame_j"])
    np.testing.assert_array_equal(pts[:, :4], ours[key])
    assert c.header.frame_id == meta["frame_i"].split("/")[0] + "_cam0"
    assert c.header.stamp.sec * 10**9 + c.header.stamp.nanosec == int(meta["frame_i"].split("/")[2])
    assert (pts[:, 4] <= 2.0).all() and (np.abs(pts[:, 5]) <= 0.15).all()
    assert meta["dataset_entry"]["path"].startswith("pairs/") and meta["count"] == len(pts)
    node.destroy_node(), probe.destroy_node(), player.destroy_node()


def test_bad_messages_never_escape(ros, tmp_path):
    node = CorrespondenceGeneratorNode(parameter_overrides=[
        Parameter("trajectories", value=["A"]), Parameter("places", value=["A=X"]),
        Parameter("output_dir", value=str(tmp_path / "d")), Parameter("depth_info_topic", value="")])
    ex = make_executor("single")
    ex.add_node(node)
    pub = Node("bad")
    ex.add_node(pub)
    p = pub.create_publisher(Image, "/A/camera/image_raw", reliable_qos(10))
    bad = Image(height=10, width=10, encoding="weird", step=10, data=bytes(100))
    spin_until(ex, lambda: p.get_subscription_count() > 0, 5.0)
    p.publish(bad)
    node._guard(node._on_frame, "A", 1, {"image": bad, "info": None, "pose": None, "depth": None})
    time.sleep(0.1)
    ex.spin_once(timeout_sec=0.2)
    assert sum(node.errors.values()) >= 1 and node.gen.pairs == 0
    ex.shutdown()
    node.destroy_node(), pub.destroy_node()


def test_parameter_file_declares_every_parameter(ros):
    from icdc_ros.nodes.correspondence_generator import PARAMS

    params = load_parameter_file(REPO / "config" / "correspondence_generator.yaml", "correspondence_generator")
    assert {p.name for p in params} == set(PARAMS)
    node = CorrespondenceGeneratorNode(parameter_overrides=params)
    assert node.p["beta_m"] == 0.15 and isinstance(node.gen, CorrespondenceGenerator)
    node.destroy_node()
