"""Compressed camera images (sensor_msgs/CompressedImage, png or jpeg) ↔ numpy arrays.

The ``format`` field follows image_transport's compressed plugin: ``"<encoding>; <codec> compressed
<target>"``, where ``<encoding>`` is the raw image's encoding and ``<target>`` what the codec holds —
``bgr8`` for colour (OpenCV's channel order), the encoding itself for mono (e.g. ``"rgb8; jpeg
compressed bgr8"``, ``"mono8; png compressed mono8"``). Other writers put only ``"jpeg"`` or
``"png"``; decoding accepts every one of these. The codec is OpenCV's (imencode / imdecode).

Pure numpy + OpenCV, no rclpy: bagio, the player and the ROS subscriptions share these functions.
"""
from __future__ import annotations

import argparse

import cv2
import numpy as np

from icdc_ros.utils import InputError

FORMATS = ("png", "jpeg")
DEFAULT_JPEG_QUALITY = 95  # image_transport's default jpeg_quality
DEFAULT_PNG_LEVEL = 3  # image_transport's default png_level (zlib level; lossless at any level)

_CODEC_ALIASES = {"png": "png", "jpeg": "jpeg", "jpg": "jpeg"}
_MONO16 = ("mono16", "16UC1")


def _check_format(fmt: str) -> str:
    codec = _CODEC_ALIASES.get(str(fmt).lower())
    if codec is None:
        raise InputError(f"compressed image format must be one of {FORMATS}, got {fmt!r}")
    return codec


def _array_encoding(a: np.ndarray, encoding: str | None) -> str:
    """Encoding of a raw image array (bagio's convention: H×W×3 uint8 is rgb8 unless told bgr8)."""
    if a.dtype == np.uint8 and a.ndim == 2:
        found = "mono8"
    elif a.dtype == np.uint8 and a.ndim == 3 and a.shape[2] == 3:
        found = "rgb8"
    elif a.dtype == np.uint16 and a.ndim == 2:
        found = "mono16"
    else:
        raise InputError(f"cannot compress an image array of dtype={a.dtype} shape={a.shape} "
                         "(png/jpeg take H×W uint8, H×W×3 uint8 or, png only, H×W uint16)")
    if encoding is None:
        return found
    if found == "rgb8" and encoding in ("rgb8", "bgr8"):
        return encoding
    if found == "mono16" and encoding in _MONO16:
        return encoding
    if encoding != found:
        raise InputError(f"encoding {encoding!r} does not match an array of dtype={a.dtype} shape={a.shape}")
    return encoding


def encode_image(array: np.ndarray, fmt: str, quality: int = DEFAULT_JPEG_QUALITY,
                 png_level: int = DEFAULT_PNG_LEVEL, encoding: str | None = None) -> tuple[str, bytes]:
    """(format field, compressed bytes) of a raw image array.

    ``array``: H×W uint8 (mono8), H×W×3 uint8 (rgb8, or bgr8 when ``encoding='bgr8'``) or H×W
    uint16 (mono16/16UC1, png only). ``quality`` is jpeg's 0–100, ``png_level`` zlib's 0–9.
    """
    codec = _check_format(fmt)
    a = np.ascontiguousarray(array)
    enc = _array_encoding(a, encoding)
    if codec == "jpeg" and a.dtype != np.uint8:
        raise InputError(f"jpeg takes 8-bit images only, got {enc}")
    if enc == "rgb8":
        a = a[..., ::-1]  # OpenCV writes colour from BGR order
    if a.ndim == 3:
        target = "bgr8"
    else:
        target = enc
    if codec == "jpeg":
        if not 0 <= int(quality) <= 100:
            raise InputError(f"jpeg quality must be in 0..100, got {quality}")
        params = [cv2.IMWRITE_JPEG_QUALITY, int(quality)]
    else:
        if not 0 <= int(png_level) <= 9:
            raise InputError(f"png level must be in 0..9, got {png_level}")
        params = [cv2.IMWRITE_PNG_COMPRESSION, int(png_level)]
    ok, buf = cv2.imencode(".jpg" if codec == "jpeg" else ".png", np.ascontiguousarray(a), params)
    if not ok:
        raise InputError(f"OpenCV could not encode a {enc} image of shape {array.shape} as {codec}")
    return f"{enc}; {codec} compressed {target}", buf.tobytes()


def parse_format(format_str: str) -> tuple[str | None, str]:
    """(raw encoding or None, codec 'png'|'jpeg') of a CompressedImage ``format`` field."""
    text = str(format_str).strip()
    if ";" in text:
        enc, rest = (s.strip() for s in text.split(";", 1))
        words = rest.split()
        if len(words) < 2 or words[1] != "compressed":
            raise InputError(f"unsupported CompressedImage format {format_str!r} "
                             "(expected '<encoding>; png|jpeg compressed [<target>]')")
        return (enc or None), _check_format(words[0])
    if not text:
        return None, ""  # no format at all: let the codec's magic bytes decide
    return None, _check_format(text.split()[0])


def decode_image(format_str: str, data) -> tuple[np.ndarray, str]:
    """(array, encoding) of a compressed image; the encoding is the decoded one: mono8, rgb8 (when
    the raw image was rgb8), bgr8 (colour otherwise, OpenCV's order), or 16UC1/mono16 for 16-bit
    png. Undecodable bytes or an unknown format raise InputError."""
    enc, _codec = parse_format(format_str)
    buf = np.frombuffer(data, dtype=np.uint8) if not isinstance(data, np.ndarray) else data.reshape(-1).view(np.uint8)
    if buf.size == 0:
        raise InputError(f"empty CompressedImage data (format {format_str!r})")
    a = cv2.imdecode(buf, cv2.IMREAD_UNCHANGED)
    if a is None:
        raise InputError(f"CompressedImage data ({buf.size} bytes, format {format_str!r}) is not a "
                         "decodable png/jpeg image")
    if a.ndim == 3 and a.shape[2] == 1:
        a = a[..., 0]
    if a.ndim == 2:
        if a.dtype == np.uint16:
            return a, (enc if enc in _MONO16 else "16UC1")
        if a.dtype == np.uint8:
            return a, "mono8"
    elif a.dtype == np.uint8 and a.shape[2] in (3, 4):
        if a.shape[2] == 4:
            a = cv2.cvtColor(a, cv2.COLOR_BGRA2BGR)
        if enc == "mono8":
            return cv2.cvtColor(a, cv2.COLOR_BGR2GRAY), "mono8"
        if enc == "rgb8":
            return np.ascontiguousarray(a[..., ::-1]), "rgb8"
        return a, "bgr8"
    raise InputError(f"unsupported decoded image dtype={a.dtype} shape={a.shape} (format {format_str!r})")


def add_compressed_argument(parser: argparse.ArgumentParser) -> None:
    """``--compressed png|jpeg`` and ``--jpeg-quality`` (the bag writers' CLI: import-4seasons, synth)."""
    parser.add_argument("--compressed", default=None, choices=FORMATS,
                        help="write camera images as sensor_msgs/CompressedImage on <image topic>/compressed "
                        "(default: raw sensor_msgs/Image)")
    parser.add_argument("--jpeg-quality", type=int, default=DEFAULT_JPEG_QUALITY,
                        help="jpeg quality 0-100 with --compressed jpeg")
