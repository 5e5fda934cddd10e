"""Replay scheduler (no rclpy): the core of the ``bag_player`` node and ``icdc play``.

It turns one or more bags into one lazy stream of ``PlayItem`` (published topic name, type, bag
stamp, replay time, /clock value, CDR bytes) that the node publishes as it is; memory stays bounded
(rosbags reads chunk by chunk; the start-aligned merge holds one message per bag).

Timeline (docs/design.md §4):

- ``align='sequential'`` (default): bags play one after another; a bag's replay time is its time
  since its first message plus the durations of the bags before it; /clock = the bag's stamp;
- ``align='start'``: every bag's first stamp is aligned to the first bag's; messages are merged by
  replay time; /clock = first bag's start + replay time. Headers keep their original stamps.
- ``start_offset_s`` skips the first seconds of the timeline (latched topics such as ``domain``
  are still published, at once); ``loop`` repeats the timeline from the offset (``max_loops`` passes,
  0 = until stopped). With ``shift_stamps``, pass k publishes every header stamp, bag stamp and /clock
  ``k × (duration + LOOP_GAP_NS)`` later (the header is rewritten in the CDR bytes; messages without a
  header, such as ``domain``, stay as they are), so that downstream nodes see new frames on each pass
  and a pass's first frame never shares a stamp with the previous pass's last one.
- ``PlayItem.play_ns`` is the paced time since the replay started (offset and loops applied);
  ``Pacer`` maps it to wall time with the rate factor (rate ≤ 0: as fast as possible).

Topic filter entries are full names (``/BC1/camera/image_raw``) or suffixes of the name
(``camera/pose`` selects it for every trajectory). ``namespace_remap`` entries ``OLD=NEW`` replace a
leading name prefix (``/BC1=/query``: ``/BC1/camera/pose`` → ``/query/camera/pose``).
With ``poses_file`` (docs/design.md §5 poses.txt, T_w_c, quaternion x y z w), ``/<traj>/camera/pose`` and
``/<traj>/camera1/pose`` carry the file's pose of frame ``<traj>/cam0|cam1/<stamp_ns>``; a frame
missing from the file gets no pose message (counted in ``Player.poses_missing``) so refined and
unrefined poses never mix.

Compressed camera images (sensor_msgs/CompressedImage on ``<image topic>/compressed``) replay as
they are stored, or with ``decompress`` decoded to sensor_msgs/Image on the image topic itself
(``bagio.iter_bag``'s rule; a record that does not decode is reported and skipped). A filter entry
that selects an image topic also selects its compressed twin.

A bag that is missing, not a bag, truncated or damaged is reported (``Player.errors`` + log) and
skipped; playing continues with the next bag.
"""
from __future__ import annotations

import heapq
import struct
import time
from functools import lru_cache
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Iterator, Sequence

from icdc_ros.data import bagio
from icdc_ros.data.poses_io import read_poses_txt  # noqa: F401  (the one poses.txt reader, re-exported)
from icdc_ros.utils import InputError, logger

ALIGN_MODES = ("sequential", "start")
POSE_TOPICS = {"camera/pose": "cam0", "camera1/pose": "cam1"}
LOOP_GAP_NS = 1_000_000_000  # extra stamp shift per pass with shift_stamps (a visible gap between passes)
MAX_ERRORS = 100  # error texts kept (the first); later ones are counted in Player.errors_dropped


@lru_cache(maxsize=None)
def has_header(msgtype: str) -> bool:
    """Whether ``msgtype``'s first field is a std_msgs/Header (its stamp then opens the CDR body)."""
    try:
        fields = bagio.TYPESTORE.fielddefs[msgtype][1]
    except KeyError:
        return False
    return bool(fields) and fields[0][0] == "header" and fields[0][1][1] == "std_msgs/msg/Header"


