"""``correspondence_generator`` node: depth + pose (+ image) of every configured trajectory in,
training pairs with iCDC correspondences out (docs/design.md §4, §5); twin: ``icdc correspondences``.

Per trajectory it subscribes ``<traj>/<image_topic>``, ``camera_info``, ``<pose_topic>``,
``<depth_topic>`` (32FC1 z-depth, NaN invalid) and optionally ``<depth_info_topic>`` (depth camera at
render scale; empty = the image's), synchronised by header stamp — names relative to the node's
namespace, QoS ``qos_profile`` (best-effort by default), images over ``image_transport``. Each frame goes to the library
object :class:`icdc_ros.correspondence.generate.CorrespondenceGenerator` (streaming pair rule, spatial
index bounded by space, atomic dataset writes) — the same object the twin runs. Each written pair
is published on ``correspondences`` (PointCloud2, float32 ``x_i y_i x_j y_j loop_err_px depth_err_m``,
header = frame I's stamp, frame_id ``<traj_i>_cam0``) and ``correspondences/pairs`` (String JSON), relative
to the namespace (``/correspondences`` at the root).
A trajectory's place comes from ``places`` (``TRAJ=PLACE``) or from its latched ``domain`` topic
(frames wait for it, bounded). Open visits are decided once no frame came for ``flush_idle_s``.
No exception leaves a callback: failures are counted and reported on ``/diagnostics``.
Bad input is dropped before the synchroniser and counted per kind (``errors`` = the node's
``Diagnostics.faults``): images, depth (32FC1), camera_info and poses are checked on arrival
(``icdc_ros.ros.validate``, stamps per stream in order), and a completed frame whose camera_info size is
not its image's (or the depth's, for ``depth_info``) is dropped.
"""
from __future__ import annotations

import json
import time
from collections import deque

import numpy as np
from rclpy.node import Node
from sensor_msgs.msg import CameraInfo, Image, PointCloud2, PointField
from geometry_msgs.msg import PoseStamped
from std_msgs.msg import String

from icdc_ros.correspondence.generate import CorrespondenceGenerator, GeneratedPair, frame_from_messages
from icdc_ros.correspondence.sources import DenseDepthSource
from icdc_ros.geometry.training_stream import TrainingRule
from icdc_ros.ros.convert import stamp_to_ros
from icdc_ros.ros.image_transport import subscribe_image
from icdc_ros.ros.node_base import (ERROR, OK, UNMATCHED, WARN, CheckedSync, Diagnostics, Param, above, at_least,
                                    declare_parameters, run_node, set_timer_period, stream_params, stream_qos,
                                    trajectory_topic)
from icdc_ros.ros.validate import DEPTH_ENCODINGS, check_camera_info, check_image, check_pose
from icdc_ros.ros.qos import latched_qos, reliable_qos
from icdc_ros.data.sync import TimeSynchronizer

NODE_NAME = "correspondence_generator"
_R = TrainingRule()
PARAMS = {
    "trajectories": Param([], "trajectory names (topics <traj>/... under the node's namespace) to subscribe",
                          read_only=True),
    "places": Param([], "TRAJ=PLACE entries; a trajectory not listed takes its place from its latched domain topic",
                    read_only=True),
    "output_dir": Param("correspondences", "dataset directory (docs/design.md §5) the pairs are written to", read_only=True),
    "image_topic": Param("camera/image_raw", "image topic under <traj>/", read_only=True),
    "camera_info_topic": Param("camera/camera_info", "camera_info of the image under <traj>/", read_only=True),
    "pose_topic": Param("camera/pose", "pose topic (PoseStamped T_w_c in map) under <traj>/", read_only=True),
    "depth_topic": Param("camera/depth", "32FC1 z-depth topic under <traj>/ (ground_truth/depth for the oracle)",
                         read_only=True),
    "depth_info_topic": Param("camera/depth/camera_info", "camera_info of the depth (render scale); '' = the image's",
                              read_only=True),
    "source_name": Param("nerf", "source recorded with each pair: nerf (depth_renderer) | truth (ground_truth/depth) | depth",
                         read_only=True),
    "sync_slop_s": Param(0.0, "stamp tolerance of the synchroniser (0 = exact stamps)", check=at_least(0.0)),
    "alpha_px": Param(2.0, "loop-consistency threshold (px)", read_only=True),
    "beta_m": Param(0.15, "depth-consistency threshold (m)", read_only=True),
    "edge_ratio": Param(0.0, "drop depth pixels whose 3x3 max/min depth exceeds this (0 = keep all; 1.2 measured; never for truth)",
                        read_only=True),
    "ref_spacing_m": Param(_R.ref_spacing_m, "reference keyframes this far apart along each trajectory (m)", read_only=True),
    "max_distance_m": Param(_R.max_distance_m, "query frames within this distance of the reference (m)", read_only=True),
    "max_angle_deg": Param(_R.max_angle_deg, "and within this viewing-angle difference (deg)", read_only=True),
    "per_visit": Param(_R.per_visit, "at most this many query frames per trajectory loop (visit)", read_only=True),
    "query_spacing_m": Param(_R.query_spacing_m, "query frames of one visit at least this far apart (m)", read_only=True),
    "visit_gap_s": Param(_R.visit_gap_s, "a stamp gap longer than this starts a new visit (s)", read_only=True),
    "min_intra_baseline_m": Param(_R.min_intra_baseline_m, "intra pairs closer than this are near-duplicates (m)",
                                  read_only=True),
    "cell_m": Param(_R.cell_m, "spatial index cell size (m)", read_only=True),
    "max_frames_per_cell": Param(_R.max_frames_per_cell, "frames kept per trajectory per cell, the oldest evicted (memory bounded by space)",
                                 read_only=True, check=at_least(1)),
    "flush_idle_s": Param(2.0, "decide open visits after this long without frames (<= 0: only at shutdown)"),
    "qos_depth": Param(30, "keep-last depth of the subscriptions", read_only=True, check=at_least(1)),
    "diagnostics_period_s": Param(2.0, "period of the /diagnostics status", check=above(0.0)),
    "executor": Param("events", "executor main() spins the node in: events | single", read_only=True),
    **stream_params(),
}
FIELDS = ("x_i", "y_i", "x_j", "y_j", "loop_err_px", "depth_err_m")
MAX_PENDING = 200  # frames per trajectory waiting for the domain topic


