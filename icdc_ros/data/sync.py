"""A small time synchronizer keyed by header stamp (message_filters is not available).

Pure Python (no rclpy), so nodes, their library twins and tests share it. Feed it
``add(slot, stamp_ns, msg)`` from each subscription callback; when every slot holds a message for the
same instant it calls ``callback(stamp_ns, {slot: msg})`` once (in stamp order of the completing messages).

- exact (``slop_ns = 0``): all stamps equal (image + camera_info + pose of one frame);
- approximate (``slop_ns > 0``): for the newest message, the nearest message of every other slot
  within ``slop_ns``; the set is emitted with the newest message's stamp.

Each slot keeps at most ``queue_size`` messages; older ones, and everything older than an emitted
set, are dropped (counted in ``dropped``).
"""
from __future__ import annotations

from collections import OrderedDict
from typing import Any, Callable, Iterable


class TimeSynchronizer:
    def __init__(self, slots: Iterable[str], callback: Callable[[int, dict[str, Any]], None],
                 slop_ns: int = 0, queue_size: int = 30):
        self.slots = list(slots)
        if len(set(self.slots)) != len(self.slots) or not self.slots:
            raise ValueError(f"slots must be distinct and non-empty: {self.slots}")
        self.callback = callback
        self.slop_ns = int(slop_ns)
        self.queue_size = int(queue_size)
        self._queues: dict[str, OrderedDict[int, Any]] = {s: OrderedDict() for s in self.slots}
        self.dropped = 0
        self.emitted = 0

    def add(self, slot: str, stamp_ns: int, msg: Any) -> bool:
        """Add one message; returns True when it completed (and emitted) a set."""
        q = self._queues[slot]
        q[int(stamp_ns)] = msg
        while len(q) > self.queue_size:
            q.popitem(last=False)
            self.dropped += 1
        match = self._match(int(stamp_ns))
        if match is None:
            return False
        chosen, msgs = match
        for s, t in chosen.items():  # drop the matched messages and everything older
            qs = self._queues[s]
            for old in [k for k in qs if k <= t]:
                del qs[old]
                self.dropped += old != t
        self.emitted += 1
        self.callback(int(stamp_ns), msgs)
        return True

    def _match(self, stamp_ns: int) -> tuple[dict[str, int], dict[str, Any]] | None:
        chosen: dict[str, int] = {}
        msgs: dict[str, Any] = {}
        for s in self.slots:
            q = self._queues[s]
            if self.slop_ns == 0:
                if stamp_ns not in q:
                    return None
                t = stamp_ns
            else:
                if not q:
                    return None
                t = min(q, key=lambda k: abs(k - stamp_ns))
                if abs(t - stamp_ns) > self.slop_ns:
                    return None
            chosen[s] = t
            msgs[s] = q[t]
        return chosen, msgs