def shift_header_stamp(data: bytes, delta_ns: int) -> bytes:
    """CDR bytes of a message whose first field is a std_msgs/Header, with the header stamp
    ``delta_ns`` later (the sec/nanosec pair right after the 4-byte encapsulation header)."""
    order = "<" if data[1] & 1 else ">"
    sec, nsec = struct.unpack_from(order + "iI", data, 4)
    total = sec * 1_000_000_000 + nsec + int(delta_ns)
    return data[:4] + struct.pack(order + "iI", total // 1_000_000_000, total % 1_000_000_000) + data[12:]


# --- bag discovery, topic filter and remap -----------------------------------------------------

def find_bags(paths: Sequence[Path | str]) -> tuple[list[Path], list[str]]:
    """Expand bag arguments: a bag directory or its .mcap file is itself; another directory stands
    for every bag below it (sorted, recursive). Returns (bags, errors for paths that hold none)."""
    bags, errors = [], []
    for p in map(Path, paths):
        if p.is_file() and p.suffix == ".mcap":
            p = p.parent
        if (p / "metadata.yaml").is_file():
            bags.append(p)
        elif p.is_dir():
            found = sorted(m.parent for m in p.rglob("metadata.yaml")
                           if not any(part.startswith(".") for part in m.relative_to(p).parts))
            bags += found
            if not found:
                errors.append(f"{p}: no rosbag2 bag (metadata.yaml) found below it")
        else:
            errors.append(f"{p}: no such bag (not a rosbag2 directory or .mcap file)")
    return bags, errors


def parse_remaps(entries: Sequence[str]) -> list[tuple[str, str]]:
    """``OLD=NEW`` name-prefix remaps, both absolute ROS names (e.g. ``/BC1=/query``)."""
    out = []
    for e in entries:
        old, sep, new = e.partition("=")
        old, new = old.strip().rstrip("/"), new.strip().rstrip("/")
        if not sep or not old.startswith("/") or not (new.startswith("/") or new == ""):
            raise InputError(f"namespace_remap entry {e!r}: expected OLD=NEW with absolute names, e.g. /BC1=/query")
        out.append((old, new))
    return out


def remap_topic(name: str, remaps: Sequence[tuple[str, str]]) -> str:
    """Apply the first matching prefix remap (whole name tokens only)."""
    for old, new in remaps:
        if name == old or name.startswith(old + "/"):
            return (new + name[len(old):]) or "/"
    return name


def topic_selected(name: str, filters: Sequence[str]) -> bool:
    """Empty filter = all; an entry with a leading '/' is a full name, otherwise a name suffix."""
    return not filters or any(name == f if f.startswith("/") else name.endswith("/" + f.strip("/"))
                              for f in filters)


# --- the scheduler -----------------------------------------------------------------------------

@dataclass
class PlayerConfig:
    bags: Sequence[Path | str]
    rate: float = 1.0
    loop: bool = False
    start_offset_s: float = 0.0
    topics: Sequence[str] = ()
    poses_file: Path | str | None = None
    align: str = "sequential"
    namespace_remap: Sequence[str] = ()
    max_loops: int = 0  # with loop: stop after this many passes (0 = forever)
    shift_stamps: bool = False  # with loop: pass k's stamps k × (duration + LOOP_GAP_NS) later
    decompress: bool = False  # compressed camera images → raw sensor_msgs/Image on the image topic


@dataclass(frozen=True)
class PlayItem:
    topic: str      # published name (remapped)
    msgtype: str    # 'sensor_msgs/msg/Image' …
    stamp_ns: int   # the bag's log time (= header stamp for icdc bags)
    play_ns: int    # paced replay time since start (offset and loops applied), before the rate factor
    clock_ns: int   # /clock value
    data: bytes     # CDR
    latched: bool
    bag: int        # index into Player.bags
    loop: int


@dataclass
class BagInfo:
    path: Path
    start_ns: int
    end_ns: int
    topics: dict[str, tuple[str, bool]]  # bag topic → (msgtype, latched)
    counts: dict[str, int]


def _bag_info(path: Path, decompress: bool = False) -> BagInfo:
    reader = bagio.open_bag(path)
    try:
        topics, counts = {}, {}
        for c, raw in bagio.read_plan(reader.connections, None, decompress):
            qos = getattr(c.ext, "offered_qos_profiles", None) or []
            latched = any(getattr(q.durability, "name", "") == "TRANSIENT_LOCAL" for q in qos) \
                or c.topic.endswith("/domain")
            name = raw or c.topic  # with decompress, X/compressed plays as X (sensor_msgs/Image)
            topics[name] = (bagio.IMAGE if raw else c.msgtype, latched)
            counts[name] = counts.get(name, 0) + int(c.msgcount)
        if not reader.message_count:
            raise InputError(f"bag {path} holds no messages")
        # rosbags end_time is one past the last stamp
        return BagInfo(Path(path), int(reader.start_time), int(reader.end_time) - 1, topics, counts)
    finally:
        reader.close()


class Player:
    """Lazy replay stream over bags; iterate it for ``PlayItem``s in publishing order."""

    def __init__(self, config: PlayerConfig):
        if config.align not in ALIGN_MODES:
            raise InputError(f"align must be one of {ALIGN_MODES}, got {config.align!r}")
        if config.start_offset_s < 0:
            raise InputError(f"start_offset_s must be ≥ 0, got {config.start_offset_s}")
        self.config = config
        self.remaps = parse_remaps(config.namespace_remap)
        self.poses = read_poses_txt(Path(config.poses_file)) if config.poses_file else None
        self.errors: list[str] = []
        self.errors_dropped = 0
        self.poses_missing = 0
        paths, errs = find_bags(config.bags)
        for e in errs:
            self._error(e)
        self.bags: list[BagInfo] = []
        for p in paths:
            try:
                self.bags.append(_bag_info(p, config.decompress))
            except InputError as exc:
                self._error(f"skipping bag: {exc}")
        self.offset_ns = int(round(config.start_offset_s * 1e9))
        starts = [b.start_ns for b in self.bags]
        if config.align == "sequential":
            self._shift = [int(sum(b.end_ns - b.start_ns for b in self.bags[:i])) for i in range(len(self.bags))]
            self.duration_ns = int(sum(b.end_ns - b.start_ns for b in self.bags))
        else:
            self._shift = [0] * len(self.bags)
            self.duration_ns = max((b.end_ns - b.start_ns for b in self.bags), default=0)
        self._clock0 = starts[0] if starts else 0
        if self.bags and self.offset_ns > self.duration_ns:
            raise InputError(f"start_offset_s={config.start_offset_s} is past the end of the bags "
                             f"({self.duration_ns / 1e9:.3f} s)")

    def _error(self, text: str) -> None:
        if len(self.errors) < MAX_ERRORS:
            self.errors.append(text)
            logger.error("%s", text)
        else:
            self.errors_dropped += 1

    def _selected(self, b: BagInfo) -> list[str]:
        def selected(t: str) -> bool:
            raw = bagio.raw_image_topic(t, b.topics[t][0])
            return topic_selected(t, self.config.topics) or (raw is not None and topic_selected(raw, self.config.topics))
        return [t for t in b.topics if selected(t)]

    @property
    def topics(self) -> dict[str, tuple[str, bool]]:
        """Published (remapped) topic → (msgtype, latched), over all playable bags."""
        out: dict[str, tuple[str, bool]] = {}
        for b in self.bags:
            for t in self._selected(b):
                out[remap_topic(t, self.remaps)] = b.topics[t]
        return out

    @property
    def messages_per_pass(self) -> int:
        """Messages of one pass on the selected topics (from the bag metadata; an estimate when a
        start offset is set)."""
        n = sum(b.counts[t] for b in self.bags for t in self._selected(b))
        if self.offset_ns and self.duration_ns:
            n = int(n * max(0.0, 1 - self.offset_ns / self.duration_ns))
        return n

    def _bag_stream(self, i: int) -> Iterator[tuple[int, int, bagio.BagMessage]]:
        """(timeline ns, bag index, message) of one bag; a damaged bag ends its stream with an error."""
        b = self.bags[i]
        try:
            for m in bagio.iter_bag(b.path, self._selected(b), decompress=self.config.decompress):
                yield m.stamp_ns - b.start_ns + self._shift[i], i, m
        except InputError as exc:
            self._error(f"stopping bag {i} ({b.path}) early: {exc}")

    def _one_pass(self) -> Iterator[tuple[int, int, bagio.BagMessage]]:
        if self.config.align == "sequential":
            for i in range(len(self.bags)):
                yield from self._bag_stream(i)
        else:
            yield from heapq.merge(*(self._bag_stream(i) for i in range(len(self.bags))), key=lambda x: (x[0], x[1]))

    def __iter__(self) -> Iterator[PlayItem]:
        loop_ns = max(self.duration_ns - self.offset_ns, 0)
        k = 0
        while self.bags:
            n = 0
            for t, i, m in self._one_pass():
                if t < self.offset_ns and not self.bags[i].topics[m.topic][1]:
                    continue
                try:
                    data = self._substitute_pose(m)
                except InputError as exc:  # a compressed image that does not decode (decompress)
                    self._error(f"skipping a message of bag {i} ({self.bags[i].path}): {exc}")
                    continue
                if data is None:
                    continue
                clock = m.stamp_ns if self.config.align == "sequential" else self._clock0 + t
                stamp, shift = m.stamp_ns, k * self.stamp_shift_ns
                if shift:
                    stamp, clock = stamp + shift, clock + shift
                    if has_header(m.msgtype):
                        data = shift_header_stamp(data, shift)
                n += 1
                yield PlayItem(remap_topic(m.topic, self.remaps), m.msgtype, stamp,
                               k * loop_ns + max(t - self.offset_ns, 0), clock, data,
                               self.bags[i].topics[m.topic][1], i, k)
            k += 1
            if not (self.config.loop and n) or (self.config.max_loops and k >= self.config.max_loops):
                break
        if self.poses_missing:
            logger.warning("%d pose messages had no frame in %s and were not published",
                           self.poses_missing, self.config.poses_file)

    @property
    def stamp_shift_ns(self) -> int:
        """Stamp shift between two passes (0 without ``loop`` and ``shift_stamps``)."""
        if not (self.config.loop and self.config.shift_stamps):
            return 0
        return self.duration_ns + LOOP_GAP_NS

    def _substitute_pose(self, m: bagio.BagMessage) -> bytes | None:
        """The message's CDR bytes, or for camera poses with a poses file the file's pose (None:
        frame not in the file)."""
        if self.poses is None or m.msgtype != bagio.POSE_STAMPED:
            return m.data
        traj, _, rest = m.topic.lstrip("/").partition("/")
        cam = POSE_TOPICS.get(rest)
        if cam is None:
            return m.data
        msg = m.decode()
        stamp = bagio.stamp_ns_of(msg.header)
        T = self.poses.get(bagio.frame_identity(traj, cam, stamp))
        if T is None:
            self.poses_missing += 1
            return None
        return bagio.serialize(bagio.pose_msg(T, stamp, msg.header.frame_id), bagio.POSE_STAMPED)


@dataclass
class Pacer:
    """Wall-clock pacing: an item is due at ``start + play_ns / rate``; rate ≤ 0 → always due."""

    rate: float
    now_ns: Callable[[], int] = field(default=time.monotonic_ns)
    start_ns: int | None = None

    def start(self) -> None:
        self.start_ns = self.now_ns()

    def wait_ns(self, play_ns: int) -> int:
        """Nanoseconds until the item at ``play_ns`` is due (≤ 0: due now)."""
        if self.rate <= 0:
            return 0
        if self.start_ns is None:
            self.start()
        return int(self.start_ns + play_ns / self.rate - self.now_ns())
