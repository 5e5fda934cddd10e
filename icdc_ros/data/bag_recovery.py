"""Reading what a truncated rosbag2 MCAP bag holds: its complete chunks.

A bag whose ``.mcap`` file was cut short (a copy that stopped, a full disk, a recorder killed
before its summary was written) has no footer, so the indexed reader refuses it whole although
every chunk written before the cut is intact. ``scan_mcap`` walks the file's records from the
start (record framing by hand, record bodies parsed by the ``mcap`` package) and stops at the first
record that is incomplete or fails its checks (decompression, CRC); ``RecoveredBag`` replays the
complete chunks with the same interface and the same message order as the rosbags reader
(log time; ties by chunk position, then by position within the chunk).

Only the chunked layout that rosbag2 and ``bagio.BagWriter`` write is recovered: messages outside
chunks are not.
"""
from __future__ import annotations

import heapq
import struct
from dataclasses import dataclass, field
from io import BytesIO
from pathlib import Path
from typing import Collection, Iterator

from mcap.data_stream import ReadDataStream
from mcap.opcode import Opcode
from mcap.records import Channel, Chunk, Message, Schema
from mcap.stream_reader import breakup_chunk
from rosbags.interfaces import (
    Connection,
    ConnectionExtRosbag2,
    MessageDefinition,
    MessageDefinitionFormat,
    TopicInfo,
)
from rosbags.rosbag2.metadata import parse_qos

from icdc_ros.utils import InputError

MCAP_MAGIC = b"\x89MCAP0\r\n"
_RECORD_HEAD = struct.Struct("<BQ")
_MSGDEF_FORMATS = {"ros2msg": MessageDefinitionFormat.MSG, "ros2idl": MessageDefinitionFormat.IDL,
                   "omgidl": MessageDefinitionFormat.IDL}


@dataclass(frozen=True)
class ChunkSpan:
    """A complete chunk: where its record body lies in the file, its time range, messages per channel."""

    offset: int
    length: int
    start_ns: int
    end_ns: int
    counts: dict[int, int]


@dataclass
class McapScan:
    """What a front-to-back walk of one MCAP file found."""

    path: Path
    size: int                 # file size in bytes
    valid_bytes: int          # end of the last record read whole and valid
    complete: bool            # reached the footer and the closing magic
    problem: str              # why the walk stopped early ('' when complete)
    schemas: dict[int, Schema] = field(default_factory=dict)
    channels: dict[int, Channel] = field(default_factory=dict)
    chunks: list[ChunkSpan] = field(default_factory=list)

    @property
    def message_count(self) -> int:
        return sum(sum(c.counts.values()) for c in self.chunks)


def is_mcap(path: Path) -> bool:
    """Whether the file starts with the MCAP magic."""
    with open(path, "rb") as f:
        return f.read(len(MCAP_MAGIC)) == MCAP_MAGIC


def _chunk_records(body: bytes) -> list:
    """Schema, Channel and Message records of a chunk record body (decompressed, CRC checked)."""
    return breakup_chunk(Chunk.read(ReadDataStream(BytesIO(body))), validate_crc=True)


def _opname(op: int) -> str:
    try:
        return Opcode(op).name.lower()
    except ValueError:
        return f"opcode 0x{op:02x}"


def scan_mcap(path: Path) -> McapScan:
    """Walk an MCAP file's records up to the first incomplete or invalid one. A file that does not
    start with the MCAP magic raises InputError naming it."""
    path = Path(path)
    size = path.stat().st_size
    with open(path, "rb") as f:
        head = f.read(len(MCAP_MAGIC))
        if head != MCAP_MAGIC:
            what = "is empty" if not head else f"does not start with the MCAP magic (starts with {head!r})"
            raise InputError(f"{path} is not an MCAP file: it {what}")
        scan = McapScan(path, size, len(MCAP_MAGIC), False, "")
        pos = len(MCAP_MAGIC)
        while True:
            head = f.read(_RECORD_HEAD.size)
            if len(head) < _RECORD_HEAD.size:
                scan.problem = f"ends at byte {pos} without a footer"
                break
            op, length = _RECORD_HEAD.unpack(head)
            end = pos + _RECORD_HEAD.size + length
            if end > size:
                scan.problem = f"a {_opname(op)} record at byte {pos} runs past the end of the file"
                break
            if op in (Opcode.CHUNK, Opcode.SCHEMA, Opcode.CHANNEL):
                body = f.read(length)
                try:
                    if op == Opcode.CHUNK:
                        records = _chunk_records(body)
                    else:
                        stream = ReadDataStream(BytesIO(body))
                        records = [Schema.read(stream) if op == Opcode.SCHEMA else Channel.read(stream)]
                except Exception as exc:  # zstd/lz4, CRC and struct errors of a damaged record
                    scan.problem = f"the {_opname(op)} record at byte {pos} is damaged ({exc})"
                    break
                counts: dict[int, int] = {}
                times = []
                for r in records:
                    if isinstance(r, Schema):
                        scan.schemas[r.id] = r
                    elif isinstance(r, Channel):
                        scan.channels[r.id] = r
                    elif isinstance(r, Message):
                        counts[r.channel_id] = counts.get(r.channel_id, 0) + 1
                        times.append(r.log_time)
                if op == Opcode.CHUNK and times:
                    scan.chunks.append(ChunkSpan(pos + _RECORD_HEAD.size, length, min(times), max(times), counts))
            elif op == Opcode.FOOTER:
                f.seek(length, 1)
                scan.complete = f.read(len(MCAP_MAGIC)) == MCAP_MAGIC
                if not scan.complete:
                    scan.problem = f"the footer at byte {pos} is not followed by the closing magic"
                scan.valid_bytes = end
                break
            else:
                f.seek(length, 1)
            pos = scan.valid_bytes = end
    return scan


