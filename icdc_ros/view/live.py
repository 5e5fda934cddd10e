"""The live view: a Foxglove WebSocket server (``foxglove-sdk``, no ROS needed) and, optionally, an
MCAP recording of the same channels, fed with numpy / plain values by whoever runs the pipeline (the
``live_view`` node, the player, the main job).

Channels are named after the ROS topic they show (docs/design.md §4) and use Foxglove's own schemas where one
fits; the rest are JSON with a JSON schema:

==================================== ================================ ==========================================
channel                              schema                           content
==================================== ================================ ==========================================
``/<traj>/camera/image_raw``         foxglove.RawImage                the camera image (mono8 / rgb8)
``/<traj>/camera/depth``             foxglove.RawImage (rgb8)         rendered depth, colour-mapped, fixed range
``/<traj>/camera/camera_info``       foxglove.CameraCalibration       intrinsics (frame ``<traj>_cam0``)
``/<traj>/camera/pose``              foxglove.PoseInFrame             the pose the pipeline uses (``map``)
``/<traj>/camera/pose/path``         foxglove.PosesInFrame            its trajectory so far
``/<traj>/ground_truth/pose[/path]`` PoseInFrame / PosesInFrame       the truth (synthetic bags)
``/tf``                              foxglove.FrameTransform          ``map`` → ``<traj>_cam0`` from camera/pose
``/map/poses``                       foxglove.PosesInFrame            the prior map's camera poses
``/localization/pose[/path]``        PoseInFrame / PosesInFrame       the localized query poses
``/localization/pose/covariance``    foxglove.SceneUpdate             k-σ position ellipsoid of the covariance
``/localization/pose/odometry``      foxglove.Odometry                pose with the full 6×6 covariance
``/localization/errors``             JSON icdc.LocalizationError      error against the truth, or the failure
``/correspondences/image``           foxglove.RawImage (rgb8)         a pair side by side with its matches
``/correspondences/pairs``           JSON icdc.CorrespondencePair     the pair's frames, counts, source
``/extractor/progress``              JSON icdc.TrainerProgress        the trainer's step, loss, held-out loss
``/extractor/checkpoint``            JSON icdc.Checkpoint             path, step, sha256 of each checkpoint
``/diagnostics``                     foxglove.Log                     every node's status line
==================================== ================================ ==========================================

Poses are ``T_w_c`` (camera-to-world, docs/design.md §3), so a PoseInFrame's pose is the camera's pose in
``map`` as it is. Every message carries its ROS stamp (ns) as log time and in its timestamp field.

Work is skipped for a channel that nobody listens to (no subscribed client, no recording), so an
idle view costs one check per call. Nothing raises into the caller once the view is open: a failed
send (bad input included) is logged once per channel and counted (:meth:`LiveView.stats`).
"""
from __future__ import annotations

import math
import os
import threading
from collections import Counter
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Mapping

import foxglove
import numpy as np
from foxglove import channels as fch
from foxglove import messages as fm

from icdc_ros.data.bagio import WORLD_FRAME, frame_id as cam_frame_id
from icdc_ros.geometry.camera import PinholeCamera
from icdc_ros.geometry.poses import camera_center, make_pose, pose_to_tq, rotation_error_deg
from icdc_ros.utils import InputError, logger
from icdc_ros.view.render import colorize_depth, covariance_ellipsoid, draw_pair

DEFAULT_HOST = "127.0.0.1"
DEFAULT_PORT = 8765
TF_TOPIC = "/tf"
MAP_POSES_TOPIC = "/map/poses"
LOCALIZATION_TOPIC = "/localization/pose"
LOCALIZATION_ERRORS_TOPIC = "/localization/errors"
CORRESPONDENCES_IMAGE_TOPIC = "/correspondences/image"
CORRESPONDENCES_PAIRS_TOPIC = "/correspondences/pairs"
PROGRESS_TOPIC = "/extractor/progress"
CHECKPOINT_TOPIC = "/extractor/checkpoint"
DIAGNOSTICS_TOPIC = "/diagnostics"


