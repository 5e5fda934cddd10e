"""localizer node, in process: the bag_player replays a held-out trajectory; the node's poses equal
the twin's (``icdc localize``) and are accurate against the truth; a checkpoint swap during replay
never mixes networks; bad input is reported, never a crash."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from icdc_ros.cli import main as icdc
from icdc_ros.data.poses_io import read_poses_txt
from icdc_ros.features.registry import build_extractor
from icdc_ros.localization.reference_map import build_reference_map, save_map
from icdc_ros.sfm.frames import load_trajectory
from icdc_ros.sfm.refine import MapConfig
from icdc_ros.sfm.report import pose_errors

rclpy = pytest.importorskip("rclpy")
from diagnostic_msgs.msg import DiagnosticArray  # noqa: E402
from geometry_msgs.msg import PoseWithCovarianceStamped  # noqa: E402
from rclpy.node import Node  # noqa: E402
from rclpy.parameter import Parameter  # noqa: E402
from std_msgs.msg import String  # noqa: E402

from icdc_ros.nodes.bag_player import BagPlayerNode, play  # noqa: E402
from icdc_ros.nodes.localizer import PARAMS, LocalizerNode  # noqa: E402
from icdc_ros.ros.convert import pose_cov_from_ros, stamp_from_ros  # noqa: E402
from icdc_ros.ros.node_base import load_parameter_file, make_executor, spin_until  # noqa: E402
from icdc_ros.ros.qos import latched_qos, reliable_qos  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
BAG = REPO / "bags" / "P1" / "P1_sunny"
TRAJ = "P1_sunny"
N_FRAMES = len(load_trajectory(BAG, images=False))  # frames of the committed trajectory
pytestmark = pytest.mark.timeout(150, method="thread")


@pytest.fixture(scope="module")
def sift_map(tmp_path_factory) -> Path:
    """Reference map of P1_sunny's even frames (truth poses, SIFT); odd frames are held out."""
    t = load_trajectory(BAG)
    mt = t.subset(np.arange(0, len(t), 2))
    m, rec = build_reference_map(mt, mt.T_gt, build_extractor("sift", max_keypoints=1024), "sift")
    return save_map(tmp_path_factory.mktemp("map") / "ref", m, rec, bags=[BAG])


def make_node(**params) -> LocalizerNode:
    """The node under test, subscribing reliably (every frame, as the twin; the default is best effort), to the
    committed bag's png camera images (sensor_msgs/CompressedImage)."""
    return LocalizerNode(parameter_overrides=[Parameter(k, value=v) for k, v in {"qos_profile": "reliable", "image_transport": "compressed", **params}.items()])


def run_node(node, extra_nodes=(), topics=("camera/image_raw", "camera/camera_info"), timeout=60.0, on_frame=None):
    got: dict[str, list] = {"pose": [], "diag": []}
    probe = Node("probe")
    probe.create_subscription(PoseWithCovarianceStamped, "/localization/pose", got["pose"].append, reliable_qos(200))
    probe.create_subscription(DiagnosticArray, "/diagnostics", got["diag"].append, reliable_qos(200))
    player = BagPlayerNode(parameter_overrides=[
        Parameter("bags", value=[str(BAG)]), Parameter("rate", value=0.0), Parameter("topics", value=list(topics)),
        Parameter("wait_for_subscribers", value=2), Parameter("qos_depth", value=60)])
    ex = make_executor("events")
    for n in (node, probe, player, *extra_nodes):
        ex.add_node(n)
    play(ex, player)
    assert spin_until(ex, lambda: len(node.results) + (0 if node.loc else 1) * N_FRAMES >= N_FRAMES and not node.busy, timeout)
    ex.shutdown()
    probe.destroy_node(), player.destroy_node()
    return got


