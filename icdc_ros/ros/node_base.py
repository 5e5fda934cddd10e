"""Helpers every icdc node uses: parameters declared once from a table (default, description, read-only
or validated and applied at run time), parameter YAML files (``/**: ros__parameters:``, any namespace),
topic names relative to the node's namespace, /diagnostics, the executor to spin in
(``make_executor``: ``events`` | ``single``), and spinning an in-process executor until a condition
holds (tests, launch scripts, CLI twins).

Bad input is counted, not fatal: ``Diagnostics.fault(kind, message)`` counts a fault per kind, logs the
first of each kind and then at most every ``FAULT_LOG_PERIOD_S`` (with the count so far), and every
status the node publishes carries the counts as ``fault_<kind>`` values. Per-frame records a node keeps
(latencies, results, error texts) live in ``Recent`` lists, which keep only the newest ``maxlen``."""
from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Mapping

import rclpy
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from rcl_interfaces.msg import ParameterDescriptor, SetParametersResult
from rclpy.exceptions import InvalidParameterTypeException
from rclpy.executors import Executor, SingleThreadedExecutor
from rclpy.node import Node
from rclpy.parameter import Parameter, parameter_dict_from_yaml_file

from icdc_ros.ros.image_transport import TRANSPORTS
from icdc_ros.ros.qos import PROFILES, SUBSCRIBER_DEFAULT, qos_for, reliable_qos
from icdc_ros.ros.validate import Fault, StampOrder
from icdc_ros.utils import InputError

OK, WARN, ERROR = DiagnosticStatus.OK, DiagnosticStatus.WARN, DiagnosticStatus.ERROR
FAULT_LOG_PERIOD_S = 10.0  # a fault kind is logged at its first occurrence, then at most this often
INVALID_PARAMETER = "invalid_parameter"


class Recent(list):
    """A list that keeps only its newest ``maxlen`` items (older ones are dropped on append/extend);
    indexing, slicing, ``len`` and JSON work as on a list. ``total`` counts every item ever added."""

    def __init__(self, maxlen: int, items=()):
        super().__init__()
        self.maxlen = max(int(maxlen), 1)
        self.total = 0
        self.extend(items)

    def append(self, item) -> None:
        super().append(item)
        self.total += 1
        if len(self) > self.maxlen:
            del self[0]

    def extend(self, items) -> None:
        for item in items:
            self.append(item)

    def __iadd__(self, items):
        self.extend(items)
        return self


@dataclass(frozen=True)
class Check:
    """A run-time validation of a parameter value: ``test(value)`` is True for a good value; ``text``
    says what a good value is (the refusal's reason, and ``ros2 param describe``'s constraints)."""

    test: Callable[[Any], bool]
    text: str

    def reason(self, name: str, value: Any) -> str | None:
        """None for a good value, else why ``value`` is refused."""
        try:
            good = bool(self.test(value))
        except (TypeError, ValueError):
            good = False
        return None if good else f"{name} = {value!r} refused: must be {self.text}"


def one_of(*choices: Any) -> Check:
    return Check(lambda v: v in choices, f"one of {', '.join(map(str, choices))}")


def at_least(lo: float) -> Check:
    return Check(lambda v: v >= lo, f">= {lo}")


def above(lo: float) -> Check:
    return Check(lambda v: v > lo, f"> {lo}")


@dataclass(frozen=True)
class Param:
    """One node parameter: default value, description (shown by ``ros2 param describe``), whether it
    may take values of several types (``dynamic``; list defaults are always dynamic so that an empty
    YAML list ``[]``, which ROS types as a bool array, is accepted), whether it is fixed once the node
    runs (``read_only``: its value shaped subscriptions, files or models at start-up; set at start-up
    only, by override, YAML or ``-p``), and a ``check`` applied to every value set at run time."""

    default: Any
    description: str
    dynamic: bool = False
    read_only: bool = False
    check: Check | None = None


