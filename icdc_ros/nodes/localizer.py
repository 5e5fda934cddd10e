"""``localizer`` node: localizes a query trajectory's images against a prior map (docs/design.md §4); twin:
``icdc localize`` (the same ``icdc_ros.localization.localize.Localizer``).

Subscribes ``<image_topic>`` + ``<camera_info_topic>`` (``camera/...``; under ``<trajectory>/`` when
``trajectory`` is set), exact stamps, relative to the node's namespace, with QoS ``qos_profile``
(best-effort by default) and images over ``image_transport``; publishes ``localization/pose`` (PoseWithCovarianceStamped in ``map``, header stamp = the image's, covariance
x y z rotX rotY rotZ from the PnP solution, ``localization/pose.py``) and one ``/diagnostics`` status
per frame (inliers, matches, latency per stage, network); below ``min_inliers`` a failure status, not a pose.

Checkpoints: follows ``checkpoint_topic`` (``extractor/checkpoint``, latched std_msgs/String JSON ``{path, step, sha256[,
extractor]}``). A new checkpoint is loaded and the map's keypoints re-described with it in a worker
thread that publishes nothing (rclpy's EventsExecutor can deadlock when another thread publishes while
it spins); a timer in the executor thread swaps the (map, extractor) pair in one assignment, so every
frame is localized with map and query descriptors of one network. A checkpoint that fails to load
(missing file, sha256 mismatch, wrong architecture) keeps the old pair and is reported.
No exception leaves a callback: bad input is reported on ``/diagnostics``.
Bad images and camera_info are dropped on arrival and counted per kind (``icdc_ros.ros.validate``;
``Diagnostics.fault``), as is a frame whose camera_info size is not its image's and a stamp localized
already with the current network (``stamp_repeated``). Stamps may go back in time: each frame is
localized on its own, and a query replay after a network switch starts over. ``results`` keeps the
newest ``results_kept`` frames (``localized`` counts them all), ``errors`` the newest error texts.
"""
from __future__ import annotations

import hashlib
import json
import threading
import time
from collections import deque
from pathlib import Path

from geometry_msgs.msg import PoseWithCovarianceStamped
from rclpy.node import Node
from sensor_msgs.msg import CameraInfo
from std_msgs.msg import String

from icdc_ros.localization.localize import Localizer, make_extractor, map_images, result_record
from icdc_ros.localization.pose import PoseConfig
from icdc_ros.localization.reference_map import load_map, network_id
from icdc_ros.ros.convert import camera_from_ros, image_from_ros, pose_cov_to_ros
from icdc_ros.ros.image_transport import subscribe_image
from icdc_ros.ros.node_base import (ERROR, OK, WARN, CheckedSync, Diagnostics, Param, Recent, above, at_least,
                                    declare_parameters, run_node, set_timer_period, stream_params, stream_qos,
                                    trajectory_topic)
from icdc_ros.ros.validate import check_camera_info, check_image
from icdc_ros.ros.qos import latched_qos, reliable_qos
from icdc_ros.data.sync import TimeSynchronizer
from icdc_ros.utils import InputError