def test_node_equals_twin_and_localizes_held_out_frames(ros, sift_map, tmp_path):
    twin = tmp_path / "twin"
    assert icdc(["localize", "--map", str(sift_map), "--bag", str(BAG), "--extractor", "sift", "--max-keypoints", "1024",
                 "--k", "5", "--out", str(twin)]) == 0
    node = make_node(map_dir=str(sift_map), trajectory=TRAJ, max_keypoints=1024, k=5)
    got = run_node(node)
    assert not node.errors and len(node.results) == N_FRAMES
    theirs = read_poses_txt(twin / "poses.txt")
    ours = {n: r.T_w_c for n, r, _ in node.results if r.ok}
    assert sorted(ours) == sorted(theirs) and len(got["pose"]) == len(ours)
    for n in ours:
        np.testing.assert_allclose(ours[n], theirs[n], atol=1e-6)  # poses.txt keeps 9 decimals
    # held-out (odd) frames against the truth: the issue's ≥ 80 % within 0.5 m and 5°
    t = load_trajectory(BAG, images=False)
    held = [t.names[i] for i in range(1, len(t), 2)]
    gt = dict(zip(t.names, t.T_gt))
    good = [n in ours and all(e[0] <= lim for e, lim in zip(pose_errors(ours[n][None], gt[n][None]), (0.5, 5.0)))
            for n in held]
    assert np.mean(good) >= 0.8, np.mean(good)
    # messages: stamp, frame, covariance positive definite; hloc export matches
    msg = got["pose"][0]
    T, cov = pose_cov_from_ros(msg)
    name = f"{TRAJ}/cam0/{stamp_from_ros(msg.header.stamp)}"
    assert msg.header.frame_id == "map" and name in ours
    np.testing.assert_allclose(T, ours[name], atol=1e-6)
    assert np.all(np.linalg.eigvalsh(cov) > 0) and np.sqrt(cov[0, 0]) < 0.5
    statuses = [s for d in got["diag"] for s in d.status if s.name.endswith("localizer")]
    kv = {v.key: v.value for v in statuses[0].values}
    assert {"inliers", "latency_total_ms", "network"} <= set(kv) and kv["network"] == "sift"
    summary = json.loads((twin / "summary.json").read_text())
    assert summary["localized"] == len(theirs) and (twin / "results_hloc.txt").read_text().count("\n") == len(theirs)
    node.destroy_node()


def _r2d2_checkpoints(tmp_path, official: Path) -> tuple[Path, Path]:
    """A = the official weights, B = the official weights slightly perturbed, saved in the project's
    checkpoint format (``{extractor, arch, state_dict}``, what ``load_r2d2`` reads)."""
    import torch

    from icdc_ros.features.r2d2 import load_r2d2

    net = load_r2d2(official, "cpu")
    g = torch.Generator().manual_seed(0)
    sd = {k: v + 0.05 * v.std() * torch.randn(v.shape, generator=g) if v.is_floating_point() and v.numel() > 1 else v
          for k, v in net.state_dict().items()}
    b = tmp_path / "B.pt"
    torch.save({"extractor": "r2d2", "arch": {"mchan": net.mchan, "dim": net.dim}, "state_dict": sd}, b)
    return official, b


