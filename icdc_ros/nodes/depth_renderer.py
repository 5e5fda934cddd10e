"""``depth_renderer`` node: per trajectory, image + camera_info + pose (approximate sync by stamp) →
z-depth rendered by the frame's designated NeRF block (``icdc_ros.nerf.render.load_renderer``, the same
call as its twin ``icdc render-depth``), published as 32FC1 on ``camera/depth`` with the image's header and
the intrinsics at the render scale on ``camera/depth/camera_info``; /diagnostics with per-frame latency.
A pose outside every block publishes an all-NaN depth and a WARN status.

Bad input publishes nothing for its frame and is counted (``Diagnostics.fault``, ``fault_<kind>`` on
/diagnostics): images, camera_info and poses are checked on arrival (``icdc_ros.ros.validate``: encoding,
size, empty data, NaN or non-unit poses, unusable K, stamps repeated or out of order per stream), a
camera_info whose size is not its image's when the frame completes, and a render that raises.
Latencies kept for the median are the newest ``LATENCY_WINDOW``.

Topics are ``<traj>/camera/...`` relative to the node's namespace (it serves several trajectories);
subscriptions use ``qos_profile`` (best-effort by default) and images arrive over ``image_transport``."""
from __future__ import annotations

import time

from rclpy.node import Node
from sensor_msgs.msg import CameraInfo, Image
from geometry_msgs.msg import PoseStamped
from pathlib import Path

from icdc_ros.data import bagio
from icdc_ros.nerf.render import load_renderer
from icdc_ros.ros import convert
from icdc_ros.ros.image_transport import UNDECODABLE, subscribe_image
from icdc_ros.ros.node_base import (ERROR, OK, WARN, CheckedSync, Diagnostics, Param, Recent, above, at_least,
                                    declare_parameters, run_node, stream_params, stream_qos, trajectory_topic)
from icdc_ros.ros.validate import check_camera_info, check_image, check_pose
from icdc_ros.ros.qos import reliable_qos
from icdc_ros.data.sync import TimeSynchronizer
from icdc_ros.utils import InputError

NODE_NAME = "depth_renderer"
PARAMS = {
    "nerf_dir": Param("", "NERF_DIR written by icdc train-nerf", read_only=True),
    "trajectories": Param([], "trajectory names to serve (topics <traj>/camera/... under the node's namespace); "
                              "empty = every one in nerf_dir", read_only=True),
    "render_scale": Param(0.5, "render scale of the depth image (e.g. 0.5 or 0.25 on CPU); intrinsics scaled alike",
                          check=above(0.0)),
    "slop_s": Param(0.005, "approximate-sync tolerance between image, camera_info and pose stamps", check=at_least(0.0)),
    "queue_size": Param(10, "per-topic sync queue and QoS depth", read_only=True, check=at_least(1)),
    **stream_params(),
}
LATENCY_WINDOW = 1000  # newest per-frame latencies kept (median on /diagnostics)
MAX_ERRORS = 100