def _connection(index: int, channel: Channel, schema: Schema | None, count: int, owner) -> Connection:
    qos = parse_qos(channel.metadata.get("offered_qos_profiles", "")) if channel.metadata else []
    msgdef = MessageDefinition(_MSGDEF_FORMATS.get(schema.encoding, MessageDefinitionFormat.NONE) if schema
                               else MessageDefinitionFormat.NONE,
                               schema.data.decode(errors="replace") if schema else "")
    return Connection(index, channel.topic, schema.name if schema else "", msgdef, "", count,
                      ConnectionExtRosbag2(channel.message_encoding, qos), owner)


class RecoveredBag:
    """The complete chunks of a bag's MCAP files, read like an open rosbags ``Reader``
    (``connections``, ``topics``, ``message_count``, ``start_time``, ``end_time`` one past the last
    stamp, ``messages(connections)``, ``close()``). Files are read one after the other, as rosbags
    reads a split bag."""

    def __init__(self, path: Path, scans: list[McapScan]):
        self.path = Path(path)
        self.scans = scans
        self.connections: list[Connection] = []
        self._conn_of: list[dict[int, Connection]] = []   # per file: channel id → connection
        by_name: dict[tuple[str, str], int] = {}
        counts: dict[int, int] = {}
        for scan in scans:
            for chunk in scan.chunks:
                for cid, n in chunk.counts.items():
                    ch = scan.channels.get(cid)
                    if ch is None:
                        continue
                    schema = scan.schemas.get(ch.schema_id)
                    key = (ch.topic, schema.name if schema else "")
                    if key not in by_name:
                        by_name[key] = len(by_name) + 1
                        self.connections.append(_connection(by_name[key], ch, schema, 0, self))
                    counts[by_name[key]] = counts.get(by_name[key], 0) + n
        self.connections = [c._replace(msgcount=counts.get(c.id, 0)) for c in self.connections]
        conn_by_id = {c.id: c for c in self.connections}
        for scan in scans:
            conn_of = {}
            for cid, ch in scan.channels.items():
                schema = scan.schemas.get(ch.schema_id)
                idx = by_name.get((ch.topic, schema.name if schema else ""))
                if idx is not None:
                    conn_of[cid] = conn_by_id[idx]
            self._conn_of.append(conn_of)
        chunks = [c for s in scans for c in s.chunks]
        self.message_count = sum(sum(c.counts.values()) for c in chunks)
        self.start_time = min((c.start_ns for c in chunks), default=2**63 - 1)
        self.end_time = max((c.end_ns for c in chunks), default=-1) + 1 if chunks else 0
        self.duration = self.end_time - self.start_time if chunks else 0

    @property
    def topics(self) -> dict[str, TopicInfo]:
        return {c.topic: TopicInfo(c.msgtype, c.msgdef, c.msgcount, [c]) for c in self.connections}

    def messages(self, connections: Collection[Connection] = (), start: int | None = None,
                 stop: int | None = None) -> Iterator[tuple[Connection, int, bytes]]:
        """(connection, log time ns, CDR bytes) of the recovered messages, in log-time order per file."""
        wanted = {c.id for c in (connections or self.connections)}
        lo = -(2**63) if start is None else start
        hi = 2**63 if stop is None else stop
        for scan, conn_of in zip(self.scans, self._conn_of):
            chans = {cid: c for cid, c in conn_of.items() if c.id in wanted}
            spans = [s for s in scan.chunks if s.start_ns < hi and s.end_ns >= lo and any(k in chans for k in s.counts)]
            if not spans:
                continue
            with open(scan.path, "rb") as f:
                for stamp, _, conn, data in heapq.merge(*(_chunk_messages(f, s, chans, lo, hi) for s in spans)):
                    if conn is not None:
                        yield conn, stamp, data

    def close(self) -> None:
        """Nothing stays open between reads (each ``messages`` call opens its files)."""


def _chunk_messages(f, span: ChunkSpan, chans: dict[int, Connection], lo: int, hi: int):
    """A chunk's wanted messages as (log time, chunk offset, connection, data), sorted by log time;
    the chunk is read only once the merge reaches its first stamp (the leading placeholder)."""
    yield span.start_ns, 0, None, None
    f.seek(span.offset)
    records = _chunk_records(f.read(span.length))
    msgs = [(r.log_time, span.offset, chans[r.channel_id], r.data) for r in records
            if isinstance(r, Message) and r.channel_id in chans and lo <= r.log_time < hi]
    yield from sorted(msgs, key=lambda m: m[0])
