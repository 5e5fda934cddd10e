"""depth_renderer node: frames replayed by bag_player (in-process, one executor) come back as 32FC1 depth
on camera/depth equal to the offline twin's (load_renderer(...).render_depth, as icdc render-depth),
with scaled intrinsics on camera/depth/camera_info and diagnostics with latency. Tiny block, seconds of
training (the TEST truth-derived map)."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from icdc_ros.nerf.config import NerfConfig

rclpy = pytest.importorskip("rclpy")
from rclpy.node import Node  # noqa: E402
from rclpy.parameter import Parameter  # noqa: E402

from icdc_ros.data import bagio  # noqa: E402
from icdc_ros.ros import convert  # noqa: E402
from icdc_ros.ros.node_base import make_executor, spin_until  # noqa: E402
from icdc_ros.ros.qos import reliable_qos  # noqa: E402
from icdc_ros.ros.types import msg_class  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
BAG = REPO / "bags" / "P1" / "P1_sunny"
TINY = NerfConfig(hash_levels=4, hash_log2_size=9, hidden=16, grid_resolution=16, rays_per_step=128,
                  depth_rays_per_step=64, n_candidates=16, n_fine=8, max_tries=1, keypoint_error_threshold_m=1e3)
pytestmark = pytest.mark.timeout(240, method="thread")


@pytest.fixture(scope="module")
def nerf_dir(tmp_path_factory) -> Path:
    from icdc_ros.evaluation.truth_map import write_truth_map
    from icdc_ros.nerf.train import train

    root = tmp_path_factory.mktemp("nerf_node")
    write_truth_map([BAG], root / "map", per_frame=100)
    mans = train([BAG], root / "map", root / "nerf", TINY, 0.1, holdout_every=5)
    assert all(m["status"] == "trained" for m in mans)
    return root / "nerf"


class Recorder(Node):
    def __init__(self, traj: str):
        super().__init__("depth_recorder")
        self.depth, self.info, self.diag = [], [], []
        q = reliable_qos(100)
        self.create_subscription(msg_class(bagio.IMAGE), bagio.topic(traj, "camera/depth"), self.depth.append, q)
        self.create_subscription(msg_class(bagio.CAMERA_INFO), bagio.topic(traj, "camera/depth/camera_info"),
                                 self.info.append, q)
        self.create_subscription(msg_class("diagnostic_msgs/msg/DiagnosticArray"), "/diagnostics", self.diag.append, q)


def test_node_publishes_depth_equal_to_offline_twin(nerf_dir):
    from icdc_ros.nerf.render import load_renderer
    from icdc_ros.nodes.bag_player import BagPlayerNode
    from icdc_ros.nodes.depth_renderer import DepthRendererNode
    from icdc_ros.sfm.frames import load_trajectory

    traj = "P1_sunny"
    scale = 0.25
    rclpy.init()
    try:
        renderer = DepthRendererNode(parameter_overrides=[
            Parameter("nerf_dir", value=str(nerf_dir)), Parameter("render_scale", value=scale),
            Parameter("queue_size", value=50), Parameter("qos_profile", value="reliable"),  # every frame
            Parameter("image_transport", value="compressed")])  # the committed bag's png camera images
        rec = Recorder(traj)
        player = BagPlayerNode(parameter_overrides=[
            Parameter("bags", value=[str(BAG)]), Parameter("rate", value=0.0), Parameter("qos_depth", value=50),
            Parameter("topics", value=["camera/image_raw", "camera/camera_info", "camera/pose"]),
            Parameter("wait_for_subscribers", value=3), Parameter("publish_clock", value=False)])
        ex = make_executor("single")
        for n in (renderer, rec, player):
            ex.add_node(n)
        n_frames = len(load_trajectory(BAG, images=False))
        assert spin_until(ex, lambda: len(rec.depth) >= n_frames, timeout_s=150)
        ex.shutdown()
        for n in (renderer, rec, player):
            n.destroy_node()
    finally:
        rclpy.shutdown()
    twin = load_renderer(nerf_dir, traj)
    tr = load_trajectory(BAG, images=False)
    poses = dict(zip(tr.stamps_ns.tolist(), tr.T_w_c))
    cam = tr.camera.scaled(scale)
    for msg, info in list(zip(rec.depth, rec.info))[::7]:
        stamp = convert.header_stamp_ns(msg.header)
        assert msg.encoding == "32FC1" and msg.header.frame_id == f"{traj}_cam0"
        got = convert.image_from_ros(msg)
        want = twin.render_depth(poses[stamp], cam, bagio.frame_identity(traj, "cam0", stamp))
        assert got.shape == (cam.height, cam.width)
        np.testing.assert_array_equal(np.isnan(got), np.isnan(want))
        np.testing.assert_allclose(got[np.isfinite(got)], want[np.isfinite(want)], rtol=0, atol=1e-5)
        assert np.isfinite(got).mean() > 0.2
        c = convert.camera_from_ros(info)
        assert (c.width, c.height) == (cam.width, cam.height) and c.fx == pytest.approx(cam.fx)
    stats = [s for d in rec.diag for s in d.status if s.name.endswith("depth_renderer")]
    assert any(kv.key == "latency_ms" for s in stats for kv in s.values)


def test_node_bad_nerf_dir_reports_error(tmp_path):
    from icdc_ros.nodes.depth_renderer import DepthRendererNode

    rclpy.init()
    try:
        node = DepthRendererNode(parameter_overrides=[Parameter("nerf_dir", value=str(tmp_path / "missing"))])
        assert node.errors and not node.renderers
        node.destroy_node()
    finally:
        rclpy.shutdown()
