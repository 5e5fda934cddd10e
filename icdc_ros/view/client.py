"""A minimal Foxglove WebSocket client (what Foxglove does when it opens ``ws://host:port``), to check
a live view from tests and benchmarks without the app.

Protocol (the SDK's server, ``foxglove.sdk.v1``; older servers speak ``foxglove.websocket.v1``, same
messages): the server sends a JSON ``serverInfo`` and ``advertise`` (``channels``: id, topic, encoding,
schemaName, schema, schemaEncoding); the client sends ``subscribe`` (``subscriptions``: id, channelId);
the server then sends binary ``messageData`` frames: opcode 1 (u8), subscription id (u32 LE), log time
(u64 LE, ns), payload. Payloads are decoded with the channel's encoding: ``json``, or ``protobuf`` with
the advertised schema (a base64 FileDescriptorSet) by a small schema-driven wire-format decoder, so
that no protobuf runtime is needed.
"""
from __future__ import annotations

import base64
import json
import struct
import time
from collections import defaultdict
from contextlib import ExitStack
from dataclasses import dataclass
from typing import Any, Callable

from websockets.sync.client import connect

SUBPROTOCOLS = ("foxglove.sdk.v1", "foxglove.websocket.v1")
MESSAGE_DATA = 1


@dataclass(frozen=True)
class Received:
    topic: str
    log_time_ns: int
    payload: bytes


# --- protobuf wire format, driven by a FileDescriptorSet ---------------------------------------
def _varint(buf: bytes, i: int) -> tuple[int, int]:
    shift = result = 0
    while True:
        b = buf[i]
        i += 1
        result |= (b & 0x7F) << shift
        if not b & 0x80:
            return result, i
        shift += 7


def _fields(buf: bytes):
    """(field number, wire type, value) of each field of a message: int for varints and fixed
    widths (raw bits), bytes for length-delimited."""
    i = 0
    while i < len(buf):
        key, i = _varint(buf, i)
        num, wire = key >> 3, key & 7
        if wire == 0:
            val, i = _varint(buf, i)
        elif wire == 1:
            val, i = int.from_bytes(buf[i:i + 8], "little"), i + 8
        elif wire == 2:
            n, i = _varint(buf, i)
            val, i = buf[i:i + n], i + n
        elif wire == 5:
            val, i = int.from_bytes(buf[i:i + 4], "little"), i + 4
        else:
            raise ValueError(f"unsupported protobuf wire type {wire}")
        yield num, wire, val


_FIXED64 = {1: "<d", 6: "<Q", 16: "<q"}
_FIXED32 = {2: "<f", 7: "<I", 15: "<i"}
_VARINT = {3, 4, 5, 8, 13, 14, 17, 18}


def _scalar(ftype: int, wire: int, val: Any) -> Any:
    if ftype in _FIXED64:
        return struct.unpack(_FIXED64[ftype], val.to_bytes(8, "little"))[0]
    if ftype in _FIXED32:
        return struct.unpack(_FIXED32[ftype], val.to_bytes(4, "little"))[0]
    if ftype in (3, 5) and val >= 1 << 63:  # negative int64 / int32 as two's complement varint
        return val - (1 << 64)
    if ftype in (17, 18):  # zigzag
        return (val >> 1) ^ -(val & 1)
    if ftype == 8:
        return bool(val)
    return val


class ProtoSchema:
    """Decoder of the messages a FileDescriptorSet describes (proto3 / proto2, packed or not)."""

    def __init__(self, descriptor_set: bytes):
        self.messages: dict[str, dict[int, tuple[str, int, int, str]]] = {}  # full name → number → field
        for num, _, file in _fields(descriptor_set):
            if num != 1:
                continue
            package = ""
            types = []
            for fnum, _, v in _fields(file):
                if fnum == 2:
                    package = v.decode()
                elif fnum == 4:
                    types.append(v)
            for t in types:
                self._add(package, t)

    def _add(self, scope: str, desc: bytes) -> None:
        name, fields, nested = "", {}, []
        for num, _, v in _fields(desc):
            if num == 1:
                name = v.decode()
            elif num == 2:
                f = {n: val for n, _, val in _fields(v)}
                fields[f[3]] = (f[1].decode(), f.get(4, 1), f[5], f.get(6, b"").decode().lstrip("."))
            elif num == 3:
                nested.append(v)
        full = f"{scope}.{name}" if scope else name
        self.messages[full] = fields
        for n in nested:
            self._add(full, n)

    def decode(self, name: str, buf: bytes) -> dict[str, Any]:
        """The message ``name`` (full name, e.g. ``foxglove.RawImage``) of ``buf`` as a dict (absent
        fields absent; repeated fields as lists; bytes fields as bytes)."""
        spec = self.messages[name]
        out: dict[str, Any] = {}
        for num, wire, val in _fields(buf):
            if num not in spec:
                continue
            fname, label, ftype, tname = spec[num]
            if ftype == 11:
                value: Any = self.decode(tname, val)
            elif ftype == 9:
                value = val.decode()
            elif ftype == 12:
                value = bytes(val)
            elif wire == 2:  # packed repeated scalars
                out.setdefault(fname, []).extend(self._packed(ftype, val))
                continue
            else:
                value = _scalar(ftype, wire, val)
            if label == 3:
                out.setdefault(fname, []).append(value)
            else:
                out[fname] = value
        return out

    @staticmethod
    def _packed(ftype: int, buf: bytes) -> list:
        if ftype in _FIXED64:
            return list(struct.unpack(f"<{len(buf) // 8}{_FIXED64[ftype][1]}", buf))
        if ftype in _FIXED32:
            return list(struct.unpack(f"<{len(buf) // 4}{_FIXED32[ftype][1]}", buf))
        vals, i = [], 0
        while i < len(buf):
            v, i = _varint(buf, i)
            vals.append(_scalar(ftype, 0, v))
        return vals


