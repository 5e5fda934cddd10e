"""``live_view`` node: forwards the running pipeline's topics to a Foxglove live view
(``icdc_ros.view.LiveView``: WebSocket server on ``host:port``, optional MCAP ``record``).

Per trajectory (``<traj>/...`` relative to the node's namespace): ``camera/image_raw`` (raw or
compressed, ``image_transport``), ``camera/depth``, ``camera/camera_info``, ``camera/pose`` and
``ground_truth/pose`` — sensor streams, subscribed with ``qos_profile`` (best-effort by default, so
that any publisher matches). Graph-wide: ``correspondences`` (PointCloud2) with ``correspondences/pairs``
(String JSON; the two arrive on different topics, in either order, and are paired by frame i and match
count), ``extractor/checkpoint`` (latched), ``localization/pose`` and ``/diagnostics``. Decoding, the
image cache that pairs are drawn on and the pairing are ``icdc_ros.view.feed.Feeder``'s (a bag replay
feeds the view with it too). The node's own status goes to ``/diagnostics`` every
``diagnostics_period_s`` (messages sent, failed, skipped because nobody listened).
Images, depth, camera_info and poses are checked before they reach the view (``icdc_ros.ros.validate``);
a bad one is dropped and counted per kind (``fault_<kind>``), as is a message the Feeder fails on.
Stamps are not checked: the view shows what arrives, in any order.
"""
from __future__ import annotations

from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import PoseStamped, PoseWithCovarianceStamped
from rclpy.node import Node
from sensor_msgs.msg import CameraInfo, Image, PointCloud2
from std_msgs.msg import String

from icdc_ros.ros.image_transport import subscribe_image
from icdc_ros.ros.node_base import (ERROR, OK, WARN, Diagnostics, Param, Recent, above, at_least, declare_parameters,
                                    run_node, set_timer_period, stream_params, stream_qos, trajectory_topic)
from icdc_ros.ros.validate import DEPTH_ENCODINGS, check_camera_info, check_image, check_pose
from icdc_ros.ros.qos import latched_qos, reliable_qos
from icdc_ros.utils import InputError
from icdc_ros.view import DEFAULT_HOST, DEFAULT_PORT, LiveView, ViewConfig
from icdc_ros.view.feed import Feeder

NODE_NAME = "live_view"
D = ViewConfig()
PARAMS = {
    "host": Param(DEFAULT_HOST, "address the WebSocket server binds (another than 127.0.0.1 exposes the view "
                                "to the network)", read_only=True),
    "port": Param(DEFAULT_PORT, "WebSocket port (0 = any free port; -1 = no server, only record)", read_only=True),
    "record": Param("", "MCAP file to record the view's channels to (empty = no recording)", read_only=True),
    "overwrite": Param(False, "replace an existing record file", read_only=True),
    "trajectories": Param([], "trajectories to show (topics <traj>/camera/... under the node's namespace)",
                          read_only=True),
    "depth_near_m": Param(D.depth_near_m, "depth colour range: near end (m)", read_only=True, check=above(0.0)),
    "depth_far_m": Param(D.depth_far_m, "depth colour range: far end (m)", read_only=True, check=above(0.0)),
    "max_lines": Param(D.max_lines, "matches drawn per correspondence pair", read_only=True, check=at_least(0)),
    "covariance_sigma": Param(D.covariance_sigma, "localization ellipsoid radius in standard deviations",
                              read_only=True, check=above(0.0)),
    "image_cache": Param(300, "images kept to draw correspondence pairs on", read_only=True, check=at_least(0)),
    "cache_width": Param(320, "kept images are shrunk to at most this width (px)", read_only=True, check=at_least(16)),
    "queue_size": Param(10, "keep-last depth of the subscriptions", read_only=True, check=at_least(1)),
    "diagnostics_period_s": Param(2.0, "period of the node's /diagnostics status", check=above(0.0)),
    "executor": Param("single", "executor main() spins the node in: single | events (rclpy's EventsExecutor does not "
                                "stop on Ctrl-C here; the view's callbacks are light)", read_only=True),
    **stream_params(),
}
MAX_ERRORS = 100  # error texts kept (the newest)
CHECKS = {"image": check_image, "depth": lambda m: check_image(m, DEPTH_ENCODINGS, "depth"),
          "camera_info": check_camera_info, "pose": check_pose, "truth": check_pose, "localized": check_pose}


