"""Messages of the pipeline's topics → a LiveView: decoding (bagio's decoders, which read fields by
name, so rclpy messages from the ``live_view`` node and rosbags messages from a bag replay are both
accepted) and the state the view needs across messages: the recent images that correspondence pairs
are drawn on, and the pairing of a ``correspondences`` cloud with its ``correspondences/pairs`` record
(two topics: they may arrive in either order; a pair is matched by frame i and match count).

``Feeder.route(topic, msg)`` dispatches by topic name (``/<traj>/camera/image_raw`` …, any namespace
prefix), for a bag replay; the node calls the per-kind methods from its subscriptions.
"""
from __future__ import annotations

import json
from collections import OrderedDict
from typing import Any

import cv2
import numpy as np

from icdc_ros.data import bagio
from icdc_ros.utils import InputError
from icdc_ros.view.live import LiveView

MAX_PENDING = 50  # correspondence clouds / pair records waiting for their other half
TRAJECTORY_TOPICS = ("camera/image_raw/compressed", "camera/image_raw", "camera/depth", "camera/camera_info",
                     "camera/pose", "ground_truth/pose")
GRAPH_TOPICS = ("correspondences/pairs", "correspondences", "extractor/checkpoint", "localization/pose", "diagnostics")


def cloud_matches(msg) -> tuple[np.ndarray, np.ndarray | None]:
    """(N×4 ``x_i y_i x_j y_j``, N loop errors or None) of a ``correspondences`` PointCloud2."""
    fields = {f.name: f.offset for f in msg.fields}
    missing = [n for n in ("x_i", "y_i", "x_j", "y_j") if n not in fields]
    if missing:
        raise InputError(f"correspondences cloud lacks fields {missing}")
    n, step = int(msg.width) * int(msg.height), int(msg.point_step)
    raw = np.frombuffer(bytes(msg.data), np.uint8)[: n * step].reshape(n, step)
    endian = ">" if msg.is_bigendian else "<"

    def col(name: str) -> np.ndarray:
        o = fields[name]
        return np.ascontiguousarray(raw[:, o:o + 4]).view(f"{endian}f4")[:, 0].astype(np.float64)
    m = np.stack([col(k) for k in ("x_i", "y_i", "x_j", "y_j")], 1)
    return m, (col("loop_err_px") if "loop_err_px" in fields else None)


