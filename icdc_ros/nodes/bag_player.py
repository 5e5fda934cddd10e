"""``bag_player`` node and its twin ``icdc play``: replay bags as ROS 2 topics (docs/design.md §4).

The node only wires ``icdc_ros.data.player.Player`` (the scheduler) to publishers: the bag's CDR
bytes are published as they are (no deserialisation), one publisher per topic under the bag's name
(optionally prefix-remapped) made relative to the node's namespace — ``/BC1/camera/image_raw`` is
published as ``BC1/camera/image_raw``: the same name at the root namespace, ``/robot/BC1/...`` under
``__ns:=/robot`` — plus ``/clock`` (rosgraph_msgs/Clock) and ``/diagnostics`` (absolute).

Pacing runs inside the executor: one timer callback publishes what is due and re-arms itself for
the next due message, so the node never blocks its executor (and never publishes from another
thread). It publishes at most one message per topic per callback: the SingleThreadedExecutor takes
one message per subscription per turn, so a subscriber in the same executor never falls behind by
more than about two messages — with reliable keep-last QoS (depth ``qos_depth``) and ``rate ≤ 0``
("as fast as subscribers keep up") every message arrives. Subscribers in other processes should use
a rate factor.

Executors (``executor`` parameter, ``--executor``; ``icdc_ros.ros.node_base.make_executor``):
``events`` (default) = ``rclpy.experimental.EventsExecutor``, about 2.5× the frame rate of
``single`` = SingleThreadedExecutor at ``rate 0`` (bench/RESULTS_player.md): its C++ event queue
runs the subscriptions' events (each takes every message it announces) between two timer firings,
with no wait set rebuilt per turn. The 0-period timer is never ``reset()`` from its own callback:
under the EventsExecutor each reset queues one more firing, which doubled the ticks per turn and
overflowed the subscribers' queues. More than one message per topic per callback gained nothing
measurable and loses messages once two ticks run back to back, so it stays at one.

A start-up parameter value of the wrong type or refused by its check (``invalid_parameter`` on
/diagnostics), like a bag that cannot be opened at all, plays nothing: an ERROR status says why.
"""
from __future__ import annotations

import argparse
import time

import rclpy
import rclpy.duration
from rclpy.node import Node
from rclpy.task import Future
from rosgraph_msgs.msg import Clock

from icdc_ros.data.player import ALIGN_MODES, Pacer, Player, PlayerConfig, PlayItem
from icdc_ros.ros.convert import stamp_to_ros
from icdc_ros.ros.node_base import (ERROR, EXECUTORS, INVALID_PARAMETER, OK, WARN, Diagnostics, Param, above, at_least,
                                    declare_parameters, load_parameter_file, make_executor, one_of, relative_name,
                                    run_node, set_timer_period, spin_for, spin_until)
from icdc_ros.ros.qos import PROFILES, qos_for, reliable_qos
from icdc_ros.ros.types import msg_class
from icdc_ros.utils import InputError, logger