class LiveViewNode(Node):
    def __init__(self, node_name: str = NODE_NAME, **kwargs):
        super().__init__(node_name, **kwargs)
        self.diagnostics = Diagnostics(self)
        self.p = p = declare_parameters(self, PARAMS, self._on_parameters, self.diagnostics)
        self.errors: Recent = Recent(MAX_ERRORS)
        self.view: LiveView | None = None
        self.feed: Feeder | None = None
        try:
            cfg = ViewConfig(depth_near_m=float(p["depth_near_m"]), depth_far_m=float(p["depth_far_m"]),
                             max_lines=int(p["max_lines"]), covariance_sigma=float(p["covariance_sigma"]))
            port = int(p["port"])
            self.view = LiveView(p["host"], None if port < 0 else port, p["record"] or None, cfg, bool(p["overwrite"]))
            self.feed = Feeder(self.view, int(p["image_cache"]), int(p["cache_width"]))
            self.get_logger().info(f"live view: {self.view.url or 'no server'}"
                                   + (f", recording {p['record']}" if p["record"] else ""))
        except InputError as exc:
            self.errors.append(str(exc))
            self.get_logger().error(str(exc))
        q = stream_qos(p, int(p["queue_size"]))
        for t in p["trajectories"]:
            subscribe_image(self, trajectory_topic(t, "camera/image_raw"), lambda m, t=t: self._guard("image", t, m), q,
                            p["image_transport"], self._fault)
            for cls, name, kind in ((Image, "camera/depth", "depth"), (CameraInfo, "camera/camera_info", "camera_info"),
                                    (PoseStamped, "camera/pose", "pose"), (PoseStamped, "ground_truth/pose", "truth")):
                self.create_subscription(cls, trajectory_topic(t, name), lambda m, t=t, k=kind: self._guard(k, t, m), q)
        r = reliable_qos(int(p["queue_size"]))
        self.create_subscription(PointCloud2, "correspondences", lambda m: self._guard("cloud", m), r)
        self.create_subscription(String, "correspondences/pairs", lambda m: self._guard("pair", m.data), r)
        self.create_subscription(String, "extractor/checkpoint",
                                 lambda m: self._guard("checkpoint", m.data, self._stamp_now()), latched_qos())
        self.create_subscription(PoseWithCovarianceStamped, "localization/pose", lambda m: self._guard("localized", m), r)
        self.create_subscription(DiagnosticArray, "/diagnostics",
                                 lambda m: self._guard("diagnostics", m, self._stamp_now()), reliable_qos(50))
        self.timer = self.create_timer(float(p["diagnostics_period_s"]), self._report)

    def _on_parameters(self, changed: dict) -> None:
        if "diagnostics_period_s" in changed:
            set_timer_period(self.timer, float(changed["diagnostics_period_s"]))

    def _guard(self, kind: str, *args) -> None:
        """``Feeder.<kind>(*args)``; one bad message never stops the view."""
        if self.feed is None:
            return
        check = CHECKS.get(kind)
        fault = check(args[-1]) if check is not None else None
        if fault is not None:
            return self._fault(fault.kind, f"{kind}: {fault.reason}; dropped")
        try:
            getattr(self.feed, kind)(*args)
        except Exception as exc:  # noqa: BLE001
            self._fault(type(exc).__name__, f"{kind}: {type(exc).__name__}: {exc}")

    def _fault(self, kind: str, message: str) -> None:
        self.errors.append(message)
        self.diagnostics.fault(kind, message)

    def _stamp_now(self) -> int:
        return int(self.get_clock().now().nanoseconds)

    # --- own status ----------------------------------------------------------------------------
    def _report(self) -> None:
        if self.view is None:
            self.diagnostics.publish(ERROR, "; ".join(self.errors)[:300] or "no view")
            return
        st = self.view.stats()
        failed = sum(st["failed"].values())
        values = {"url": self.view.url or "", "record": self.p["record"], "sent": sum(st["sent"].values()),
                  "failed": failed, "skipped": st["skipped"], "channels": len(self.view.topics),
                  "pairs_without_images": self.feed.pairs_without_images, "dropped_pending": self.feed.dropped_pending,
                  "errors": len(self.errors)}
        level = WARN if failed or self.errors else OK
        self.diagnostics.publish(level, self.errors[-1][:300] if self.errors else f"serving {self.view.url or '-'}",
                                 values)

    def close(self) -> None:
        """Stop the server and finish the recording (also done by destroy_node)."""
        if self.view is not None:
            self.view.close()

    def destroy_node(self) -> None:
        self.close()
        super().destroy_node()


def main(args=None) -> None:
    """``ros2 run icdc_ros live_view --ros-args --params-file config/live_view.yaml``; then open
    ws://localhost:8765 in Foxglove (docs/live_view.md)."""
    run_node(LiveViewNode, args, default_executor="single", on_exit=lambda node: node.close())


if __name__ == "__main__":
    main()
