"""Image subscriptions over image_transport's two common transports, without image_transport.

- ``raw``: sensor_msgs/Image on ``topic``;
- ``compressed``: sensor_msgs/CompressedImage (png or jpeg) on ``topic + "/compressed"``
  (image_transport's naming; a relative topic stays relative, so remaps and namespaces apply),
  decoded to a sensor_msgs/Image with the same header before the callback sees it.

The callback always receives a raw sensor_msgs/Image, so a node's image handling is the same for
both transports. Decoding (icdc_ros.data.compressed) is core code shared with bags and the player.
"""
from __future__ import annotations

from typing import Callable

from sensor_msgs.msg import CompressedImage, Image

from icdc_ros.data import bagio
from icdc_ros.data.compressed import decode_image
from icdc_ros.utils import InputError

TRANSPORTS = ("raw", "compressed")
UNDECODABLE = "undecodable_compressed"


def check_transport(transport: str) -> str:
    """The transport name itself; InputError naming the choices when it is not one of them."""
    if transport not in TRANSPORTS:
        raise InputError(f"image_transport must be one of {TRANSPORTS}, got {transport!r}")
    return transport


def transport_topic(topic: str, transport: str) -> str:
    """Topic a transport's messages travel on: ``topic`` (raw) or ``topic/compressed``."""
    check_transport(transport)
    return topic if transport == "raw" else topic.rstrip("/") + bagio.COMPRESSED_SUFFIX


def decompress_to_ros(msg) -> Image:
    """rclpy sensor_msgs/Image (same header; mono8, rgb8, bgr8 or 16UC1 as decoded) of an rclpy
    CompressedImage; InputError when its data does not decode."""
    array, enc = decode_image(msg.format, msg.data)
    body = bagio.image_body(array, enc)
    out = Image()
    out.header = msg.header
    out.height, out.width, out.encoding = int(body["height"]), int(body["width"]), body["encoding"]
    out.is_bigendian, out.step = 0, int(body["step"])
    out.data = body["data"].tobytes()
    return out


def subscribe_image(node, topic: str, callback: Callable[[Image], None], qos, transport: str = "raw",
                    on_error: Callable[[str, str], None] | None = None):
    """Subscribe ``callback(sensor_msgs/Image)`` to ``topic`` over ``transport`` ('raw' or
    'compressed'); returns the subscription.

    A compressed message that does not decode calls ``on_error('undecodable_compressed', reason)``
    (or logs a warning when no ``on_error`` is given) and is dropped instead of raising in the
    executor. An unknown transport raises InputError.
    """
    check_transport(transport)
    if transport == "raw":
        return node.create_subscription(Image, topic, callback, qos)

    subscription = None

    def _on_compressed(msg: CompressedImage) -> None:
        try:
            image = decompress_to_ros(msg)
        except InputError as exc:
            reason = f"{subscription.topic_name}: {exc}"
            if on_error is not None:
                on_error(UNDECODABLE, reason)
            else:
                node.get_logger().warning(reason)
            return
        callback(image)

    subscription = node.create_subscription(CompressedImage, transport_topic(topic, transport), _on_compressed, qos)
    return subscription
