"""Helpers every icdc node uses: parameters declared once from a table of defaults with
descriptions, parameter YAML files (``node_name: ros__parameters:``), /diagnostics, the executor to spin
in (``make_executor``: ``events`` | ``single``), and spinning an in-process executor until a
condition holds (tests, launch scripts, CLI twins)."""
from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Mapping

import rclpy
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from rcl_interfaces.msg import ParameterDescriptor
from rclpy.executors import Executor, SingleThreadedExecutor
from rclpy.node import Node
from rclpy.parameter import Parameter, parameter_dict_from_yaml_file

from icdc_ros.ros.qos import reliable_qos
from icdc_ros.utils import InputError

OK, WARN, ERROR = DiagnosticStatus.OK, DiagnosticStatus.WARN, DiagnosticStatus.ERROR


@dataclass(frozen=True)
class Param:
    """One node parameter: default value, description (shown by ``ros2 param describe``), and
    whether it may take values of several types (``dynamic``; list defaults are always dynamic so
    that an empty YAML list ``[]``, which ROS types as a bool array, is accepted)."""

    default: Any
    description: str
    dynamic: bool = False


def declare_parameters(node: Node, table: Mapping[str, Param]) -> dict[str, Any]:
    """Declare every parameter of ``table`` on ``node`` (overrides apply) and return their values;
    list parameters come back as Python lists (empty when unset)."""
    values: dict[str, Any] = {}
    for name, p in table.items():
        is_list = isinstance(p.default, (list, tuple))
        desc = ParameterDescriptor(description=p.description, dynamic_typing=p.dynamic or is_list)
        value = node.declare_parameter(name, list(p.default) if is_list else p.default, desc).value
        values[name] = list(value or []) if is_list else value
    return values


def load_parameter_file(path: Path | str, node_name: str) -> list[Parameter]:
    """Parameters for ``node_name`` from a ROS 2 parameter YAML (``node_name: ros__parameters:``),
    ready for ``Node(..., parameter_overrides=...)``."""
    path = Path(path)
    if not path.is_file():
        raise InputError(f"parameter file {path} does not exist")
    try:
        msgs = parameter_dict_from_yaml_file(str(path), target_nodes=[node_name])
    except Exception as exc:  # RuntimeError / yaml errors / unsupported value types
        raise InputError(f"parameter file {path}: no valid 'ros__parameters' for node {node_name!r} ({exc})") from exc
    return [Parameter.from_parameter_msg(m) for m in msgs.values()]


class Diagnostics:
    """Publishes one DiagnosticStatus (name = the node's name) on ``/diagnostics``."""

    def __init__(self, node: Node, hardware_id: str = "icdc_ros"):
        self.node = node
        self.hardware_id = hardware_id
        self.pub = node.create_publisher(DiagnosticArray, "/diagnostics", reliable_qos(10))

    def publish(self, level: bytes, message: str, values: Mapping[str, Any] | None = None) -> None:
        status = DiagnosticStatus(level=level, name=self.node.get_fully_qualified_name(), message=message,
                                  hardware_id=self.hardware_id,
                                  values=[KeyValue(key=str(k), value=str(v)) for k, v in (values or {}).items()])
        msg = DiagnosticArray(status=[status])
        msg.header.stamp = self.node.get_clock().now().to_msg()
        self.pub.publish(msg)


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
    spin it in the executor its ``executor`` parameter names (else ``default_executor``; a bad name
    is logged and 'single' used), ``on_exit(node)`` and a clean shutdown, also on Ctrl-C."""
    rclpy.init(args=args)
    node = make_node()
    try:
        executor = make_executor(getattr(node, "p", {}).get("executor", default_executor))
    except InputError as exc:
        node.get_logger().error(f"{exc}; using 'single'")
        executor = make_executor("single")
    executor.add_node(node)
    try:
        (spin or (lambda ex, _node: ex.spin()))(executor, node)
    except KeyboardInterrupt:
        pass
    finally:
        if on_exit is not None:
            on_exit(node)
        executor.shutdown()
        node.destroy_node()
        if rclpy.ok():
            rclpy.shutdown()


def spin_until(executor: Executor, condition: Callable[[], bool], timeout_s: float, step_s: float = 0.01) -> bool:
    """Spin ``executor`` until ``condition()`` holds or ``timeout_s`` passes; returns condition()."""
    deadline = time.monotonic() + timeout_s
    while not condition() and time.monotonic() < deadline and rclpy.ok(context=executor.context):
        executor.spin_once(timeout_sec=step_s)
    return condition()


def spin_for(executor: Executor, duration_s: float, step_s: float = 0.01) -> None:
    """Spin ``executor`` for ``duration_s`` (e.g. to let in-process subscribers drain their queues)."""
    spin_until(executor, lambda: False, duration_s, step_s)