def test_checkpoint_swap_never_mixes_networks(ros, r2d2_weights, tmp_path):
    import hashlib

    from icdc_ros.localization.localize import make_extractor
    from icdc_ros.localization.reference_map import network_id

    a, b = _r2d2_checkpoints(tmp_path, r2d2_weights)
    opts = '{"min_size": 200, "max_scale": 0.5}'  # one pyramid level at half size (200×100): fast on 2 cores
    t = load_trajectory(BAG)
    mt = t.subset(np.arange(0, 26, 4))  # 7 map images along the first half
    ex_a = make_extractor("r2d2", a, 256, opts)
    m, rec = build_reference_map(mt, mt.T_gt, ex_a, network_id("r2d2", a),
                                 MapConfig(extractor="r2d2", ratio=None, min_inliers=8, threshold_px=2.0))
    map_dir = save_map(tmp_path / "r2d2_map", m, rec, bags=[BAG])
    node = make_node(map_dir=str(map_dir), trajectory=TRAJ, extractor="r2d2", weights=str(a), extractor_options=opts,
                     max_keypoints=256, k=3, min_inliers=8)
    assert node.network == network_id("r2d2", a)
    trainer = Node("fake_trainer")
    pub = trainer.create_publisher(String, "/extractor/checkpoint", latched_qos())
    sha_b = hashlib.sha256(b.read_bytes()).hexdigest()
    sent = []

    def announce():  # after a few frames a bad checkpoint (the old pair is kept), once it was reported, B
        if len(node.results) >= 3 and not sent:
            pub.publish(String(data=json.dumps({"path": str(tmp_path / "missing.pt"), "step": 1, "sha256": "0" * 64})))
            sent.append(1)
        elif len(sent) == 1 and node.checkpoints:
            pub.publish(String(data=json.dumps({"path": str(b), "step": 2, "sha256": sha_b, "extractor": "r2d2"})))
            sent.append(2)
    trainer.create_timer(0.02, announce)
    run_node(node, [trainer], timeout=120.0)
    nets = [n for _, _, n in node.results]
    assert len(node.results) == N_FRAMES and nets[0] == network_id("r2d2", a) and nets[-1] == network_id("r2d2", b)
    assert nets == sorted(nets, key=lambda n: n != nets[0])  # one switch, never back
    assert [c["ok"] for c in node.checkpoints] == [False, True] and "keeping" in node.checkpoints[0]["message"]
    # after the swap the map's descriptors are B's own at the map keypoints: map and query from one network
    ex_b = make_extractor("r2d2", b, 256, opts)
    i = 2
    np.testing.assert_allclose(node.loc.map.descriptors[i], ex_b.describe(m.images[i], m.keypoints[i], m.scales[i]), atol=1e-5)
    assert not np.allclose(node.loc.map.descriptors[i], m.descriptors[i], atol=1e-3)
    assert node.loc.extractor is not ex_a and sum(r.ok for _, r, _ in node.results) >= 5
    node.destroy_node(), trainer.destroy_node()


def test_bad_input_is_reported_not_fatal(ros, sift_map, tmp_path):
    # a map that does not exist, and a map from another extractor: the node lives and reports
    empty = tmp_path / "empty"
    empty.mkdir()
    for overrides in ([Parameter("map_dir", value=str(empty))],
                      [Parameter("map_dir", value=str(sift_map)), Parameter("extractor", value="silk")]):
        node = LocalizerNode(parameter_overrides=[Parameter("trajectory", value=TRAJ), *overrides])
        assert node.loc is None and node.errors
        node.destroy_node()
    node = LocalizerNode(parameter_overrides=[Parameter("map_dir", value=str(sift_map)), Parameter("trajectory", value=TRAJ)])
    ex = make_executor("single")
    ex.add_node(node)
    node._on_checkpoint(String(data="not json"))
    node._on_checkpoint(String(data=json.dumps({"path": str(tmp_path / "nope.pt"), "step": 3})))
    assert spin_until(ex, lambda: not node.busy, 10.0)
    assert [c["ok"] for c in node.checkpoints] == [False, False] and node.network == "sift"
    res = node.loc.localize(np.zeros((100, 200), np.uint8), node.loc.map.cameras[0])
    assert not res.ok and "no features" in res.reason
    ex.shutdown()
    node.destroy_node()
    # swap_in_executor: the load happens inside the callback, so its outcome is known when it returns
    node = LocalizerNode(parameter_overrides=[Parameter("map_dir", value=str(sift_map)), Parameter("trajectory", value=TRAJ),
                                              Parameter("swap_in_executor", value=True)])
    node._on_checkpoint(String(data=json.dumps({"path": str(tmp_path / "nope.pt"), "step": 4})))
    assert not node.busy and [c["ok"] for c in node.checkpoints] == [False] and node.network == "sift"
    node.destroy_node()


def test_parameter_file_declares_every_parameter(ros):
    params = load_parameter_file(REPO / "config" / "localizer.yaml", "localizer")
    assert {p.name for p in params} == set(PARAMS)
