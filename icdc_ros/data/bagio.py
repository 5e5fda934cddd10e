"""rosbag2 MCAP bags: topic layout (docs/design.md §4), message builders/decoders, writer and reader.

Pure rosbags (no rclpy): bags written here open in ``ros2 bag``, Foxglove, rosbags and the mcap
library. Message objects are rosbags typestore classes (ROS 2 Kilted definitions); their CDR bytes
are what the ROS graph carries, so the player can publish them raw.
"""
from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Iterable, Iterator

import numpy as np
from rosbags.interfaces import Qos, QosDurability, QosHistory, QosLiveliness, QosReliability, QosTime
from rosbags.rosbag2 import Reader, Writer
from rosbags.rosbag2.enums import CompressionFormat, CompressionMode, StoragePlugin
from rosbags.typesys import Stores, get_typestore

from icdc_ros.data import compressed
from icdc_ros.geometry.camera import PinholeCamera
from icdc_ros.geometry.poses import pose_from_tq, pose_to_tq
from icdc_ros.utils import InputError, logger

if TYPE_CHECKING:
    from icdc_ros.data.bag_recovery import McapScan, RecoveredBag

TYPESTORE = get_typestore(Stores.ROS2_KILTED)
T = TYPESTORE.types
Time = T["builtin_interfaces/msg/Time"]
Header = T["std_msgs/msg/Header"]
Image = T["sensor_msgs/msg/Image"]
CompressedImage = T["sensor_msgs/msg/CompressedImage"]
CameraInfo = T["sensor_msgs/msg/CameraInfo"]
RegionOfInterest = T["sensor_msgs/msg/RegionOfInterest"]
PoseStamped = T["geometry_msgs/msg/PoseStamped"]
Pose = T["geometry_msgs/msg/Pose"]
Point = T["geometry_msgs/msg/Point"]
Quaternion = T["geometry_msgs/msg/Quaternion"]
String = T["std_msgs/msg/String"]

IMAGE, CAMERA_INFO, POSE_STAMPED, STRING = (
    "sensor_msgs/msg/Image", "sensor_msgs/msg/CameraInfo", "geometry_msgs/msg/PoseStamped", "std_msgs/msg/String")
COMPRESSED_IMAGE = "sensor_msgs/msg/CompressedImage"
COMPRESSED_SUFFIX = "/compressed"  # image_transport's topic of a compressed image: <image topic>/compressed

WORLD_FRAME = "map"


def _qos(latched: bool) -> Qos:
    zero = QosTime(0, 0)
    inf = QosTime(0x7FFFFFFF, 0xFFFFFFFF)
    return Qos(QosHistory.KEEP_LAST, 1 if latched else 10, QosReliability.RELIABLE,
               QosDurability.TRANSIENT_LOCAL if latched else QosDurability.VOLATILE,
               inf, inf, QosLiveliness.AUTOMATIC, inf if not latched else zero, False)


# --- topic names (full names inside bags; docs/design.md §4) -------------------------------------------

def topic(traj: str, name: str) -> str:
    """Full topic name ``/<traj>/<name>``, e.g. topic('BC1', 'camera/image_raw')."""
    return f"/{traj}/{name}"


def cam_ns(cam: str) -> str:
    """Topic namespace of a camera: cam0 → 'camera', cam1 → 'camera1'."""
    if cam == "cam0":
        return "camera"
    if cam == "cam1":
        return "camera1"
    raise InputError(f"unknown camera {cam!r} (expected cam0 or cam1)")


def frame_id(traj: str, cam: str) -> str:
    return f"{traj}_{cam}"


def frame_identity(traj: str, cam: str, stamp_ns: int) -> str:
    """docs/design.md §3: ``<traj>/<cam>/<stamp_ns>`` (also the image name in COLMAP models and h5 files)."""
    return f"{traj}/{cam}/{int(stamp_ns)}"


def parse_frame_identity(name: str) -> tuple[str, str, int]:
    parts = name.split("/")
    if len(parts) != 3 or not parts[2].isdigit():
        raise InputError(f"not a frame identity <traj>/<cam>/<stamp_ns>: {name!r}")
    return parts[0], parts[1], int(parts[2])


# --- message builders and decoders ---------------------------------------------------------------