class Feeder:
    """Feeds ``view`` from decoded messages. ``image_cache`` images (all trajectories), shrunk to at
    most ``cache_width`` px wide, are kept to draw correspondence pairs on; a pair whose images are
    gone is sent without its picture (``pairs_without_images``)."""

    def __init__(self, view: LiveView, image_cache: int = 300, cache_width: int = 320):
        self.view = view
        self.image_cache = int(image_cache)
        self.cache_width = int(cache_width)
        self.images: OrderedDict[str, tuple[np.ndarray, float]] = OrderedDict()  # identity → (image, scale)
        self.clouds: list[tuple[str, np.ndarray, np.ndarray | None]] = []          # (frame i, matches, errors)
        self.pairs: list[dict] = []
        self.pairs_without_images = 0
        self.dropped_pending = 0

    # --- per-trajectory streams ----------------------------------------------------------------
    def image(self, traj: str, msg) -> bool:
        """sensor_msgs/Image (or CompressedImage) of ``traj``'s camera."""
        stamp = bagio.stamp_ns_of(msg.header)
        image = bagio.image_from_compressed(msg) if hasattr(msg, "format") else bagio.image_from_msg(msg)
        self._keep(bagio.frame_identity(traj, "cam0", stamp), image)
        return self.view.image(traj, stamp, image, frame_id=msg.header.frame_id or None)

    def _keep(self, identity: str, image: np.ndarray) -> None:
        if self.image_cache <= 0 or image.dtype != np.uint8:
            return
        w = image.shape[1]
        s = min(1.0, self.cache_width / w)
        if s < 1.0:
            image = cv2.resize(image, (max(1, round(w * s)), max(1, round(image.shape[0] * s))),
                               interpolation=cv2.INTER_AREA)
        self.images[identity] = (image, s)
        while len(self.images) > self.image_cache:
            self.images.popitem(last=False)

    def depth(self, traj: str, msg) -> bool:
        return self.view.depth(traj, bagio.stamp_ns_of(msg.header), bagio.image_from_msg(msg),
                               frame_id=msg.header.frame_id or None)

    def camera_info(self, traj: str, msg) -> bool:
        return self.view.camera_info(traj, bagio.stamp_ns_of(msg.header), bagio.camera_from_info(msg),
                                     frame_id=msg.header.frame_id or None)

    def pose(self, traj: str, msg) -> bool:
        return self.view.camera_pose(traj, bagio.stamp_ns_of(msg.header), bagio.pose_from_msg(msg))

    def truth(self, traj: str, msg) -> bool:
        return self.view.truth_pose(traj, bagio.stamp_ns_of(msg.header), bagio.pose_from_msg(msg))

    # --- correspondences -----------------------------------------------------------------------
    def cloud(self, msg) -> None:
        """A ``correspondences`` PointCloud2 (header: frame i's stamp, frame id ``<traj>_<cam>``)."""
        traj, _, cam = msg.header.frame_id.rpartition("_")
        frame_i = bagio.frame_identity(traj or msg.header.frame_id, cam if traj else "cam0",
                                       bagio.stamp_ns_of(msg.header))
        matches, errors = cloud_matches(msg)
        for k, rec in enumerate(self.pairs):
            if self._same_pair(rec, frame_i, len(matches)):
                self._draw(self.pairs.pop(k), matches, errors)
                return
        self.clouds.append((frame_i, matches, errors))
        self._trim(self.clouds)

    def pair(self, text: str) -> None:
        """A ``correspondences/pairs`` record (JSON text: frame_i, frame_j, count, …)."""
        rec = json.loads(text)
        if not isinstance(rec, dict) or "frame_i" not in rec:
            raise InputError(f"correspondences/pairs: expected a JSON object with frame_i, frame_j: {text[:80]!r}")
        for k, (frame_i, matches, errors) in enumerate(self.clouds):
            if self._same_pair(rec, frame_i, len(matches)):
                self.clouds.pop(k)
                self._draw(rec, matches, errors)
                return
        self.pairs.append(rec)
        self._trim(self.pairs)

    @staticmethod
    def _same_pair(rec: dict, frame_i: str, n: int) -> bool:
        return rec.get("frame_i") == frame_i and (rec.get("count") is None or int(rec["count"]) == n)

    def _trim(self, pending: list) -> None:
        while len(pending) > MAX_PENDING:
            pending.pop(0)
            self.dropped_pending += 1

    def _draw(self, rec: dict, matches: np.ndarray, errors: np.ndarray | None) -> None:
        stamp = bagio.parse_frame_identity(rec["frame_i"])[2]
        a, b = self.images.get(rec["frame_i"]), self.images.get(str(rec.get("frame_j")))
        if a is None or b is None:
            self.pairs_without_images += 1
            self.view.pair(stamp, rec)
            return
        m = matches.copy()  # to the kept (shrunk) images: x' = (x + 0.5)·s − 0.5, pixel centres at integers
        m[:, :2] = (m[:, :2] + 0.5) * a[1] - 0.5
        m[:, 2:] = (m[:, 2:] + 0.5) * b[1] - 0.5
        self.view.correspondences(stamp, a[0], b[0], m, errors, rec)

    # --- graph-wide topics ---------------------------------------------------------------------
    def checkpoint(self, text: str, stamp_ns: int) -> bool:
        """An ``extractor/checkpoint`` announcement (JSON text; the message has no stamp: pass one)."""
        info = json.loads(text)
        if not isinstance(info, dict):
            raise InputError(f"extractor/checkpoint: expected a JSON object: {text[:80]!r}")
        return self.view.checkpoint(stamp_ns, info)

    def localized(self, msg) -> bool:
        """A ``localization/pose`` PoseWithCovarianceStamped."""
        cov = np.asarray(msg.pose.covariance, dtype=np.float64).reshape(6, 6)
        return self.view.localized(bagio.stamp_ns_of(msg.header), bagio.pose_from_msg(msg.pose), cov)

    def diagnostics(self, msg, stamp_ns: int | None = None) -> None:
        """A DiagnosticArray (its header stamp, else ``stamp_ns``)."""
        stamp = bagio.stamp_ns_of(msg.header) or int(stamp_ns or 0)
        for s in msg.status:
            level = s.level[0] if isinstance(s.level, (bytes, bytearray)) else int(s.level)
            self.view.diagnostics(stamp, s.name, level, s.message, {kv.key: kv.value for kv in s.values})

    # --- by topic name (bag replay) ------------------------------------------------------------
    def route(self, topic: str, msg: Any, stamp_ns: int | None = None) -> bool:
        """Dispatch a message by its topic's name (``/<traj>/camera/image_raw`` …, ``/correspondences``
        …, under any namespace); ``stamp_ns`` stamps messages without a header (checkpoints). False
        for a topic the view does not show."""
        name = topic.strip("/")
        for suffix in GRAPH_TOPICS:
            if name == suffix or name.endswith("/" + suffix):
                if suffix == "correspondences/pairs":
                    self.pair(msg.data)
                elif suffix == "correspondences":
                    self.cloud(msg)
                elif suffix == "extractor/checkpoint":
                    self.checkpoint(msg.data, int(stamp_ns or 0))
                elif suffix == "localization/pose":
                    self.localized(msg)
                else:
                    self.diagnostics(msg, stamp_ns)
                return True
        for suffix in TRAJECTORY_TOPICS:
            if name.endswith("/" + suffix):
                traj = name[: -len(suffix) - 1].rsplit("/", 1)[-1]
                kind = suffix.split("/")[1] if suffix.startswith("camera/") else "truth"
                {"image_raw": self.image, "depth": self.depth, "camera_info": self.camera_info,
                 "pose": self.pose, "truth": self.truth}[kind](traj, msg)
                return True
        return False
