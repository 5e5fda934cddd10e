"""Message type strings ('sensor_msgs/msg/Image', as bags store them) → rclpy message classes."""
from __future__ import annotations

import importlib
from functools import lru_cache

from icdc_ros.utils import InputError


@lru_cache(maxsize=None)
def msg_class(msgtype: str) -> type:
    """The rclpy class of ``pkg/msg/Name`` (also accepts ``pkg/Name``); InputError when unknown."""
    parts = msgtype.split("/")
    if len(parts) == 2:
        parts = [parts[0], "msg", parts[1]]
    if len(parts) != 3 or not all(parts):
        raise InputError(f"not a ROS 2 message type name: {msgtype!r} (expected pkg/msg/Name)")
    pkg, kind, name = parts
    try:
        return getattr(importlib.import_module(f"{pkg}.{kind}"), name)
    except (ImportError, AttributeError) as exc:
        raise InputError(f"message type {msgtype!r} is not installed ({exc})") from exc


def msgtype_of(cls_or_msg) -> str:
    """'pkg/msg/Name' of an rclpy message class or instance."""
    cls = cls_or_msg if isinstance(cls_or_msg, type) else type(cls_or_msg)
    pkg, kind = cls.__module__.split(".")[:2]
    return f"{pkg}/{kind}/{cls.__name__}"
