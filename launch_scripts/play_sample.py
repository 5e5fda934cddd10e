#!/usr/bin/env python3
"""Play the sample bags in bags/ (every bag below it, sequentially) with a small monitor that
counts what arrives — both nodes in one process, one executor (the player's ``executor``
parameter: ``events`` = rclpy.experimental.EventsExecutor by default, or ``single``).

    ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST .venv/bin/python launch_scripts/play_sample.py [--bags DIR]
        [--rate 1.0] [--params-file config/bag_player.yaml] [--executor events|single]
"""
from __future__ import annotations

import argparse
import os
import struct
import sys
import time
from collections import Counter
from pathlib import Path

os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
REPO = Path(__file__).resolve().parents[1]

import rclpy  # noqa: E402
from rclpy.node import Node  # noqa: E402
from rclpy.parameter import Parameter  # noqa: E402

from icdc_ros.data.player import find_bags  # noqa: E402
from icdc_ros.nodes.bag_player import BagPlayerNode, play  # noqa: E402
from icdc_ros.ros.node_base import EXECUTORS, load_parameter_file, make_executor  # noqa: E402
from icdc_ros.ros.qos import qos_for  # noqa: E402
from icdc_ros.ros.types import msg_class  # noqa: E402


HEADER_FIRST = ("sensor_msgs/msg/Image", "sensor_msgs/msg/CameraInfo", "geometry_msgs/msg/PoseStamped")


class Monitor(Node):
    """Counts messages per topic (raw CDR: no deserialisation) and bytes received; for messages that
    start with a std_msgs/Header it also checks that stamps arrive in order per topic."""

    def __init__(self, topics: dict[str, tuple[str, bool]]):
        super().__init__("replay_monitor")
        self.counts: Counter[str] = Counter()
        self.bytes = 0
        self.out_of_order = 0
        self._last: dict[str, int] = {}
        for t, (msgtype, latched) in topics.items():
            stamped = msgtype in HEADER_FIRST
            self.create_subscription(msg_class(msgtype), t, lambda data, t=t, s=stamped: self._on(t, data, s),
                                     qos_for("reliable", latched), raw=True)

    def _on(self, topic: str, data: bytes, stamped: bool) -> None:
        self.counts[topic] += 1
        self.bytes += len(data)
        if stamped:  # CDR: 4-byte encapsulation header, then Header.stamp (int32 sec, uint32 nanosec)
            sec, nsec = struct.unpack_from("<iI", data, 4)
            stamp = sec * 1_000_000_000 + nsec
            if stamp < self._last.get(topic, -1):
                self.out_of_order += 1
            self._last[topic] = stamp


def play_and_monitor(bags: list[Path], rate: float = 0.0, params_file: Path | None = None,
                     executor: str | None = None) -> dict:
    """Replay ``bags`` with the bag_player node to a Monitor in one executor (``executor``: events |
    single; None = the player's ``executor`` parameter, from ``params_file`` or its default); returns
    what arrived (counts, missing, out-of-order, throughput). rclpy is initialised and shut down here."""
    rclpy.init()
    try:
        overrides = (load_parameter_file(params_file, "bag_player") if params_file else []) + [
            Parameter("bags", value=[str(b) for b in bags]), Parameter("rate", value=float(rate))]
        player = BagPlayerNode(parameter_overrides=overrides)
        if player.player is None:
            raise RuntimeError("bag_player could not open any bag: " + "; ".join(player.errors))
        expected = player.player.messages_per_pass
        monitor = Monitor(player.player.topics)
        player.p["wait_for_subscribers"] = len(player.player.topics)  # every monitor subscription matched
        ex = make_executor(executor or player.p["executor"])
        ex.add_node(player)
        ex.add_node(monitor)
        t0 = time.perf_counter()
        play(ex, player)
        wall = time.perf_counter() - t0
        received = sum(monitor.counts.values())
        images = sum(n for t, n in monitor.counts.items() if t.endswith("image_raw"))
        ex.shutdown()
        return {"expected": expected, "sent": player.sent, "received": received,
                "missing": max(0, expected - received), "out_of_order": monitor.out_of_order,
                "errors": list(player.errors), "wall_s": wall, "msgs_per_s": received / wall,
                "images_per_s": images / wall, "megabytes": monitor.bytes / 1e6, "per_topic": dict(monitor.counts)}
    finally:
        if rclpy.ok():
            rclpy.shutdown()


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--bags", type=Path, default=REPO / "bags")
    ap.add_argument("--rate", type=float, default=1.0, help="speed factor; <= 0 = as fast as possible")
    ap.add_argument("--params-file", type=Path, default=REPO / "config" / "bag_player.yaml")
    ap.add_argument("--executor", choices=EXECUTORS, help="default: the params file's (events)")
    args = ap.parse_args()
    bags, _ = find_bags([args.bags])
    if not bags:
        print(f"no bags under {args.bags}: generate the sample first (make sample) or pass --bags DIR", file=sys.stderr)
        return 2
    stats = play_and_monitor(bags, args.rate, args.params_file, args.executor)
    for t, n in sorted(stats["per_topic"].items()):
        print(f"{n:6d}  {t}")
    print(f"{stats['received']} of {stats['expected']} messages ({stats['megabytes']:.1f} MB) received in "
          f"{stats['wall_s']:.1f} s, {stats['out_of_order']} out of order, {len(stats['errors'])} error(s)")
    return 1 if stats["errors"] or stats["missing"] else 0

if __name__ == "__main__":
    sys.exit(main())