NODE_NAME = "localizer"
DEFAULT_FRAME_PREFIX = "query"  # frame identities' trajectory when ``trajectory`` is empty
PARAMS = {
    "map_dir": Param("", "prior map: MAP_DIR, MAP_DIR/joint or a reference map (model/, features.h5, report.json)",
                     read_only=True),
    "map_bags": Param([], "bags holding the map's images (global retrieval, re-describing); empty = the map's report.json",
                      read_only=True),
    "trajectory": Param("", "query trajectory: its topics are <trajectory>/<image_topic> ... under the node's namespace "
                            "and its frames <trajectory>/cam0/<stamp>; empty = topics <image_topic> ... (camera/...), "
                            f"frames {DEFAULT_FRAME_PREFIX}/cam0/<stamp>", read_only=True),
    "image_topic": Param("camera/image_raw", "query image topic (under <trajectory>/ when set)", read_only=True),
    "camera_info_topic": Param("camera/camera_info", "its camera_info (under <trajectory>/ when set)", read_only=True),
    "extractor": Param("sift", "local features (must be the map's): sift | r2d2 | r2d2_default | silk", read_only=True),
    "weights": Param("", "extractor weights (empty = the extractor's default)", read_only=True),
    "extractor_options": Param("", "JSON extractor options, e.g. {\"min_size\": 200} (R2D2 pyramid)", read_only=True),
    "max_keypoints": Param(2048, "keypoints per query image", read_only=True, check=at_least(1)),
    "k": Param(10, "map images retrieved per query", read_only=True, check=at_least(1)),
    "global_descriptor": Param("thumbnail", "retrieval descriptor: thumbnail | torchscript:PATH (e.g. NetVLAD)",
                               read_only=True),
    "min_inliers": Param(PoseConfig.min_inliers, "below: a failure diagnostic, not a pose", read_only=True),
    "max_error_px": Param(PoseConfig.max_error_px, "PnP RANSAC inlier threshold (px)", read_only=True),
    "seed": Param(0, "PnP RANSAC seed", read_only=True),
    "pose_topic": Param("localization/pose", "PoseWithCovarianceStamped output (frame map)", read_only=True),
    "checkpoint_topic": Param("extractor/checkpoint", "checkpoint announcements (latched String JSON {path, step, sha256})",
                              read_only=True),
    "follow_checkpoints": Param(True, "re-describe the map and switch networks on a new checkpoint", read_only=True),
    "swap_period_s": Param(0.05, "how often the executor checks for a re-described map to swap in", check=above(0.0)),
    "swap_in_executor": Param(False, "load + re-describe in the executor thread, blocking it (composed CPU graphs: "
                                     "a worker thread next to a spinning executor took 3–10× longer)"),
    "qos_depth": Param(30, "keep-last depth of the image subscriptions", read_only=True, check=at_least(1)),
    "every": Param(1, "localize every N-th frame received per network (the count restarts at each network switch)",
                   check=at_least(1)),
    "executor": Param("events", "executor main() spins the node in: events | single", read_only=True),
    "results_kept": Param(5000, "per-frame results kept in memory (the newest; reports read them)", read_only=True,
                          check=at_least(1)),
    **stream_params(),
}
MAX_ERRORS = 100  # error texts kept (the newest)
MAX_CHECKPOINTS = 1000  # checkpoint outcomes kept (the newest)