def stamp_msg(stamp_ns: int):
    return Time(sec=int(stamp_ns // 1_000_000_000), nanosec=int(stamp_ns % 1_000_000_000))


def stamp_ns_of(header) -> int:
    return int(header.stamp.sec) * 1_000_000_000 + int(header.stamp.nanosec)


def header(stamp_ns: int, frame: str):
    return Header(stamp=stamp_msg(stamp_ns), frame_id=frame)


_ENCODINGS = {("uint8", 1): "mono8", ("uint8", 3): "rgb8", ("float32", 1): "32FC1", ("uint16", 1): "mono16"}
_DECODE = {"mono8": (np.uint8, 1), "rgb8": (np.uint8, 3), "bgr8": (np.uint8, 3), "32FC1": (np.float32, 1),
           "mono16": (np.uint16, 1), "16UC1": (np.uint16, 1)}


def image_body(array: np.ndarray, encoding: str | None = None) -> dict:
    """The sensor_msgs/Image fields but the header (height, width, encoding, is_bigendian, step,
    data as uint8) of a raw image array: H×W (mono8, 32FC1, mono16) or H×W×3 uint8 (rgb8).
    ``encoding`` names another layout of the same array (bgr8 for H×W×3 uint8, 16UC1 for H×W
    uint16)."""
    a = np.ascontiguousarray(array)
    ch = 1 if a.ndim == 2 else a.shape[2]
    enc = _ENCODINGS.get((str(a.dtype), ch))
    if enc is None:
        raise InputError(f"unsupported image array dtype={a.dtype} shape={a.shape}")
    if encoding is not None and encoding != enc:
        if encoding not in _DECODE or _DECODE[encoding] != (a.dtype.type, ch):
            raise InputError(f"encoding {encoding!r} does not fit an image array dtype={a.dtype} shape={a.shape}")
        enc = encoding
    h, w = a.shape[:2]
    return dict(height=h, width=w, encoding=enc, is_bigendian=0, step=w * ch * a.dtype.itemsize,
                data=a.reshape(-1).view(np.uint8))


def image_msg(array: np.ndarray, stamp_ns: int, frame: str, encoding: str | None = None):
    """sensor_msgs/Image from H×W (mono8, 32FC1, mono16) or H×W×3 uint8 (rgb8; bgr8 when
    ``encoding='bgr8'``)."""
    return Image(header=header(stamp_ns, frame), **image_body(array, encoding))


def image_from_msg(msg) -> np.ndarray:
    """H×W or H×W×3 array from a sensor_msgs/Image (rosbags or rclpy object); bgr8 becomes rgb."""
    if msg.encoding not in _DECODE:
        raise InputError(f"unsupported image encoding {msg.encoding!r}")
    dtype, ch = _DECODE[msg.encoding]
    raw = np.asarray(msg.data, dtype=np.uint8) if not isinstance(msg.data, np.ndarray) else msg.data
    itemsize = np.dtype(dtype).itemsize
    rows = raw.reshape(msg.height, msg.step)[:, : msg.width * ch * itemsize]
    a = np.ascontiguousarray(rows).view(dtype)
    if msg.is_bigendian and itemsize > 1:
        a = a.byteswap()
    a = a.reshape(msg.height, msg.width, ch) if ch > 1 else a.reshape(msg.height, msg.width)
    return a[..., ::-1].copy() if msg.encoding == "bgr8" else a


def compressed_image_msg(array: np.ndarray, stamp_ns: int, frame: str, fmt: str,
                         quality: int = compressed.DEFAULT_JPEG_QUALITY, encoding: str | None = None):
    """sensor_msgs/CompressedImage (png or jpeg, image_transport's ``format`` field) of a raw image
    array (as ``image_msg`` takes it)."""
    format_str, data = compressed.encode_image(array, fmt, quality=quality, encoding=encoding)
    return CompressedImage(header=header(stamp_ns, frame), format=format_str,
                           data=np.frombuffer(data, dtype=np.uint8))


def compress_msg(msg, fmt: str, quality: int = compressed.DEFAULT_JPEG_QUALITY):
    """CompressedImage with the same header as a raw sensor_msgs/Image."""
    array = image_from_msg(msg)
    enc = msg.encoding if msg.encoding in ("bgr8", "16UC1") else None
    if enc == "bgr8":
        array = array[..., ::-1]  # image_from_msg hands colour back in rgb order
    format_str, data = compressed.encode_image(array, fmt, quality=quality, encoding=enc)
    return CompressedImage(header=msg.header, format=format_str, data=np.frombuffer(data, dtype=np.uint8))


def decompress_msg(msg):
    """Raw sensor_msgs/Image (same header; encoding as decoded: mono8, rgb8, bgr8 or 16UC1) of a
    CompressedImage (rosbags or rclpy object); undecodable data raises InputError."""
    array, enc = compressed.decode_image(msg.format, msg.data)
    return Image(header=msg.header, **image_body(array, enc))


def image_from_compressed(msg) -> np.ndarray:
    """H×W or H×W×3 array (colour in rgb order, as ``image_from_msg``) of a CompressedImage."""
    array, enc = compressed.decode_image(msg.format, msg.data)
    return array[..., ::-1].copy() if enc == "bgr8" else array


def camera_info_msg(cam: PinholeCamera, stamp_ns: int, frame: str, baseline_m: float = 0.0):
    """CameraInfo of a rectified pinhole camera; for the right camera of a stereo pair P[0,3] =
    −fx·baseline (REP 104)."""
    K = cam.K
    P = np.zeros((3, 4))
    P[:3, :3] = K
    P[0, 3] = -cam.fx * baseline_m
    return CameraInfo(
        header=header(stamp_ns, frame), height=cam.height, width=cam.width, distortion_model="plumb_bob",
        d=np.zeros(5), k=K.reshape(-1), r=np.eye(3).reshape(-1), p=P.reshape(-1), binning_x=0, binning_y=0,
        roi=RegionOfInterest(x_offset=0, y_offset=0, height=0, width=0, do_rectify=False))


def camera_from_info(msg) -> PinholeCamera:
    k = np.asarray(msg.k, dtype=np.float64).reshape(3, 3)
    return PinholeCamera.from_K(k, msg.width, msg.height)


def baseline_from_info(msg) -> float:
    p = np.asarray(msg.p, dtype=np.float64).reshape(3, 4)
    return float(-p[0, 3] / p[0, 0]) if p[0, 0] else 0.0


def pose_msg(T_w_c: np.ndarray, stamp_ns: int, frame: str = WORLD_FRAME):
    t, q = pose_to_tq(T_w_c)
    return PoseStamped(header=header(stamp_ns, frame), pose=Pose(
        position=Point(x=float(t[0]), y=float(t[1]), z=float(t[2])),
        orientation=Quaternion(x=float(q[0]), y=float(q[1]), z=float(q[2]), w=float(q[3]))))


def pose_from_msg(msg) -> np.ndarray:
    p = msg.pose.position
    o = msg.pose.orientation
    return pose_from_tq([p.x, p.y, p.z], [o.x, o.y, o.z, o.w])


def string_msg(text: str):
    return String(data=text)


def serialize(msg, msgtype: str) -> bytes:
    return bytes(TYPESTORE.serialize_cdr(msg, msgtype))


def deserialize(data: bytes, msgtype: str):
    return TYPESTORE.deserialize_cdr(data, msgtype)


# --- writer --------------------------------------------------------------------------------------

class BagWriter:
    """Write a rosbag2 MCAP bag (zstd chunk compression). Use as a context manager; the bag
    directory is created at a temporary sibling path and renamed into place only on success, so a
    crash never leaves a half bag at ``path``."""

    def __init__(self, path: Path, metadata: dict[str, str] | None = None, compress: bool = True):
        self.path = Path(path)
        self.metadata = metadata or {}
        self.compress = compress
        self._conns: dict[str, object] = {}
        self._writer: Writer | None = None

    def __enter__(self) -> "BagWriter":
        import tempfile

        self.path.parent.mkdir(parents=True, exist_ok=True)
        # Stage in a hidden sibling folder, under the final name (the .mcap file is named after it).
        self._staging = Path(tempfile.mkdtemp(dir=self.path.parent, prefix=f".{self.path.name}.staging-"))
        self._writer = Writer(self._staging / self.path.name, version=9, storage_plugin=StoragePlugin.MCAP)
        if self.compress:
            self._writer.set_compression(CompressionMode.STORAGE, CompressionFormat.ZSTD)
        for k, v in self.metadata.items():
            self._writer.set_custom_data(k, v)
        self._writer.open()
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        import shutil

        assert self._writer is not None
        try:
            self._writer.close()
            if exc_type is None:
                if self.path.exists():
                    shutil.rmtree(self.path)
                (self._staging / self.path.name).rename(self.path)
        finally:
            shutil.rmtree(self._staging, ignore_errors=True)

    def write(self, topic_name: str, msgtype: str, stamp_ns: int, msg, latched: bool = False) -> None:
        self.write_cdr(topic_name, msgtype, stamp_ns, serialize(msg, msgtype), latched)

    def write_cdr(self, topic_name: str, msgtype: str, stamp_ns: int, data: bytes, latched: bool = False) -> None:
        """Write a message already serialised (CDR bytes, e.g. a record copied from another bag)."""
        conn = self._conns.get(topic_name)
        if conn is None:
            conn = self._writer.add_connection(topic_name, msgtype, typestore=TYPESTORE,
                                               offered_qos_profiles=[_qos(latched)])
            self._conns[topic_name] = conn
        self._writer.write(conn, int(stamp_ns), data)


# --- reader --------------------------------------------------------------------------------------

@dataclass(frozen=True)
class BagMessage:
    topic: str
    msgtype: str
    stamp_ns: int
    data: bytes

    def decode(self):
        return deserialize(self.data, self.msgtype)


class DecompressedMessage:
    """A bag's CompressedImage record seen as the raw sensor_msgs/Image on the image topic (the
    name without ``/compressed``). Decoded on first use: ``decode()`` gives the Image, ``data`` its
    CDR bytes; undecodable data raises InputError there. Same interface as BagMessage."""

    msgtype = IMAGE

    def __init__(self, topic: str, stamp_ns: int, compressed_data: bytes):
        self.topic = topic
        self.stamp_ns = stamp_ns
        self.compressed_data = compressed_data
        self._image = None

    def decode(self):
        if self._image is None:
            try:
                self._image = decompress_msg(deserialize(self.compressed_data, COMPRESSED_IMAGE))
            except InputError as exc:
                raise InputError(f"{self.topic}{COMPRESSED_SUFFIX} at {self.stamp_ns} ns: {exc}") from exc
        return self._image

    @property
    def data(self) -> bytes:
        return serialize(self.decode(), IMAGE)


def raw_image_topic(topic_name: str, msgtype: str) -> str | None:
    """The image topic a compressed one stands for (``/A/camera/image_raw/compressed`` carrying
    CompressedImage → ``/A/camera/image_raw``); None for every other topic."""
    if msgtype == COMPRESSED_IMAGE and topic_name.endswith(COMPRESSED_SUFFIX):
        return topic_name[: -len(COMPRESSED_SUFFIX)]
    return None


def read_plan(connections, topics: Iterable[str] | None, decompress: bool) -> list[tuple[object, str | None]]:
    """(connection, raw image name when its records are to be decoded, else None) of the
    connections a read asks for. With ``decompress``, ``X/compressed`` is read as ``X`` unless the
    bag also holds a raw ``X`` or the request names ``X/compressed`` itself."""
    present = {c.topic for c in connections}
    wanted = None if topics is None else set(topics)
    plan = []
    for c in connections:
        raw = raw_image_topic(c.topic, c.msgtype) if decompress else None
        if raw is not None and (raw in present or (wanted is not None and c.topic in wanted)):
            raw = None
        name = raw or c.topic
        if wanted is None or name in wanted:
            plan.append((c, raw))
    return plan


def bag_topics(path: Path, decompress: bool = True) -> dict[str, str]:
    """Topic → msgtype of a bag as ``iter_bag`` yields them (with ``decompress``, a compressed
    image topic appears as its raw image topic with sensor_msgs/Image)."""
    reader = open_bag(path)
    try:
        return {raw or c.topic: IMAGE if raw else c.msgtype for c, raw in read_plan(reader.connections, None, decompress)}
    finally:
        reader.close()


def open_bag(path: Path) -> Reader | RecoveredBag:
    """Open a rosbag2 directory (or its .mcap file's folder); clear error when it is not a bag.

    An intact bag opens with the rosbags reader (indexed, fast). A bag whose MCAP file was cut
    short opens as a ``RecoveredBag`` holding every complete chunk, with one warning per file
    naming it and how much was recovered; a file that is not MCAP at all is refused."""
    path = Path(path)
    if path.is_file() and path.suffix == ".mcap":
        path = path.parent
    if not (path / "metadata.yaml").is_file():
        raise InputError(f"{path} is not a rosbag2 bag directory (no metadata.yaml)")
    try:
        reader = Reader(path)
        reader.open()
    except Exception as exc:  # rosbags raises several error types for damaged bags
        recovered = _recover_truncated(path)
        if recovered is None:
            raise InputError(f"cannot open bag {path}: {exc}") from exc
        return recovered
    return reader


_SCANS: dict[tuple[str, int, int], McapScan] = {}  # (file, size, mtime) → its scan; a file warns once
_MAX_SCANS = 64


def _scan_once(file: Path, bag: Path, expected_messages: int | None) -> McapScan:
    """The scan of one storage file, cached per file state; the first scan of a cut-short file logs
    the one warning about it."""
    from icdc_ros.data.bag_recovery import scan_mcap

    st = file.stat()
    key = (str(file.resolve()), st.st_size, st.st_mtime_ns)
    scan = _SCANS.get(key)
    if scan is None:
        scan = scan_mcap(file)
        if not scan.complete and scan.chunks:
            of = f" of {expected_messages}" if expected_messages is not None else ""
            logger.warning("bag %s: %s %s; replaying its complete chunks: %d%s messages, %d of %d bytes",
                           bag, file, scan.problem, scan.message_count, of, scan.valid_bytes, scan.size)
        if len(_SCANS) >= _MAX_SCANS:
            _SCANS.pop(next(iter(_SCANS)))
        _SCANS[key] = scan
    return scan


def _recover_truncated(path: Path) -> RecoveredBag | None:
    """The complete chunks of a bag whose MCAP storage is cut short; None when the bag is not of that
    kind (unreadable metadata, another storage, or files that are whole: the rosbags error stands)."""
    import yaml

    from icdc_ros.data.bag_recovery import RecoveredBag

    try:
        info = yaml.safe_load((path / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
        files = [path / Path(x).name for x in info["relative_file_paths"]]
        if info.get("storage_identifier") != "mcap" or (info.get("compression_mode") or "").lower() not in ("", "none"):
            return None
        expected = info.get("message_count")
    except Exception:
        return None
    if not files or not all(f.is_file() for f in files):
        return None
    try:
        scans = [_scan_once(f, path, expected if len(files) == 1 else None) for f in files]
    except InputError as exc:
        raise InputError(f"cannot open bag {path}: {exc}") from exc
    if all(s.complete for s in scans):
        return None
    if not any(s.chunks for s in scans):
        cut = next(s for s in scans if not s.complete)
        raise InputError(f"cannot open bag {path}: {cut.path} {cut.problem}, before its first complete chunk "
                         f"(nothing to replay)")
    return RecoveredBag(path, scans)


def bag_metadata(path: Path) -> dict[str, str]:
    """The bag's ``custom_data`` (domain labels etc.)."""
    import yaml

    reader = open_bag(path)  # validates the bag
    reader.close()
    path = Path(path).parent if Path(path).is_file() else Path(path)
    meta = yaml.safe_load((path / "metadata.yaml").read_text())
    return dict(meta.get("rosbag2_bagfile_information", {}).get("custom_data") or {})


def bag_trajectory(path: Path) -> str:
    """Trajectory name stored in the bag's metadata (``icdc.trajectory``)."""
    meta = bag_metadata(path)
    if "icdc.trajectory" not in meta:
        raise InputError(f"bag {path} has no icdc.trajectory in its metadata custom_data")
    return meta["icdc.trajectory"]


def iter_bag(path: Path, topics: Iterable[str] | None = None,
             decompress: bool = True) -> Iterator[BagMessage | DecompressedMessage]:
    """Messages of a bag in log-time order, raw (CDR bytes); a damaged bag raises InputError naming it.

    With ``decompress`` (default) a bag recorded compressed reads like a raw one: records of
    ``X/compressed`` (CompressedImage) come as DecompressedMessage on ``X`` (sensor_msgs/Image),
    unless the bag also holds ``X`` or ``topics`` names ``X/compressed``. ``decompress=False``
    gives every record as it is stored.
    """
    reader = open_bag(path)
    try:
        plan = read_plan(reader.connections, topics, decompress)
        if topics is not None and not plan:
            return  # none of the requested topics is in this bag (rosbags reads *all* for an empty list)
        raw_of = {c.id: raw for c, raw in plan}
        try:
            for conn, stamp, data in reader.messages(connections=[c for c, _ in plan]):
                raw = raw_of[conn.id]
                if raw is None:
                    yield BagMessage(conn.topic, conn.msgtype, int(stamp), bytes(data))
                else:
                    yield DecompressedMessage(raw, int(stamp), bytes(data))
        except InputError:
            raise
        except Exception as exc:
            raise InputError(f"bag {path} is damaged or truncated: {exc}") from exc
    finally:
        reader.close()


def domain_labels(path: Path) -> dict:
    """Domain labels (JSON) from the bag metadata."""
    meta = bag_metadata(path)
    return json.loads(meta.get("icdc.domain", "{}"))