# --- the client --------------------------------------------------------------------------------
class FoxgloveClient:
    """Connects to ``url``, records the server's advertisements, subscribes (all channels with
    ``subscribe_all``) and collects the messages that arrive, per topic. Every wait is bounded."""

    def __init__(self, url: str, timeout_s: float = 5.0):
        self._stack = ExitStack()
        self.ws = self._stack.enter_context(connect(url, subprotocols=list(SUBPROTOCOLS), proxy=None,
                                                    open_timeout=timeout_s, max_size=None, compression=None))
        self.server_info: dict[str, Any] | None = None
        self.channels: dict[int, dict[str, Any]] = {}
        self.subscriptions: dict[int, int] = {}           # subscription id → channel id
        self.received: dict[str, list[Received]] = defaultdict(list)
        self.auto_subscribe = False
        self._schemas: dict[int, ProtoSchema] = {}

    @property
    def subprotocol(self) -> str | None:
        return self.ws.subprotocol

    def topics(self) -> dict[str, dict[str, Any]]:
        return {c["topic"]: c for c in self.channels.values()}

    def close(self) -> None:
        self._stack.close()

    def __enter__(self) -> "FoxgloveClient":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def subscribe(self, channel_ids) -> None:
        subs = []
        for cid in channel_ids:
            if cid in self.subscriptions.values():
                continue
            sid = len(self.subscriptions) + 1
            self.subscriptions[sid] = cid
            subs.append({"id": sid, "channelId": cid})
        if subs:
            self.ws.send(json.dumps({"op": "subscribe", "subscriptions": subs}))

    def subscribe_all(self) -> None:
        """Subscribe to every channel advertised so far, and (from now on) to each new one."""
        self.auto_subscribe = True
        self.subscribe(list(self.channels))

    def poll(self, timeout_s: float) -> bool:
        """Handle one frame from the server; False when none came within ``timeout_s``."""
        try:
            frame = self.ws.recv(timeout=max(timeout_s, 0.0))
        except TimeoutError:
            return False
        if isinstance(frame, str):
            self._on_json(json.loads(frame))
        elif frame and frame[0] == MESSAGE_DATA:
            sid, log_time = struct.unpack_from("<IQ", frame, 1)
            cid = self.subscriptions.get(sid)
            if cid is not None and cid in self.channels:
                self.received[self.channels[cid]["topic"]].append(Received(self.channels[cid]["topic"], log_time,
                                                                           bytes(frame[13:])))
        return True

    def _on_json(self, msg: dict[str, Any]) -> None:
        op = msg.get("op")
        if op == "serverInfo":
            self.server_info = msg
        elif op == "advertise":
            for c in msg["channels"]:
                self.channels[int(c["id"])] = c
            if self.auto_subscribe:
                self.subscribe([int(c["id"]) for c in msg["channels"]])
        elif op == "unadvertise":
            for cid in msg.get("channelIds", []):
                self.channels.pop(int(cid), None)

    def wait_for(self, condition: Callable[[], bool], timeout_s: float) -> bool:
        """Poll until ``condition()`` holds or ``timeout_s`` passes; returns ``condition()``."""
        deadline = time.monotonic() + timeout_s
        while not condition():
            left = deadline - time.monotonic()
            if left <= 0:
                break
            self.poll(min(left, 0.1))
        return condition()

    def decode(self, topic: str, payload: bytes) -> Any:
        """A payload of ``topic`` decoded with its channel's encoding (json or protobuf)."""
        c = self.topics()[topic]
        if c["encoding"] == "json":
            return json.loads(payload)
        if c["encoding"] == "protobuf":
            cid = int(c["id"])
            if cid not in self._schemas:
                self._schemas[cid] = ProtoSchema(base64.b64decode(c["schema"]))
            return self._schemas[cid].decode(c["schemaName"], payload)
        raise ValueError(f"{topic}: no decoder for encoding {c['encoding']!r}")