def stream_params() -> dict[str, Param]:
    """The parameters of a node that subscribes sensor streams: ``qos_profile`` and ``image_transport``."""
    return {
        "qos_profile": Param(SUBSCRIBER_DEFAULT, "QoS of the sensor-stream subscriptions (images, depth, camera_info, "
                             "poses): sensor_data = best-effort keep-last, matches best-effort and reliable publishers; "
                             "reliable = every message (needs reliable publishers)", read_only=True,
                             check=one_of(*PROFILES)),
        "image_transport": Param("raw", "how images arrive: raw (sensor_msgs/Image on <image topic>) | compressed "
                                 "(sensor_msgs/CompressedImage, png or jpeg, on <image topic>/compressed)",
                                 read_only=True, check=one_of(*TRANSPORTS)),
    }


def stream_qos(values: Mapping[str, Any], depth: int):
    """QoS of a node's sensor-stream subscriptions (its ``qos_profile``, keep-last ``depth``)."""
    return qos_for(values["qos_profile"], depth=int(depth))


def _plain(value: Any, p: Param) -> Any:
    """A parameter value as nodes read it: lists as Python lists (empty when unset)."""
    return list(value or []) if isinstance(p.default, (list, tuple)) else value


def declare_parameters(node: Node, table: Mapping[str, Param],
                       on_change: Callable[[dict[str, Any]], None] | None = None,
                       diagnostics: "Diagnostics | None" = None) -> dict[str, Any]:
    """Declare every parameter of ``table`` on ``node`` (overrides apply) and return their values;
    list parameters come back as Python lists (empty when unset).

    A start-up value (override, YAML, ``-p``) of the wrong type or one its ``check`` refuses does not
    stop the node: the parameter takes its default, and the refusal is a ``invalid_parameter`` fault
    on ``diagnostics`` (else an error in the log).

    The returned dict stays current: a run-time ``set_parameters`` (``ros2 param set``) is refused
    for a ``read_only`` parameter (by rclpy) and for a value its ``check`` refuses (with the reason),
    else written into the dict — nodes that read it at use time see the new value at once — and
    ``on_change({name: value})`` applies what the node cached (timer periods, synchroniser slop)."""
    values: dict[str, Any] = {}

    def refuse(reason: str) -> None:
        if diagnostics is not None:
            diagnostics.fault(INVALID_PARAMETER, reason)
        else:
            node.get_logger().error(reason)

    for name, p in table.items():
        is_list = isinstance(p.default, (list, tuple))
        desc = ParameterDescriptor(description=p.description, dynamic_typing=p.dynamic or is_list,
                                   read_only=p.read_only, additional_constraints=p.check.text if p.check else "")
        default = list(p.default) if is_list else p.default
        try:
            value = node.declare_parameter(name, default, desc).value
        except InvalidParameterTypeException as exc:
            refuse(f"{exc}; using the default {p.default!r}")
            value = node.declare_parameter(name, default, desc, ignore_override=True).value
        values[name] = _plain(value, p)
        reason = p.check.reason(name, values[name]) if p.check is not None else None
        if reason:
            refuse(f"{reason}; using the default {p.default!r}")
            values[name] = _plain(default, p)

    def validate(params: list[Parameter]) -> SetParametersResult:
        for prm in params:
            p = table.get(prm.name)
            if p is not None and p.check is not None:
                reason = p.check.reason(prm.name, _plain(prm.value, p))
                if reason:
                    return SetParametersResult(successful=False, reason=reason)
        return SetParametersResult(successful=True)

    def apply(params: list[Parameter]) -> None:
        changes = {prm.name: _plain(prm.value, table[prm.name]) for prm in params if prm.name in table}
        values.update(changes)
        if changes and on_change is not None:
            on_change(changes)

    node.add_on_set_parameters_callback(validate)
    node.add_post_set_parameters_callback(apply)
    return values


def set_timer_period(timer, period_s: float) -> None:
    """Change a timer's period at run time (a parameter's on_change)."""
    timer.timer_period_ns = int(period_s * 1e9)
    timer.reset()