def correspondences_cloud(p: GeneratedPair) -> PointCloud2:
    """PointCloud2 of a pair (docs/design.md §4): N points, float32 fields x_i y_i x_j y_j loop_err_px depth_err_m."""
    r = p.result
    data = np.concatenate([r.matches, r.loop_err_px[:, None], r.depth_err_m[:, None]], 1).astype("<f4")
    msg = PointCloud2()
    msg.header.stamp = stamp_to_ros(p.frame_i.stamp_ns)
    msg.header.frame_id = f"{p.frame_i.traj}_{p.frame_i.name.split('/')[1]}"
    msg.height, msg.width = 1, len(data)
    msg.fields = [PointField(name=n, offset=4 * k, datatype=PointField.FLOAT32, count=1) for k, n in enumerate(FIELDS)]
    msg.is_bigendian, msg.point_step, msg.row_step, msg.is_dense = False, 24, 24 * len(data), True
    msg.data = data.tobytes()
    return msg


class CorrespondenceGeneratorNode(Node):
    def __init__(self, node_name: str = NODE_NAME, **kwargs):
        super().__init__(node_name, **kwargs)
        self.diagnostics = Diagnostics(self)
        self.p = p = declare_parameters(self, PARAMS, self._on_parameters, self.diagnostics)
        self.errors: dict[str, int] = self.diagnostics.faults  # faults per kind
        self.published = 0
        self.frames_in = 0
        self.flushed = False
        self._last_frame_t = None
        rule = TrainingRule(**{k: type(getattr(_R, k))(p[k]) for k in vars(_R)})
        edges = None if p["source_name"] == "truth" else (float(p["edge_ratio"]) or None)
        self.gen = CorrespondenceGenerator(p["output_dir"], DenseDepthSource(
            p["source_name"], None, p["alpha_px"], p["beta_m"], edge_ratio=edges), rule)
        self.gen.warm_up()  # the kernel's one-time compile happens before the stream, not at its first pair
        self.places: dict[str, str] = {}
        for e in p["places"]:
            traj, _, place = str(e).partition("=")
            self.places[traj] = place
        self.pending: dict[str, deque] = {}
        self.pub_cloud = self.create_publisher(PointCloud2, "correspondences", reliable_qos(10))
        self.pub_pairs = self.create_publisher(String, "correspondences/pairs", reliable_qos(10))
        self.syncs = {}
        checks = {"image": check_image, "info": check_camera_info, "pose": check_pose, "depth_info": check_camera_info,
                  "depth": lambda m: check_image(m, DEPTH_ENCODINGS, "depth")}
        q = stream_qos(p, int(p["qos_depth"]))
        for traj in p["trajectories"]:
            slots = {"image": (Image, p["image_topic"]), "info": (CameraInfo, p["camera_info_topic"]),
                     "pose": (PoseStamped, p["pose_topic"]), "depth": (Image, p["depth_topic"])}
            if p["depth_info_topic"]:
                slots["depth_info"] = (CameraInfo, p["depth_info_topic"])
            sync = TimeSynchronizer(list(slots), lambda st, msgs, t=traj: self._guard(self._on_frame, t, st, msgs),
                                    slop_ns=int(float(p["sync_slop_s"]) * 1e9), queue_size=int(p["qos_depth"]))
            self.syncs[traj] = sync
            entrance = CheckedSync(self.diagnostics, sync, traj, checks)
            for slot, (cls, name) in slots.items():
                def add(m, s=slot, y=entrance):
                    self._guard(y.add, s, m)
                if slot == "image":  # the camera image may arrive compressed; depth stays 32FC1 raw
                    subscribe_image(self, trajectory_topic(traj, name), add, q, p["image_transport"], self._count_error)
                else:
                    self.create_subscription(cls, trajectory_topic(traj, name), add, q)
            if traj not in self.places:
                self.pending[traj] = deque(maxlen=MAX_PENDING)
                self.create_subscription(String, trajectory_topic(traj, "domain"),
                                         lambda m, t=traj: self._guard(self._on_domain, t, m), latched_qos())
        self._diag_timer = self.create_timer(max(float(p["diagnostics_period_s"]), 0.1), lambda: self._guard(self._tick))
        self.get_logger().info(f"{len(self.syncs)} trajectories, writing to {p['output_dir']}")

    def _on_parameters(self, changed: dict) -> None:
        if "sync_slop_s" in changed:
            for sync in self.syncs.values():
                sync.slop_ns = int(float(changed["sync_slop_s"]) * 1e9)
        if "diagnostics_period_s" in changed:
            set_timer_period(self._diag_timer, float(changed["diagnostics_period_s"]))

    # --- callbacks (never raise) -------------------------------------------------------------------
    def _count_error(self, kind: str, message: str) -> None:
        self.diagnostics.fault(kind, message)

    def _guard(self, fn, *args) -> None:
        try:
            fn(*args)
        except Exception as exc:  # noqa: BLE001 — the node must not die on one bad message
            self.diagnostics.fault(type(exc).__name__, f"{fn.__name__}: {exc}")

    def _on_domain(self, traj: str, msg) -> None:
        place = str(json.loads(msg.data).get("place", ""))
        self.places[traj] = place
        pending = self.pending.pop(traj, deque())
        for frame in pending:
            frame.place = place
            self._process(frame)

    def _on_frame(self, traj: str, stamp_ns: int, msgs: dict) -> None:
        image, depth = msgs["image"], msgs["depth"]
        fault = check_camera_info(msgs["info"], image.width, image.height)
        if fault is None and "depth_info" in msgs:
            fault = check_camera_info(msgs["depth_info"], depth.width, depth.height)
        elif fault is None and (depth.width, depth.height) != (image.width, image.height):
            fault = check_camera_info(msgs["info"], depth.width, depth.height)
        if fault is not None:
            self.diagnostics.fault(fault.kind, f"{traj}: {fault.reason}; frame dropped")
            return
        self.frames_in += 1
        self._last_frame_t = time.monotonic()
        frame = frame_from_messages(traj, self.places.get(traj, ""), stamp_ns, msgs["image"], msgs["info"], msgs["pose"],
                                    msgs["depth"], msgs.get("depth_info"))
        if traj not in self.places:
            if len(self.pending[traj]) == MAX_PENDING:
                self.diagnostics.fault("dropped_waiting_for_domain", f"{traj}: more than {MAX_PENDING} frames "
                                       "waiting for the domain topic; the oldest dropped")
            self.pending[traj].append(frame)
            return
        self._process(frame)

    def _process(self, frame) -> None:
        self.flushed = False
        self._publish(self.gen.add(frame))

    def _publish(self, pairs: list[GeneratedPair]) -> None:
        for p in pairs:
            self.pub_cloud.publish(correspondences_cloud(p))
            e = p.entry
            self.pub_pairs.publish(String(data=json.dumps({
                "frame_i": e["frame_i"], "frame_j": e["frame_j"], "intra": e["intra"], "count": e["count"],
                "valid_ratio": e["valid_ratio"], "source": e["source"],
                "dataset_entry": {"dir": str(self.gen.data_dir), "path": e["path"], "pair_id": e["pair_id"]}})))
            self.published += 1

    def flush(self) -> None:
        """Decide every open visit now (end of the stream)."""
        self._publish(self.gen.flush())
        self.flushed = True

    def _tick(self) -> None:
        idle = float(self.p["flush_idle_s"])
        if idle > 0 and not self.flushed and self._last_frame_t and time.monotonic() - self._last_frame_t > idle:
            self.flush()
        r = self.gen.report()
        sync_drops = sum(s.dropped for s in self.syncs.values())
        values = {"frames": self.frames_in, "pairs": r["pairs"], "intra": r["intra"], "cross": r["cross"],
                  "pairs_per_s": f"{r['pairs_per_s']:.2f}", "valid_ratio": f"{r['mean_valid_ratio']:.3f}",
                  "pair_drops": json.dumps(r["drops"]), "sync_drops": sync_drops, "errors": json.dumps(self.errors),
                  "index_evictions": r["stream"].get("evicted_cell_full", 0), "frames_held": r["frames_held"]}
        level = (ERROR if any(k != UNMATCHED for k in self.errors) else
                 WARN if (r["drops"] or not self.syncs or self.errors) else OK)
        self.diagnostics.publish(level, "no trajectories configured" if not self.syncs else
                                 f"{r['pairs']} pairs ({r['intra']} intra, {r['cross']} cross)", values)


def main(args=None) -> None:
    """``ros2 run icdc_ros correspondence_generator --ros-args --params-file config/correspondence_generator.yaml``."""
    run_node(CorrespondenceGeneratorNode, args, on_exit=lambda node: node.flush())

if __name__ == "__main__":
    main()