NODE_NAME = "bag_player"
PARAMS = {
    "bags": Param([], "bag directories, their .mcap files, or folders searched recursively for bags; played in order",
                  read_only=True),
    "rate": Param(1.0, "replay speed factor (1 = real time); <= 0 = as fast as in-process subscribers keep up; "
                       "a change at run time continues from the next message at the new speed"),
    "loop": Param(False, "repeat the replay from start_offset_s when the bags end", read_only=True),
    "max_loops": Param(0, "with loop: stop after this many passes (0 = until stopped)", read_only=True,
                       check=at_least(0)),
    "shift_stamps": Param(False, "with loop: publish pass k's header stamps and /clock k x (duration + 1 s) later, "
                                 "so downstream nodes see new frames on every pass", read_only=True),
    "start_offset_s": Param(0.0, "skip this many seconds from the start of the timeline (latched topics still play)",
                            read_only=True),
    "topics": Param([], "topic filter: full names (/BC1/camera/image_raw) or name suffixes (camera/pose); empty = all",
                    read_only=True),
    "poses_file": Param("", "poses.txt (frame_identity tx ty tz qx qy qz qw, T_w_c) published as camera/pose and "
                            "camera1/pose instead of the bag's; frames missing from it get no pose; empty = bag poses",
                        read_only=True),
    "align": Param("sequential", f"how several bags play: {' | '.join(ALIGN_MODES)} (start: first stamps aligned)",
                   read_only=True, check=one_of(*ALIGN_MODES)),
    "namespace_remap": Param([], "name prefix remaps OLD=NEW of the bag's names, e.g. /BC1=/query (before the names "
                                 "are made relative to the node's namespace)", read_only=True),
    "qos_profile": Param("reliable", f"QoS of the replayed topics: {' | '.join(PROFILES)} (latched topics stay "
                                     "latched; reliable matches best-effort and reliable subscribers)",
                         read_only=True, check=one_of(*PROFILES)),
    "qos_depth": Param(10, "keep-last depth of the replayed topics", read_only=True, check=at_least(1)),
    "decompress": Param(False, "replay compressed camera images (<image topic>/compressed) decoded, as "
                               "sensor_msgs/Image on the image topic; false = as stored", read_only=True),
    "publish_clock": Param(True, "publish /clock (rosgraph_msgs/Clock) from the bag time", read_only=True),
    "wait_for_subscribers": Param(0, "before playing, wait until this many subscriptions (summed over the replayed "
                                     "topics) matched, or, given a list of the bag's topic names, until each has one",
                                  dynamic=True),
    "wait_timeout_s": Param(10.0, "give up waiting for subscribers after this long and play anyway (<= 0: wait forever)"),
    "start_delay_s": Param(0.2, "pause between subscribers matched (or start-up) and the first message, so that "
                                "discovery settles on the subscribers' side too", check=at_least(0.0)),
    "progress_period_s": Param(5.0, "period of the progress log line and /diagnostics status", check=above(0.0)),
    "executor": Param("events", f"executor that main() and icdc play spin the node in: {' | '.join(EXECUTORS)} "
                                "(events = rclpy.experimental.EventsExecutor, faster; single = SingleThreadedExecutor)",
                      read_only=True, check=one_of(*EXECUTORS)),
}
MAX_BATCH_S = 0.02  # longest a single timer callback publishes before yielding to the executor


def config_from_params(p: dict) -> PlayerConfig:
    """Scheduler configuration from the node's parameter values (shared by node and twin)."""
    return PlayerConfig(bags=list(p["bags"]), rate=float(p["rate"]), loop=bool(p["loop"]),
                        max_loops=int(p["max_loops"]), shift_stamps=bool(p["shift_stamps"]),
                        start_offset_s=float(p["start_offset_s"]), topics=list(p["topics"]),
                        poses_file=p["poses_file"] or None, align=p["align"], namespace_remap=list(p["namespace_remap"]),
                        decompress=bool(p["decompress"]))