class LocalizerNode(Node):
    def __init__(self, node_name: str = NODE_NAME, **kwargs):
        super().__init__(node_name, **kwargs)
        self.diagnostics = Diagnostics(self)
        self.p = p = declare_parameters(self, PARAMS, self._on_parameters, self.diagnostics)
        self.frame_prefix = p["trajectory"].strip("/") or DEFAULT_FRAME_PREFIX
        self.errors: Recent = Recent(MAX_ERRORS)
        self.map_error = ""
        self.results: Recent = Recent(int(p["results_kept"]))  # (frame identity, PoseResult, network id)
        self.checkpoints: Recent = Recent(MAX_CHECKPOINTS)     # {sha256, step, ok, reason}
        self.loc: Localizer | None = None
        self._ready: tuple | None = None                     # (Localizer | None, info) from the worker
        self._lock = threading.Lock()
        self._worker: threading.Thread | None = None
        self._queued: dict | None = None
        self._done: deque[int] = deque(maxlen=1000)  # stamps already localized with the current network
        self._seen = 0  # frames received since the last network switch (for ``every``)
        try:
            images = map_images(p["map_dir"], p["map_bags"] or None)
            m = load_map(p["map_dir"], images)
            ex = make_extractor(p["extractor"], p["weights"] or None, int(p["max_keypoints"]), p["extractor_options"])
            cfg = PoseConfig(int(p["min_inliers"]), float(p["max_error_px"]), None, int(p["seed"]))
            self.loc = Localizer(m, ex, network_id(p["extractor"], p["weights"] or None), cfg, int(p["k"]),
                                 p["global_descriptor"])
            self.get_logger().info(f"map {p['map_dir']}: {len(m)} images, {len(m.points)} points, network {self.loc.network_id}")
        except InputError as exc:
            self.map_error = str(exc)
            self.errors.append(str(exc))
            self.get_logger().error(str(exc))
        self.pub = self.create_publisher(PoseWithCovarianceStamped, p["pose_topic"], reliable_qos(10))
        traj = p["trajectory"]
        self.sync = TimeSynchronizer(["image", "info"], lambda st, msgs: self._guard(self._on_frame, st, msgs),
                                     queue_size=int(p["qos_depth"]))
        q = stream_qos(p, int(p["qos_depth"]))
        entrance = CheckedSync(self.diagnostics, self.sync, traj, {"image": check_image, "info": check_camera_info},
                               ordered=False)
        subscribe_image(self, trajectory_topic(traj, p["image_topic"]),
                        lambda m: self._guard(entrance.add, "image", m), q, p["image_transport"], self._on_bad_image)
        self.create_subscription(CameraInfo, trajectory_topic(traj, p["camera_info_topic"]),
                                 lambda m: self._guard(entrance.add, "info", m), q)
        if p["follow_checkpoints"]:
            self.create_subscription(String, p["checkpoint_topic"], lambda m: self._guard(self._on_checkpoint, m),
                                     latched_qos())
        self._swap_timer = self.create_timer(max(float(p["swap_period_s"]), 0.01), lambda: self._guard(self._swap))

    def _on_parameters(self, changed: dict) -> None:
        if "swap_period_s" in changed:
            set_timer_period(self._swap_timer, max(float(changed["swap_period_s"]), 0.01))

    @property
    def localized(self) -> int:
        """Frames localized (or tried) since start; ``results`` keeps the newest of them."""
        return self.results.total

    def _on_bad_image(self, kind: str, message: str) -> None:
        self.errors.append(message)
        self.diagnostics.fault(kind, message)

    @property
    def network(self) -> str | None:
        return None if self.loc is None else self.loc.network_id

    @property
    def busy(self) -> bool:
        """A checkpoint is being loaded or waits to be swapped in."""
        return self._worker is not None or self._ready is not None or self._queued is not None

    def _guard(self, fn, *args) -> None:
        try:
            fn(*args)
        except Exception as exc:  # noqa: BLE001 — the node must not die on one bad message
            self.errors.append(f"{fn.__name__}: {type(exc).__name__}: {exc}")
            self.diagnostics.fault(type(exc).__name__, self.errors[-1])

    # --- frames --------------------------------------------------------------------------------
    def _on_frame(self, stamp_ns: int, msgs: dict) -> None:
        name = f"{self.frame_prefix}/cam0/{stamp_ns}"
        if stamp_ns in self._done:  # the synchroniser may complete one stamp twice (a repeated camera_info)
            self.diagnostics.fault("stamp_repeated", f"{name}: localized already with {self.network}; skipped")
            return
        image = msgs["image"]
        fault = check_camera_info(msgs["info"], image.width, image.height)
        if fault is not None:
            self.diagnostics.fault(fault.kind, f"{name}: {fault.reason}; frame dropped")
            return
        self._done.append(stamp_ns)
        self._seen += 1
        if (self._seen - 1) % max(int(self.p["every"]), 1):
            return
        if self.loc is None:
            self.diagnostics.publish(ERROR, f"{name}: not localized: no usable map ({self.map_error})"[:300])
            return
        loc = self.loc  # one (map, extractor) pair for the whole frame
        res = loc.localize(image_from_ros(msgs["image"]), camera_from_ros(msgs["info"]))
        self.results.append((name, res, loc.network_id))
        rec = result_record(name, res, loc.map, loc.network_id)
        values = {"frame": name, "localized": self.localized, "inliers": res.num_inliers, "matches": res.num_matches,
                  "network": loc.network_id,
                  **{f"latency_{k}_ms": v for k, v in rec["latency_ms"].items()}}
        if res.ok:
            msg = pose_cov_to_ros(res.T_w_c, res.covariance, stamp_ns)
            self.pub.publish(msg)
            self.diagnostics.publish(OK, f"{name}: localized ({res.num_inliers} inliers)", values)
        else:
            self.diagnostics.publish(WARN, f"{name}: not localized: {res.reason}", values)

    # --- checkpoints ---------------------------------------------------------------------------
    def _on_checkpoint(self, msg: String) -> None:
        try:
            info = json.loads(msg.data)
            if not isinstance(info, dict) or "path" not in info:
                raise ValueError("expected a JSON object with path, step, sha256")
        except ValueError as exc:
            self._report_checkpoint({"raw": msg.data[:80]}, False, f"unreadable checkpoint message: {exc}")
            return
        if self.loc is not None and info.get("sha256") and self.loc.network_id.endswith("@" + str(info["sha256"])[:16]):
            return  # already on it
        if self._worker is not None:
            self._queued = info  # the newest wins; started when the current one is done
            return
        self._start_worker(info)

    def _start_worker(self, info: dict) -> None:
        base = self.loc
        if self.p["swap_in_executor"]:
            self._load_checkpoint(base, info)
            self._swap()
            return
        self._worker = threading.Thread(target=self._load_checkpoint, args=(base, info), daemon=True,
                                        name="localizer-checkpoint")
        self._worker.start()

    def _load_checkpoint(self, base: Localizer | None, info: dict) -> None:
        """Worker thread: no ROS call here (it publishes nothing)."""
        try:
            if base is None:
                raise InputError("no map loaded")
            path = Path(info["path"])
            if not path.is_file():
                raise InputError(f"checkpoint {path} does not exist")
            sha = hashlib.sha256(path.read_bytes()).hexdigest()
            if info.get("sha256") and info["sha256"] != sha:
                raise InputError(f"checkpoint {path}: sha256 {sha[:16]}… differs from the announced {str(info['sha256'])[:16]}…")
            name = info.get("extractor") or base.extractor.name
            t0 = time.perf_counter()
            ex = make_extractor(name, path, int(self.p["max_keypoints"]), self.p["extractor_options"])
            nid = network_id(name, sha256=sha)
            new = base.with_network(base.map.redescribed(ex, nid), ex, nid)
            result = (new, {**info, "ok": True, "reason": "", "network": nid, "seconds": time.perf_counter() - t0})
        except Exception as exc:  # noqa: BLE001 — reported by the executor thread, old pair kept
            result = (None, {**info, "ok": False, "reason": f"{type(exc).__name__}: {exc}"})
        with self._lock:
            self._ready = result

    def _swap(self) -> None:
        """Executor thread: swap in a re-described (map, extractor) pair, or report a failed load."""
        with self._lock:
            ready, self._ready = self._ready, None
        if ready is None:
            return
        new, info = ready
        if self._worker is not None:
            self._worker.join()
            self._worker = None
        if new is not None:
            old, self.loc = self.network, new
            self._done.clear()  # a replayed frame is localized again with the new network
            self._seen = 0
            self._report_checkpoint(info, True, f"switched from {old} to {new.network_id} (step {info.get('step')})")
        else:
            self._report_checkpoint(info, False, f"checkpoint {info.get('path')} failed to load, keeping "
                                                 f"{self.network}: {info['reason']}")
        if self._queued is not None:
            queued, self._queued = self._queued, None
            self._on_checkpoint(String(data=json.dumps(queued)))

    def _report_checkpoint(self, info: dict, ok: bool, message: str) -> None:
        self.checkpoints.append({**info, "ok": ok, "message": message})
        if ok:
            self.get_logger().info(message)
        else:
            self.errors.append(message)
            self.diagnostics.fault("checkpoint_rejected", message)
        self.diagnostics.publish(OK if ok else ERROR, message[:300], {"network": self.network, "step": info.get("step")})


def main(args=None) -> None:
    """``ros2 run icdc_ros localizer --ros-args --params-file config/localizer.yaml``."""
    run_node(LocalizerNode, args)

if __name__ == "__main__":
    main()