def load_parameter_file(path: Path | str, node_name: str) -> list[Parameter]:
    """Parameters for ``node_name`` from a ROS 2 parameter YAML (``/**:`` or ``node_name:`` with
    ``ros__parameters:``; the node's own entry overrides the wildcard's), ready for
    ``Node(..., parameter_overrides=...)``."""
    path = Path(path)
    if not path.is_file():
        raise InputError(f"parameter file {path} does not exist")
    try:
        msgs = parameter_dict_from_yaml_file(str(path), use_wildcard=True, target_nodes=[node_name])
    except Exception as exc:  # RuntimeError / yaml errors / unsupported value types
        raise InputError(f"parameter file {path}: no valid 'ros__parameters' for node {node_name!r} ({exc})") from exc
    return [Parameter.from_parameter_msg(m) for m in msgs.values()]


def relative_name(name: str) -> str:
    """A topic name relative to the node's namespace: a bag's ``/<traj>/camera/image_raw`` becomes
    ``<traj>/camera/image_raw``, which resolves to the bag's name at the root namespace and under
    ``/robot`` to ``/robot/<traj>/camera/image_raw``."""
    return name.lstrip("/")


def trajectory_topic(traj: str, name: str) -> str:
    """``<traj>/<name>`` relative to the node's namespace (``name`` alone for an empty ``traj``; an
    absolute ``name`` stays absolute)."""
    if name.startswith("/") or not traj:
        return name
    return f"{traj.strip('/')}/{name}"


class Diagnostics:
    """Publishes one DiagnosticStatus (name = the node's name) on ``/diagnostics``, and counts faults.

    ``fault(kind, message)``: one more fault of ``kind`` (``faults[kind]``); logged (a warning) at the
    first of its kind and then at most every ``log_period_s`` with the count so far, each time also
    published as a WARN status. Every status carries the counts as ``fault_<kind>`` values."""

    def __init__(self, node: Node, hardware_id: str = "icdc_ros", log_period_s: float = FAULT_LOG_PERIOD_S):
        self.node = node
        self.hardware_id = hardware_id
        self.log_period_s = float(log_period_s)
        self.logger = node.get_logger()
        self.faults: dict[str, int] = {}
        self.last: dict[str, str] = {}    # newest message per kind
        self.logged: dict[str, int] = {}  # log lines written per kind
        self._last_log: dict[str, float] = {}
        self.pub = node.create_publisher(DiagnosticArray, "/diagnostics", reliable_qos(10))

    def fault(self, kind: str, message: str, count: int = 1) -> int:
        """Count ``count`` faults of ``kind``; log it (rate-limited per kind). Returns the kind's count."""
        n = self.faults[kind] = self.faults.get(kind, 0) + int(count)
        self.last[kind] = message
        now = time.monotonic()
        last = self._last_log.get(kind)
        if last is None or now - last >= self.log_period_s:
            self._last_log[kind] = now
            self.logged[kind] = self.logged.get(kind, 0) + 1
            text = f"{kind}: {message}" + (f" ({n} so far)" if n > 1 else "")
            self.logger.warning(text)
            self.publish(WARN, text[:300])
        return n

    def fault_values(self) -> dict[str, int]:
        return {f"fault_{k}": v for k, v in sorted(self.faults.items())}

    def publish(self, level: bytes, message: str, values: Mapping[str, Any] | None = None) -> None:
        values = {**(values or {}), **self.fault_values()}
        status = DiagnosticStatus(level=level, name=self.node.get_fully_qualified_name(), message=message,
                                  hardware_id=self.hardware_id,
                                  values=[KeyValue(key=str(k), value=str(v)) for k, v in values.items()])
        msg = DiagnosticArray(status=[status])
        msg.header.stamp = self.node.get_clock().now().to_msg()
        self.pub.publish(msg)


UNMATCHED = "unmatched_dropped"