class BagPlayerNode(Node):
    """Replays bags; ``done`` (a Future) completes when the bags ended (with ``loop``: after
    ``max_loops`` passes, never when it is 0)."""

    def __init__(self, node_name: str = NODE_NAME, **kwargs):
        super().__init__(node_name, **kwargs)
        self.diagnostics = Diagnostics(self)
        self.p = declare_parameters(self, PARAMS, self._on_parameters, self.diagnostics)
        self.done = Future()
        self.sent = 0
        self.sent_by_topic: dict[str, int] = {}   # bag topic → messages published (e.g. how many frames went out)
        self.ticks = 0  # timer callbacks run
        self.started_ns: int | None = None  # time.monotonic_ns() when playing began (before opening the first bag)
        self.errors: list[str] = []
        self._pubs: dict[str, object] = {}
        self._next: PlayItem | None = None
        self._iter = iter(())
        self._started = False
        self._ready_at: float | None = None
        self._t0 = time.monotonic()
        self.pacer = Pacer(float(self.p["rate"]))
        try:
            if INVALID_PARAMETER in self.diagnostics.faults:  # a replay other than the one asked for is wrong
                raise InputError(f"not playing: {self.diagnostics.last[INVALID_PARAMETER]}")
            self.player = Player(config_from_params(self.p))
            topics = self.player.topics
            for t, (msgtype, latched) in topics.items():
                self._pubs[t] = self.create_publisher(msg_class(msgtype), relative_name(t), qos_for(
                    self.p["qos_profile"], latched, int(self.p["qos_depth"])))
        except InputError as exc:  # bad configuration: log it, publish an error status, play nothing
            self.player = None
            self.errors.append(str(exc))
            self.get_logger().error(str(exc))
        if self.player is not None:
            self.errors += self.player.errors
            for e in self.player.errors:
                self.get_logger().error(e)
            self._iter = iter(self.player)
            self.get_logger().info(
                f"{len(self.player.bags)} bag(s), {len(self._pubs)} topics, ~{self.player.messages_per_pass} "
                f"messages per pass, {self.player.duration_ns / 1e9:.2f} s, rate {self.p['rate']}, align {self.p['align']}")
        self._clock_pub = self.create_publisher(Clock, "/clock", reliable_qos(10)) if self.p["publish_clock"] else None
        self._timer = self.create_timer(0.0, self._tick)
        self._report_timer = self.create_timer(max(float(self.p["progress_period_s"]), 0.1), self._report)

    def _on_parameters(self, changed: dict) -> None:
        """Apply run-time parameter changes (the others are read when used)."""
        if "rate" in changed:
            pacer = Pacer(float(changed["rate"]))
            item = self._peek() if self._started else None
            if item is not None and pacer.rate > 0:  # the next message is due now, the rest at the new speed
                pacer.start_ns = time.monotonic_ns() - int(item.play_ns / pacer.rate)
            self.pacer = pacer
        if "progress_period_s" in changed:
            set_timer_period(self._report_timer, float(changed["progress_period_s"]))

    # --- publishing loop -------------------------------------------------------------------------

    def _subscribers_ready(self) -> bool:
        want = self.p["wait_for_subscribers"]
        if isinstance(want, (list, tuple)):
            unknown = [t for t in want if t not in self._pubs]
            if unknown:
                self.get_logger().error(f"wait_for_subscribers: {unknown} are not replayed topics; not waiting for them")
                self.p["wait_for_subscribers"] = want = [t for t in want if t in self._pubs]
            return all(self._pubs[t].get_subscription_count() > 0 for t in want)
        return sum(p.get_subscription_count() for p in self._pubs.values()) >= int(want or 0)

    def _tick(self) -> None:
        self.ticks += 1
        if self.player is None or not self._pubs:  # nothing to play (errors were logged)
            return self._finish()
        if not self._started:
            timeout = float(self.p["wait_timeout_s"])
            if self._ready_at is None:
                if not self._subscribers_ready():
                    if timeout <= 0 or time.monotonic() - self._t0 < timeout:
                        return self._arm(20_000_000)
                    self.get_logger().warning(f"wait_for_subscribers not satisfied after {timeout} s; playing anyway")
                self._ready_at = time.monotonic()
            delay = self._ready_at + float(self.p["start_delay_s"]) - time.monotonic()
            if delay > 0:
                return self._arm(int(delay * 1e9))
            self.started_ns = time.monotonic_ns()
            self._peek()  # open the first bag before the clock starts (opening takes tens of ms)
            self._started = True
            self.pacer.start()
        published: set[str] = set()
        clock_ns = None
        deadline = time.perf_counter() + MAX_BATCH_S
        while time.perf_counter() < deadline:
            item = self._peek()
            if item is None:
                break
            if item.topic in published:  # one message per topic per executor turn (see module doc)
                break
            wait = self.pacer.wait_ns(item.play_ns)
            if wait > 0:
                self._publish_clock(clock_ns)
                return self._arm(wait)
            self._pubs[item.topic].publish(item.data)
            self._next = None
            published.add(item.topic)
            clock_ns = item.clock_ns
            self.sent += 1
            self.sent_by_topic[item.topic] = self.sent_by_topic.get(item.topic, 0) + 1
        self._publish_clock(clock_ns)
        if self._peek() is None:
            self._finish()
        else:
            self._arm(0)

    def _peek(self) -> PlayItem | None:
        if self._next is None:
            self._next = next(self._iter, None)
        return self._next

    def _arm(self, wait_ns: int) -> None:
        """Next timer callback in ``wait_ns`` (at most 50 ms, so progress and shutdown stay responsive)."""
        period = int(min(max(wait_ns, 0), 50_000_000))
        if period == self._timer.timer_period_ns == 0:
            return  # a 0-period timer fires again by itself; a reset here would make the EventsExecutor
            # queue a second firing on top of the regular one, doubling the ticks every turn
        if period != self._timer.timer_period_ns:
            self._timer.handle.change_timer_period(period)
            self._timer.timer_period_ns = period
        self._timer.reset()

    def _publish_clock(self, clock_ns: int | None) -> None:
        if self._clock_pub is not None and clock_ns is not None:
            self._clock_pub.publish(Clock(clock=stamp_to_ros(clock_ns)))

    def _finish(self) -> None:
        self._timer.cancel()
        if self.player is not None:
            self.errors = list(dict.fromkeys(self.errors + self.player.errors))
        self._report()
        if not self.done.done():
            self.done.set_result(self.sent)

    def _report(self) -> None:
        elapsed = max(time.monotonic() - self._t0, 1e-9)
        total = self.player.messages_per_pass if self.player else 0
        passes = int(self.p["max_loops"]) if self.p["loop"] else 1
        pct = 100.0 * self.sent / (total * passes) if total and passes else float("nan")
        values = {"messages_sent": self.sent, "messages_per_pass": total, "percent_done": f"{pct:.1f}",
                  "rate_msgs_per_s": f"{self.sent / elapsed:.1f}", "errors": len(self.errors),
                  "poses_missing": self.player.poses_missing if self.player else 0,
                  "finished": self.done.done() or self._timer.is_canceled()}
        level = ERROR if self.player is None or (self.errors and not self.sent) else WARN if self.errors else OK
        message = "; ".join(self.errors[-3:]) if self.errors else ("finished" if values["finished"] else "playing")
        self.diagnostics.publish(level, message, values)
        self.get_logger().info(f"sent {self.sent}/{total * passes or 'inf'} ({pct:.1f} %), "
                               f"{values['rate_msgs_per_s']} msg/s"
                               + (f", {len(self.errors)} error(s)" if self.errors else ""))

    def wait_for_acks(self, timeout_s: float = 2.0) -> None:
        """Block until reliable subscribers acknowledged everything (before shutting down)."""
        for pub in self._pubs.values():
            pub.wait_for_all_acked(rclpy.duration.Duration(seconds=timeout_s))