class DepthRendererNode(Node):
    def __init__(self, node_name: str = NODE_NAME, **kwargs):
        super().__init__(node_name, **kwargs)
        self.diagnostics = Diagnostics(self)
        self.p = declare_parameters(self, PARAMS, self._on_parameters, self.diagnostics)
        self.rendered = 0
        self.latencies_ms: Recent = Recent(LATENCY_WINDOW)
        self.errors: Recent = Recent(MAX_ERRORS)
        self.renderers, self.pubs, self.syncs = {}, {}, {}
        try:
            nerf = self.p["nerf_dir"]
            if not nerf:
                raise InputError("parameter nerf_dir is empty")
            trajs = self.p["trajectories"] or sorted(p.parent.name for p in Path(nerf).glob("*/blocks.json"))
            if not trajs:
                raise InputError(f"{nerf}: no trajectories (no */blocks.json)")
            for t in trajs:
                self.renderers[t] = load_renderer(nerf, t)
        except InputError as exc:
            self.errors.append(str(exc))
            self.get_logger().error(str(exc))
        q_out = reliable_qos(int(self.p["queue_size"]))
        q_in = stream_qos(self.p, int(self.p["queue_size"]))
        for t in self.renderers:
            self.pubs[t] = (self.create_publisher(Image, trajectory_topic(t, "camera/depth"), q_out),
                            self.create_publisher(CameraInfo, trajectory_topic(t, "camera/depth/camera_info"), q_out))
            sync = TimeSynchronizer(("image", "info", "pose"), lambda s, m, t=t: self._on_frame(t, s, m),
                                    slop_ns=int(float(self.p["slop_s"]) * 1e9), queue_size=int(self.p["queue_size"]))
            self.syncs[t] = sync
            add = CheckedSync(self.diagnostics, sync, t, {"image": check_image, "info": check_camera_info,
                                                         "pose": check_pose}).add
            subscribe_image(self, trajectory_topic(t, "camera/image_raw"), lambda m, a=add: a("image", m), q_in,
                            self.p["image_transport"], self.diagnostics.fault)
            self.create_subscription(CameraInfo, trajectory_topic(t, "camera/camera_info"), lambda m, a=add: a("info", m),
                                     q_in)
            self.create_subscription(PoseStamped, trajectory_topic(t, "camera/pose"), lambda m, a=add: a("pose", m), q_in)
        self._report(OK if not self.errors else ERROR, "; ".join(self.errors) or "ready")

    def _on_parameters(self, changed: dict) -> None:
        if "slop_s" in changed:
            for sync in self.syncs.values():
                sync.slop_ns = int(float(changed["slop_s"]) * 1e9)

    @property
    def undecodable(self) -> int:
        """Compressed images that did not decode (dropped)."""
        return self.diagnostics.faults.get(UNDECODABLE, 0)

    def _on_frame(self, traj: str, stamp_ns: int, msgs: dict) -> None:
        image = msgs["image"]
        fault = check_camera_info(msgs["info"], image.width, image.height)
        if fault is not None:
            self.diagnostics.fault(fault.kind, f"{traj}: {fault.reason}; frame dropped")
            return
        try:
            self._render(traj, msgs)
        except Exception as exc:  # noqa: BLE001 — one frame that fails to render never stops the node
            self.errors.append(f"{traj} frame at {stamp_ns}: {type(exc).__name__}: {exc}")
            self.diagnostics.fault("render_failed", self.errors[-1])

    def _render(self, traj: str, msgs: dict) -> None:
        t0 = time.perf_counter()
        r = self.renderers[traj]
        cam = convert.camera_from_ros(msgs["info"]).scaled(float(self.p["render_scale"]))
        frame = bagio.frame_identity(traj, "cam0", convert.header_stamp_ns(msgs["image"].header))
        depth = r.render_depth(convert.pose_from_ros(msgs["pose"]), cam, frame)
        header = msgs["image"].header
        img = convert.image_to_ros(depth, convert.header_stamp_ns(header), header.frame_id)
        info = convert.camera_info_to_ros(cam, convert.header_stamp_ns(header), header.frame_id)
        self.pubs[traj][0].publish(img)
        self.pubs[traj][1].publish(info)
        self.rendered += 1
        ms = 1e3 * (time.perf_counter() - t0)
        self.latencies_ms.append(ms)
        level, msg = (WARN, r.last_status) if r.last_status else (OK, "rendering")
        self._report(level, msg, {"frame": frame, "block": r.last_block or "none", "latency_ms": f"{ms:.1f}"})

    def _report(self, level, message: str, extra: dict | None = None) -> None:
        lat = sorted(self.latencies_ms)
        values = {"frames_rendered": self.rendered, "render_scale": self.p["render_scale"],
                  "latency_median_ms": f"{lat[len(lat) // 2]:.1f}" if lat else "nan",
                  "trajectories": ",".join(self.renderers), **(extra or {})}
        self.diagnostics.publish(level, message, values)


def main(args=None) -> None:
    """``ros2 run icdc_ros depth_renderer --ros-args --params-file config/depth_renderer.yaml``."""
    from icdc_ros.nerf.config import threads_from_env

    threads_from_env()
    run_node(DepthRendererNode, args, default_executor="events")


if __name__ == "__main__":
    main()
