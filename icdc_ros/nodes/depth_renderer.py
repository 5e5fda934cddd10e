"""``depth_renderer`` node: per trajectory, image + camera_info + pose (approximate sync by stamp) →
z-depth rendered by the frame's designated NeRF block (``icdc_ros.nerf.render.load_renderer``, the same
call as its twin ``icdc render-depth``), published as 32FC1 on ``camera/depth`` with the image's header and
the intrinsics at the render scale on ``camera/depth/camera_info``; /diagnostics with per-frame latency.
A pose outside every block publishes an all-NaN depth and a WARN status."""
from __future__ import annotations

import time

from rclpy.node import Node
from sensor_msgs.msg import CameraInfo, Image
from geometry_msgs.msg import PoseStamped

from icdc_ros.data import bagio
from icdc_ros.nerf.render import load_renderer
from icdc_ros.ros import convert
from icdc_ros.ros.node_base import ERROR, OK, WARN, Diagnostics, Param, declare_parameters, run_node
from icdc_ros.ros.qos import reliable_qos
from icdc_ros.ros.sync import TimeSynchronizer
from icdc_ros.utils import InputError

NODE_NAME = "depth_renderer"
PARAMS = {
    "nerf_dir": Param("", "NERF_DIR written by icdc train-nerf"),
    "trajectories": Param([], "trajectory names to serve (topics /<traj>/camera/...); empty = every one in nerf_dir"),
    "render_scale": Param(0.5, "render scale of the depth image (e.g. 0.5 or 0.25 on CPU); intrinsics scaled alike"),
    "slop_s": Param(0.005, "approximate-sync tolerance between image, camera_info and pose stamps"),
    "queue_size": Param(10, "per-topic sync queue and QoS depth"),
}


class DepthRendererNode(Node):
    def __init__(self, node_name: str = NODE_NAME, **kwargs):
        super().__init__(node_name, **kwargs)
        self.p = declare_parameters(self, PARAMS)
        self.diagnostics = Diagnostics(self)
        self.rendered = 0
        self.latencies_ms: list[float] = []
        self.errors: list[str] = []
        self.renderers, self.pubs, self.syncs = {}, {}, {}
        try:
            nerf = self.p["nerf_dir"]
            if not nerf:
                raise InputError("parameter nerf_dir is empty")
            trajs = self.p["trajectories"] or sorted(p.parent.name for p in __import__("pathlib").Path(nerf).glob("*/blocks.json"))
            if not trajs:
                raise InputError(f"{nerf}: no trajectories (no */blocks.json)")
            for t in trajs:
                self.renderers[t] = load_renderer(nerf, t)
        except InputError as exc:
            self.errors.append(str(exc))
            self.get_logger().error(str(exc))
        q = reliable_qos(int(self.p["queue_size"]))
        for t in self.renderers:
            self.pubs[t] = (self.create_publisher(Image, bagio.topic(t, "camera/depth"), q),
                            self.create_publisher(CameraInfo, bagio.topic(t, "camera/depth/camera_info"), q))
            sync = TimeSynchronizer(("image", "info", "pose"), lambda s, m, t=t: self._on_frame(t, s, m),
                                    slop_ns=int(float(self.p["slop_s"]) * 1e9), queue_size=int(self.p["queue_size"]))
            self.syncs[t] = sync
            for slot, kind, cls in (("image", "camera/image_raw", Image), ("info", "camera/camera_info", CameraInfo),
                                    ("pose", "camera/pose", PoseStamped)):
                self.create_subscription(cls, bagio.topic(t, kind), lambda m, s=slot, y=sync: y.add(
                    s, convert.header_stamp_ns(m.header), m), q)
        self._report(OK if not self.errors else ERROR, "; ".join(self.errors) or "ready")

    def _on_frame(self, traj: str, stamp_ns: int, msgs: dict) -> None:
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
    from icdc_ros.nerf.train import threads_from_env

    threads_from_env()
    run_node(DepthRendererNode, args, default_executor="events")


if __name__ == "__main__":
    main()