def play(executor, node: BagPlayerNode, drain_s: float = 0.5) -> int:
    """Spin ``executor`` until ``node`` finished, then ``drain_s`` longer so that subscribers in the
    executor take the last messages; returns the number of messages sent."""
    spin_until(executor, node.done.done, timeout_s=float("inf"))
    node.wait_for_acks()
    spin_for(executor, drain_s)
    return node.sent


def main(args=None) -> None:
    """``ros2 run icdc_ros bag_player --ros-args --params-file config/bag_player.yaml``."""
    run_node(BagPlayerNode, args, spin=play)


# --- the CLI twin: icdc play -------------------------------------------------------------------

def add_arguments(parser: argparse.ArgumentParser) -> None:
    # Options default to None = "not given": then --params-file, then the node's default applies.
    parser.add_argument("bags", nargs="+", metavar="BAG", help="bag directories, .mcap files or folders of bags")
    parser.add_argument("--rate", type=float, help="speed factor (default 1); <= 0 = as fast as possible")
    parser.add_argument("--loop", action="store_true", default=None, help="repeat until interrupted")
    parser.add_argument("--max-loops", type=int, metavar="N", help="with --loop: stop after N passes")
    parser.add_argument("--shift-stamps", action="store_true", default=None,
                        help="with --loop: stamps of pass k shifted by k x (duration + 1 s): new frames each pass")
    parser.add_argument("--start", type=float, metavar="S", help="start offset in seconds")
    parser.add_argument("--topics", nargs="+", metavar="T", help="full names or name suffixes")
    parser.add_argument("--poses-file", metavar="F", help="refined poses.txt published as camera/pose")
    parser.add_argument("--align", choices=ALIGN_MODES, help="sequential (default) or start")
    parser.add_argument("--remap", nargs="+", metavar="OLD=NEW", help="name prefix remaps, e.g. /BC1=/query")
    parser.add_argument("--qos", choices=PROFILES, help="QoS profile of the replayed topics (default reliable)")
    parser.add_argument("--decompress", action="store_true", default=None,
                        help="replay compressed camera images decoded, as sensor_msgs/Image on the image topic")
    parser.add_argument("--no-clock", dest="clock", action="store_false", default=None, help="do not publish /clock")
    parser.add_argument("--wait-for-subscribers", type=int, metavar="N",
                        help="wait for N matched subscriptions before playing")
    parser.add_argument("--executor", choices=EXECUTORS,
                        help="events (rclpy.experimental.EventsExecutor, default, faster) or single (SingleThreadedExecutor)")
    parser.add_argument("--params-file", metavar="YAML",
                        help="ROS parameter file (/**: ros__parameters:, as config/bag_player.yaml); command-line options override it")
    parser.add_argument("--view", action="store_true",
                        help="serve the Foxglove live view of the replayed topics on ws://127.0.0.1:PORT (docs/live_view.md)")
    parser.add_argument("--view-port", type=int, default=8765, metavar="PORT", help="the live view's port (default 8765)")
    parser.add_argument("--record", metavar="FILE.mcap", help="record the live view's channels to this MCAP file")
    parser.add_argument("--dry-run", action="store_true",
                        help="print what would be published (play_ns topic msgtype stamp_ns bytes); no ROS graph")