class CheckedSync:
    """The validated entrance of a ``TimeSynchronizer``: ``add(slot, msg)`` runs the slot's check
    (``icdc_ros.ros.validate``), then, with ``ordered``, the stream's stamp order per slot; a failing
    message is a fault on ``diagnostics`` and never reaches the synchroniser. Messages the
    synchroniser drops unmatched (a partner — camera_info, pose, image — never came for their stamp)
    are ``unmatched_dropped`` faults."""

    def __init__(self, diagnostics: Diagnostics, sync, stream: str,
                 checks: Mapping[str, Callable[[Any], Fault | None]], ordered: bool = True):
        self.diagnostics, self.sync, self.stream, self.checks = diagnostics, sync, stream, dict(checks)
        self.order = StampOrder() if ordered else None

    def add(self, slot: str, msg) -> None:
        stamp = int(msg.header.stamp.sec) * 1_000_000_000 + int(msg.header.stamp.nanosec)
        where = f"{self.stream or '-'}/{slot}"
        check = self.checks.get(slot)
        fault = check(msg) if check is not None else None
        if fault is not None:
            fault = Fault(fault.kind, f"{where}: {fault.reason}")
        elif self.order is not None:
            fault = self.order.check(where, stamp)
        if fault is not None:
            self.diagnostics.fault(fault.kind, f"{fault.reason}; dropped")
            return
        before = self.sync.dropped
        self.sync.add(slot, stamp, msg)
        if self.sync.dropped > before:
            self.diagnostics.fault(UNMATCHED, f"{self.stream or '-'}: message(s) dropped without all of "
                                              f"{', '.join(self.sync.slots)} for their stamp",
                                   self.sync.dropped - before)


EXECUTORS = ("events", "single")


def make_executor(kind: str = "events") -> Executor:
    """A new executor: ``events`` = ``rclpy.experimental.EventsExecutor`` (C++ event queue: each
    subscription event takes every message it announces; no wait set rebuilt per turn), ``single`` =
    ``SingleThreadedExecutor``. With ``events``, publish only from callbacks that it runs (timers,
    subscriptions), never from another thread while it spins (that can deadlock), and do not
    ``reset()`` a 0-period timer from its own callback (each reset queues an extra firing)."""
    if kind == "events":
        from rclpy.experimental import EventsExecutor

        return EventsExecutor()
    if kind == "single":
        return SingleThreadedExecutor()
    raise InputError(f"executor must be one of {EXECUTORS}, got {kind!r}")


def run_node(make_node: Callable[[], Node], args=None, default_executor: str = "events",
             spin: Callable[[Executor, Node], Any] | None = None,
             on_exit: Callable[[Node], None] | None = None) -> None:
    """The body of every node's ``main()`` (``ros2 run icdc_ros <node>``): rclpy.init, build the node,
    spin it (``spin``, default ``spin_forever``) in the executor its ``executor`` parameter names (else
    ``default_executor``; a bad name is logged and 'single' used), ``on_exit(node)`` and a clean
    shutdown, also on Ctrl-C."""
    rclpy.init(args=args)
    node = make_node()
    try:
        executor = make_executor(getattr(node, "p", {}).get("executor", default_executor))
    except InputError as exc:
        node.get_logger().error(f"{exc}; using 'single'")
        executor = make_executor("single")
    executor.add_node(node)
    try:
        (spin or spin_forever)(executor, node)
    except KeyboardInterrupt:
        pass
    finally:
        if on_exit is not None:
            on_exit(node)
        executor.shutdown()
        node.destroy_node()
        if rclpy.ok():
            rclpy.shutdown()


def spin_forever(executor: Executor, _node: Node | None = None, step_s: float = 0.1) -> None:
    """Spin ``executor`` until its context shuts down (Ctrl-C, rclpy.shutdown). ``spin_once`` in a loop:
    rclpy's ``EventsExecutor.spin()`` ran no callback at all in a node's own process (its timers and
    subscriptions stayed silent), while ``spin_once`` runs them."""
    while rclpy.ok(context=executor.context):
        executor.spin_once(timeout_sec=step_s)


def spin_until(executor: Executor, condition: Callable[[], bool], timeout_s: float, step_s: float = 0.01) -> bool:
    """Spin ``executor`` until ``condition()`` holds or ``timeout_s`` passes; returns condition()."""
    deadline = time.monotonic() + timeout_s
    while not condition() and time.monotonic() < deadline and rclpy.ok(context=executor.context):
        executor.spin_once(timeout_sec=step_s)
    return condition()


def spin_for(executor: Executor, duration_s: float, step_s: float = 0.01) -> None:
    """Spin ``executor`` for ``duration_s`` (e.g. to let in-process subscribers drain their queues)."""
    spin_until(executor, lambda: False, duration_s, step_s)