@dataclass(frozen=True)
class ViewConfig:
    """How the view draws (the server's address and the recording are LiveView arguments)."""

    depth_near_m: float = 1.0          # depth colour range: near (top of the colour map) …
    depth_far_m: float = 50.0          # … far (bottom); fixed so that colours compare across frames
    colormap: str = "turbo"            # matplotlib colour map for depth and match errors
    max_lines: int = 200               # matches drawn per correspondence pair
    max_error_px: float = 2.0          # match colour saturates here (the loop-consistency α)
    covariance_sigma: float = 3.0      # ellipsoid radius in standard deviations
    path_every: int = 5                # republish a trajectory's path every N poses
    path_length: int = 4000            # poses kept per path (halved by decimation beyond)
    truth_kept: int = 20000            # truth poses kept per trajectory for localization errors
    name: str = "icdc_ros"             # the server's name, shown by Foxglove


def _schema(title: str, properties: dict[str, Any]) -> dict[str, Any]:
    return {"title": title, "type": "object", "properties": properties}


_NUM = {"type": ["number", "null"]}
_INT = {"type": ["integer", "null"]}
_STR = {"type": "string"}
_OBJ = {"type": "object"}
ERROR_SCHEMA = _schema("icdc.LocalizationError", {
    "frame": _STR, "stamp_ns": {"type": "integer"}, "ok": {"type": "boolean"}, "reason": _STR,
    "translation_error_m": _NUM, "rotation_error_deg": _NUM, "values": _OBJ})
PAIR_SCHEMA = _schema("icdc.CorrespondencePair", {
    "frame_i": _STR, "frame_j": _STR, "intra": {"type": "boolean"}, "count": _INT, "valid_ratio": _NUM,
    "source": _STR, "dataset_entry": _OBJ})
PROGRESS_SCHEMA = _schema("icdc.TrainerProgress", {
    "step": {"type": "integer"}, "loss": _NUM, "held_out_loss": _NUM, "values": _OBJ})
CHECKPOINT_SCHEMA = _schema("icdc.Checkpoint", {"path": _STR, "step": _INT, "sha256": _STR, "extractor": _STR})
LOG_LEVELS = {0: fm.LogLevel.Info, 1: fm.LogLevel.Warning, 2: fm.LogLevel.Error, 3: fm.LogLevel.Warning}