def parameters_from_args(args: argparse.Namespace) -> dict:
    """The node's parameter values for these CLI arguments: defaults < --params-file < options."""
    values = {k: p.default for k, p in PARAMS.items()}
    if args.params_file:
        values.update({p.name: p.value for p in load_parameter_file(args.params_file, NODE_NAME)})
    given = {"bags": [str(b) for b in args.bags], "rate": args.rate, "loop": args.loop, "start_offset_s": args.start,
             "topics": args.topics, "poses_file": args.poses_file, "align": args.align, "namespace_remap": args.remap,
             "qos_profile": args.qos, "publish_clock": args.clock, "wait_for_subscribers": args.wait_for_subscribers,
             "executor": args.executor, "decompress": args.decompress, "max_loops": args.max_loops,
             "shift_stamps": args.shift_stamps}
    values.update({k: v for k, v in given.items() if v is not None})
    return values


def _live_view(args: argparse.Namespace, values: dict, player: BagPlayerNode):
    """A ``live_view`` node in the player's executor, showing every replayed trajectory."""
    from rclpy.parameter import Parameter

    from icdc_ros.data import bagio
    from icdc_ros.data.player import find_bags
    from icdc_ros.nodes.live_view import LiveViewNode

    bags, _ = find_bags(values["bags"])
    trajs = sorted({bagio.bag_trajectory(b) for b in bags})
    over = {"port": int(args.view_port) if args.view else -1, "record": args.record or "", "trajectories": trajs,
            "qos_profile": "reliable" if values["qos_profile"] == "reliable" else "sensor_data"}
    view = LiveViewNode(parameter_overrides=[Parameter(k, value=v) for k, v in over.items()])
    if view.errors:
        view.destroy_node()
        raise InputError(f"live view: {view.errors[0]}")
    return view


def run(args: argparse.Namespace) -> int:
    values = parameters_from_args(args)
    if values["executor"] not in EXECUTORS:
        raise InputError(f"bag_player executor must be one of {EXECUTORS}, got {values['executor']!r}")
    if args.dry_run:
        player = Player(config_from_params(values))
        for it in player:
            print(f"{it.play_ns} {it.topic} {it.msgtype} {it.stamp_ns} {len(it.data)}", flush=True)
        return 1 if player.errors else 0
    from rclpy.parameter import Parameter

    rclpy.init()
    try:
        node = BagPlayerNode(parameter_overrides=[Parameter(k, value=v) for k, v in values.items()
                                                  if not (isinstance(v, list) and not v)])
        executor = make_executor(values["executor"])
        executor.add_node(node)
        view = _live_view(args, values, node) if (getattr(args, "view", False) or getattr(args, "record", None)) else None
        if view is not None:
            executor.add_node(view)
        try:
            play(executor, node)
        except KeyboardInterrupt:
            logger.info("interrupted after %d messages", node.sent)
        executor.shutdown()
        node.destroy_node()
        if view is not None:
            view.destroy_node()  # closes the server and renames the recording into place
    finally:
        if rclpy.ok():
            rclpy.shutdown()
    if node.player is None:
        raise InputError(node.errors[0] if node.errors else "bag_player: nothing to play")
    return 1 if node.errors else 0


if __name__ == "__main__":
    main()