def _ts(stamp_ns: int) -> fm.Timestamp:
    stamp_ns = int(stamp_ns)
    return fm.Timestamp(stamp_ns // 1_000_000_000, stamp_ns % 1_000_000_000)


def _tq(T: np.ndarray) -> tuple[fm.Vector3, fm.Quaternion]:
    """Translation and rotation of a 4×4 pose as Foxglove messages."""
    T = np.asarray(T, dtype=np.float64)
    if T.shape != (4, 4) or not np.isfinite(T).all():
        raise InputError(f"expected a finite 4×4 pose, got shape {T.shape}")
    t, q = pose_to_tq(T)
    return (fm.Vector3(x=float(t[0]), y=float(t[1]), z=float(t[2])),
            fm.Quaternion(x=float(q[0]), y=float(q[1]), z=float(q[2]), w=float(q[3])))


def _pose(T: np.ndarray) -> fm.Pose:
    t, q = _tq(T)
    return fm.Pose(position=t, orientation=q)


def _json_safe(value: Any) -> Any:
    """JSON-ready copy: non-finite floats → None, numpy scalars → Python, paths → str."""
    if isinstance(value, Mapping):
        return {str(k): _json_safe(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_json_safe(v) for v in value]
    if isinstance(value, np.generic):
        value = value.item()
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, Path):
        return str(value)
    return value


def _number(value: Any) -> float | None:
    """A float from a diagnostics value (a string such as '0.53', 'None', 'nan'), else None."""
    try:
        x = float(value)
    except (TypeError, ValueError):
        return None
    return x if math.isfinite(x) else None


def _raw_image(stamp_ns: int, frame: str, image: np.ndarray) -> fm.RawImage:
    image = np.ascontiguousarray(image)
    if image.dtype != np.uint8 or image.ndim not in (2, 3) or (image.ndim == 3 and image.shape[2] not in (1, 3)):
        raise InputError(f"expected a uint8 H×W or H×W×3 image, got {image.dtype} {image.shape}")
    channels = 1 if image.ndim == 2 else image.shape[2]
    h, w = image.shape[:2]
    return fm.RawImage(timestamp=_ts(stamp_ns), frame_id=frame, width=w, height=h,
                       encoding="mono8" if channels == 1 else "rgb8", step=w * channels, data=image.tobytes())


class LiveView:
    """Foxglove WebSocket server on ``host:port`` (``port=None``: no server; ``port=0``: a free port,
    read it from :attr:`port`) and, with ``record``, an MCAP file of the same channels, written
    beside the target and renamed onto it by :meth:`close` (an existing file is refused unless
    ``overwrite``). Methods take numpy / plain values and return whether a message went out.
    Thread-safe; use as a context manager or call :meth:`close`."""

    def __init__(self, host: str = DEFAULT_HOST, port: int | None = DEFAULT_PORT, record: Path | str | None = None,
                 cfg: ViewConfig | None = None, overwrite: bool = False):
        self.cfg = cfg or ViewConfig()
        if port is None and record is None:
            raise InputError("the live view needs a port to serve on or a file to record to")
        colorize_depth(np.zeros((1, 1), np.float32), self.cfg.depth_near_m, self.cfg.depth_far_m, self.cfg.colormap)
        self.host = host
        self.record = Path(record) if record is not None else None
        if self.record is not None and self.record.exists() and not overwrite:
            raise InputError(f"recording {self.record} exists; pass overwrite to replace it")
        self.context = foxglove.Context()
        self._lock = threading.RLock()
        self._channels: dict[str, Any] = {}
        self._paths: dict[str, list[fm.Pose]] = {}
        self._path_count: Counter[str] = Counter()
        self._truth: dict[str, dict[int, np.ndarray]] = {}
        self.sent: Counter[str] = Counter()
        self.failed: Counter[str] = Counter()
        self.skipped = 0
        self._warned: set[str] = set()
        self._closed = False
        self.server = None
        self._mcap = None
        self._mcap_tmp: Path | None = None
        if port is not None:
            try:
                self.server = foxglove.start_server(name=self.cfg.name, host=host, port=int(port), context=self.context)
            except Exception as exc:  # the SDK raises RuntimeError on a busy port / bad address
                raise InputError(f"cannot serve the live view on {host}:{port}: {exc}") from exc
        if self.record is not None:
            self.record.parent.mkdir(parents=True, exist_ok=True)
            self._mcap_tmp = self.record.parent / f".{self.record.name}.tmp-{os.getpid()}"
            try:
                self._mcap = foxglove.open_mcap(self._mcap_tmp, allow_overwrite=True, context=self.context)
            except Exception as exc:
                self._stop_server()
                raise InputError(f"cannot record the live view to {self.record}: {exc}") from exc
        where = [f"ws://{host}:{self.port}"] if self.server is not None else []
        logger.info("live view: %s", ", ".join(where + ([f"recording {self.record}"] if self.record else [])))

    # --- lifecycle -----------------------------------------------------------------------------
    @property
    def port(self) -> int | None:
        """The port the server listens on (None without a server)."""
        return None if self.server is None else self.server.port

    @property
    def url(self) -> str | None:
        """``ws://host:port`` to open in Foxglove (None without a server)."""
        return None if self.server is None else f"ws://{self.host}:{self.port}"

    def close(self) -> None:
        """Stop the server and finish the MCAP (renamed onto ``record``). Idempotent."""
        with self._lock:
            if self._closed:
                return
            self._closed = True
            self._stop_server()
            if self._mcap is not None:
                try:
                    self._mcap.close()
                    os.replace(self._mcap_tmp, self.record)
                except Exception as exc:  # noqa: BLE001 — closing must not raise into the caller
                    logger.error("live view: finishing the recording %s failed: %s", self.record, exc)
                self._mcap = None

    def _stop_server(self) -> None:
        if self.server is not None:
            try:
                self.server.stop()
            except Exception as exc:  # noqa: BLE001
                logger.warning("live view: stopping the server failed: %s", exc)

    def __enter__(self) -> "LiveView":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def stats(self) -> dict[str, Any]:
        """Messages sent and failed per channel, and calls skipped because nobody listened."""
        with self._lock:
            return {"sent": dict(self.sent), "failed": dict(self.failed), "skipped": self.skipped}

    @property
    def topics(self) -> list[str]:
        """Channels created so far."""
        with self._lock:
            return sorted(self._channels)

    # --- the one send path ---------------------------------------------------------------------
    def _send(self, topic: str, kind: Any, stamp_ns: int, build: Callable[[], Any]) -> bool:
        """Log ``build()`` on ``topic`` (channel made on first use: a foxglove.channels class or a
        JSON schema dict) at ``stamp_ns``; skipped when nobody listens; failures logged once, counted."""
        try:
            with self._lock:
                if self._closed:
                    return False
                ch = self._channels.get(topic)
                if ch is None:
                    ch = self._channels[topic] = (foxglove.Channel(topic, schema=kind, context=self.context)
                                                  if isinstance(kind, dict) else kind(topic, context=self.context))
            if not ch.has_sinks():
                with self._lock:
                    self.skipped += 1
                return False
            msg = build()
            ch.log(msg, log_time=int(stamp_ns))
            with self._lock:
                self.sent[topic] += 1
            return True
        except Exception as exc:  # noqa: BLE001 — the view never takes its caller down
            self._fail(topic, exc)
            return False

    def _fail(self, topic: str, exc: Exception) -> None:
        with self._lock:
            self.failed[topic] += 1
            first = topic not in self._warned
            self._warned.add(topic)
        if first:
            logger.warning("live view: sending on %s failed (%s: %s); further failures are only counted",
                           topic, type(exc).__name__, exc)

    @staticmethod
    def _topic(traj: str, name: str) -> str:
        return name if name.startswith("/") else f"/{traj}/{name}"

    # --- camera streams ------------------------------------------------------------------------
    def image(self, traj: str, stamp_ns: int, image: np.ndarray, topic: str = "camera/image_raw",
              frame_id: str | None = None) -> bool:
        """A camera image (uint8 H×W mono or H×W×3 RGB) on ``/<traj>/camera/image_raw``."""
        frame = frame_id or cam_frame_id(traj, "cam0")
        return self._send(self._topic(traj, topic), fch.RawImageChannel, stamp_ns,
                          lambda: _raw_image(stamp_ns, frame, image))

    def depth(self, traj: str, stamp_ns: int, depth: np.ndarray, topic: str = "camera/depth",
              frame_id: str | None = None) -> bool:
        """Rendered z-depth (float metres, NaN invalid) as an RGB image on ``/<traj>/camera/depth``,
        colour-mapped over the fixed range ``cfg.depth_near_m`` … ``cfg.depth_far_m``, invalid black."""
        frame = frame_id or cam_frame_id(traj, "cam0")
        c = self.cfg
        return self._send(self._topic(traj, topic), fch.RawImageChannel, stamp_ns, lambda: _raw_image(
            stamp_ns, frame, colorize_depth(depth, c.depth_near_m, c.depth_far_m, c.colormap)))

    def camera_info(self, traj: str, stamp_ns: int, cam: PinholeCamera, topic: str = "camera/camera_info",
                    frame_id: str | None = None) -> bool:
        """Intrinsics (no distortion: the images are undistorted) on ``/<traj>/camera/camera_info``;
        Foxglove's 3D panel draws the camera's frustum and can project the image with it."""
        frame = frame_id or cam_frame_id(traj, "cam0")

        def build() -> fm.CameraCalibration:
            K = cam.K
            P = np.concatenate([K, np.zeros((3, 1))], 1)
            return fm.CameraCalibration(timestamp=_ts(stamp_ns), frame_id=frame, width=cam.width, height=cam.height,
                                        distortion_model="plumb_bob", D=[0.0] * 5, K=K.ravel().tolist(),
                                        R=np.eye(3).ravel().tolist(), P=P.ravel().tolist())
        return self._send(self._topic(traj, topic), fch.CameraCalibrationChannel, stamp_ns, build)

    # --- poses ---------------------------------------------------------------------------------
    def _pose_and_path(self, topic: str, stamp_ns: int, T_w_c: np.ndarray) -> bool:
        """PoseInFrame on ``topic``; the pose appended to ``topic``/path, republished every
        ``cfg.path_every`` poses."""
        try:
            pose = _pose(T_w_c)
        except InputError as exc:
            self._fail(topic, exc)
            return False
        with self._lock:
            path = self._paths.setdefault(topic, [])
            path.append(pose)
            if len(path) > self.cfg.path_length:
                del path[1::2]
            self._path_count[topic] += 1
            republish = (self._path_count[topic] - 1) % max(self.cfg.path_every, 1) == 0
            snapshot = list(path) if republish else None
        ok = self._send(topic, fch.PoseInFrameChannel, stamp_ns,
                        lambda: fm.PoseInFrame(timestamp=_ts(stamp_ns), frame_id=WORLD_FRAME, pose=pose))
        if snapshot is not None:
            self._send(f"{topic}/path", fch.PosesInFrameChannel, stamp_ns,
                       lambda: fm.PosesInFrame(timestamp=_ts(stamp_ns), frame_id=WORLD_FRAME, poses=snapshot))
        return ok

    def camera_pose(self, traj: str, stamp_ns: int, T_w_c: np.ndarray, topic: str = "camera/pose") -> bool:
        """The pose the pipeline uses (``/<traj>/camera/pose``, its path, and ``/tf`` map →
        ``<traj>_cam0`` so that the 3D panel places the camera's frustum and images)."""
        ok = self._pose_and_path(self._topic(traj, topic), stamp_ns, T_w_c)
        if not ok:
            return False

        def tf() -> fm.FrameTransform:
            t, q = _tq(T_w_c)
            return fm.FrameTransform(timestamp=_ts(stamp_ns), parent_frame_id=WORLD_FRAME,
                                     child_frame_id=cam_frame_id(traj, "cam0"), translation=t, rotation=q)
        self._send(TF_TOPIC, fch.FrameTransformChannel, stamp_ns, tf)
        return True

    def truth_pose(self, traj: str, stamp_ns: int, T_w_c: np.ndarray, topic: str = "ground_truth/pose") -> bool:
        """The true pose (``/<traj>/ground_truth/pose`` and its path); also kept, per trajectory and
        stamp, to give :meth:`localized` poses their error."""
        T = np.asarray(T_w_c, dtype=np.float64)
        if T.shape == (4, 4):
            with self._lock:
                kept = self._truth.setdefault(traj, {})
                kept[int(stamp_ns)] = T.copy()
                while len(kept) > self.cfg.truth_kept:
                    kept.pop(next(iter(kept)))
        return self._pose_and_path(self._topic(traj, topic), stamp_ns, T)

    def map_poses(self, stamp_ns: int, T_w_c: np.ndarray, topic: str = MAP_POSES_TOPIC) -> bool:
        """The prior map's camera poses (N×4×4) at once, as one PosesInFrame."""
        def build() -> fm.PosesInFrame:
            Ts = np.asarray(T_w_c, dtype=np.float64).reshape(-1, 4, 4)
            return fm.PosesInFrame(timestamp=_ts(stamp_ns), frame_id=WORLD_FRAME, poses=[_pose(T) for T in Ts])
        return self._send(topic, fch.PosesInFrameChannel, stamp_ns, build)

    def _truth_at(self, traj: str | None, stamp_ns: int) -> tuple[str | None, np.ndarray | None]:
        with self._lock:
            if traj is not None:
                return traj, self._truth.get(traj, {}).get(int(stamp_ns))
            for name, kept in self._truth.items():
                if int(stamp_ns) in kept:
                    return name, kept[int(stamp_ns)]
        return None, None

    def localized(self, stamp_ns: int, T_w_c: np.ndarray, covariance: np.ndarray | None = None,
                  traj: str | None = None, topic: str = LOCALIZATION_TOPIC) -> bool:
        """A localized query pose: PoseInFrame + path on ``topic``; with the 6×6 covariance (x y z
        rotX rotY rotZ, camera centre in ``map``) the k-σ position ellipsoid on ``topic``/covariance
        and an Odometry with the full covariance on ``topic``/odometry; and, when a truth pose of
        ``traj`` (any trajectory if None) has this stamp, its error on ``/localization/errors``."""
        ok = self._pose_and_path(topic, stamp_ns, T_w_c)
        traj, truth = self._truth_at(traj, stamp_ns)
        body = cam_frame_id(traj, "cam0") if traj else "localized"
        if covariance is not None:
            self._send(f"{topic}/odometry", fch.OdometryChannel, stamp_ns, lambda: fm.Odometry(
                timestamp=_ts(stamp_ns), frame_id=WORLD_FRAME, body_frame_id=body, pose=_pose(T_w_c),
                pose_covariance=np.asarray(covariance, dtype=np.float64).reshape(36).tolist()))
            self._send(f"{topic}/covariance", fch.SceneUpdateChannel, stamp_ns,
                       lambda: self._ellipsoid(stamp_ns, T_w_c, covariance))
        if truth is not None:
            T = np.asarray(T_w_c, dtype=np.float64)
            self.localization_error(stamp_ns, f"{traj}/cam0/{int(stamp_ns)}", True,
                                    translation_error_m=float(np.linalg.norm(camera_center(T) - camera_center(truth))),
                                    rotation_error_deg=float(rotation_error_deg(T[:3, :3], truth[:3, :3])))
        return ok

    def _ellipsoid(self, stamp_ns: int, T_w_c: np.ndarray, covariance: np.ndarray) -> fm.SceneUpdate:
        ell = covariance_ellipsoid(covariance, self.cfg.covariance_sigma)
        if ell is None:
            raise InputError("covariance is not finite or not positive semi-definite")
        R, size = ell
        pose = _pose(make_pose(R, camera_center(np.asarray(T_w_c, dtype=np.float64))))
        sphere = fm.SpherePrimitive(pose=pose, size=fm.Vector3(x=float(size[0]), y=float(size[1]), z=float(size[2])),
                                    color=fm.Color(r=1.0, g=0.55, b=0.0, a=0.35))
        entity = fm.SceneEntity(timestamp=_ts(stamp_ns), frame_id=WORLD_FRAME, id="localization_covariance",
                                spheres=[sphere])
        return fm.SceneUpdate(entities=[entity])

    def localization_error(self, stamp_ns: int, frame: str, ok: bool, reason: str = "",
                           translation_error_m: float | None = None, rotation_error_deg: float | None = None,
                           values: Mapping[str, Any] | None = None) -> bool:
        """One record on ``/localization/errors``: a localized frame's error against the truth, or
        why a frame was not localized (``ok`` False, ``reason``)."""
        return self._send(LOCALIZATION_ERRORS_TOPIC, ERROR_SCHEMA, stamp_ns, lambda: _json_safe({
            "frame": frame, "stamp_ns": int(stamp_ns), "ok": bool(ok), "reason": reason,
            "translation_error_m": translation_error_m, "rotation_error_deg": rotation_error_deg,
            "values": dict(values or {})}))

    # --- correspondences -----------------------------------------------------------------------
    def correspondences(self, stamp_ns: int, image_i: np.ndarray, image_j: np.ndarray, matches: np.ndarray,
                        errors: np.ndarray | None = None, pair: Mapping[str, Any] | None = None) -> bool:
        """A correspondence pair drawn side by side (frame i left, j right, ``matches`` N×4 ``x_i y_i
        x_j y_j`` in each image's pixels, coloured by ``errors``, e.g. the loop error in px) on
        ``/correspondences/image``; with ``pair`` (the ``/correspondences/pairs`` JSON) also that
        record on ``/correspondences/pairs``."""
        c = self.cfg
        frame = str((pair or {}).get("frame_i", ""))
        ok = self._send(CORRESPONDENCES_IMAGE_TOPIC, fch.RawImageChannel, stamp_ns, lambda: _raw_image(
            stamp_ns, frame, draw_pair(image_i, image_j, matches, errors, c.max_error_px, c.max_lines, c.colormap)))
        if pair is not None:
            self.pair(stamp_ns, pair)
        return ok

    def pair(self, stamp_ns: int, pair: Mapping[str, Any]) -> bool:
        """A ``/correspondences/pairs`` record (JSON) alone."""
        return self._send(CORRESPONDENCES_PAIRS_TOPIC, PAIR_SCHEMA, stamp_ns, lambda: _json_safe(pair))

    # --- trainer -------------------------------------------------------------------------------
    def trainer_progress(self, stamp_ns: int, step: int, loss: float | None = None,
                         held_out_loss: float | None = None, values: Mapping[str, Any] | None = None) -> bool:
        """The trainer's step and losses on ``/extractor/progress`` (plot ``.loss`` against ``.step``)."""
        return self._send(PROGRESS_TOPIC, PROGRESS_SCHEMA, stamp_ns, lambda: _json_safe({
            "step": int(step), "loss": None if loss is None else float(loss),
            "held_out_loss": None if held_out_loss is None else float(held_out_loss), "values": dict(values or {})}))

    def checkpoint(self, stamp_ns: int, info: Mapping[str, Any]) -> bool:
        """A checkpoint announcement (``{path, step, sha256, extractor}``) on ``/extractor/checkpoint``."""
        return self._send(CHECKPOINT_TOPIC, CHECKPOINT_SCHEMA, stamp_ns, lambda: _json_safe(info))

    # --- diagnostics ---------------------------------------------------------------------------
    def diagnostics(self, stamp_ns: int, name: str, level: int, message: str,
                    values: Mapping[str, Any] | None = None) -> bool:
        """One diagnostic status (level 0 OK, 1 WARN, 2 ERROR, 3 STALE) as a foxglove.Log on
        ``/diagnostics``. A trainer's status (node name ending in ``extractor_trainer``) also goes to
        :meth:`trainer_progress`; a localizer's WARN / ERROR (``…localizer``) to
        :meth:`localization_error` as a failure."""
        values = dict(values or {})
        node = name.rstrip("/").rsplit("/", 1)[-1]
        if node.endswith("extractor_trainer") and _number(values.get("step")) is not None:
            self.trainer_progress(stamp_ns, int(_number(values["step"])), _number(values.get("loss")),
                                  _number(values.get("held_out_loss")), values)
        if node.endswith("localizer") and int(level) in (1, 2):
            self.localization_error(stamp_ns, str(values.get("frame", "")), False, message, values=values)
        text = message + ("" if not values else " | " + ", ".join(f"{k}={v}" for k, v in values.items()))
        return self._send(DIAGNOSTICS_TOPIC, fch.LogChannel, stamp_ns, lambda: fm.Log(
            timestamp=_ts(stamp_ns), level=LOG_LEVELS.get(int(level), fm.LogLevel.Unknown), message=text, name=name))

