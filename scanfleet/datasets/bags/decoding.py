"""Decoding sensor_msgs Image / CompressedImage messages to colour (H, W, 3) uint8 and depth (H, W) float32 metres."""

from __future__ import annotations

import io

import numpy as np
from PIL import Image


COLOR_ENCODINGS = ("bgra8", "rgb8", "bgr8", "rgba8", "mono8")
DEPTH_ENCODINGS = ("16UC1", "mono16", "32FC1")

class _SkipMessage(Exception):
    """A message that cannot be used; args = (reason, detail)."""


def _image_rows(msg, channels: int, dtype: np.dtype) -> np.ndarray:
    height, width, step = int(msg.height), int(msg.width), int(msg.step)
    itemsize = np.dtype(dtype).itemsize
    data = np.asarray(msg.data, dtype=np.uint8)
    row_bytes = width * channels * itemsize
    if step < row_bytes or data.size < step * height or height == 0 or width == 0:
        raise _SkipMessage("corrupt_message", f"image {width}x{height} step {step} has {data.size} bytes of data; the message is damaged")
    rows = data[: step * height].reshape(height, step)[:, :row_bytes]
    dt = np.dtype(dtype).newbyteorder(">" if msg.is_bigendian else "<")
    values = np.ascontiguousarray(rows).view(dt).reshape(height, width, channels) if channels > 1 else np.ascontiguousarray(rows).view(dt).reshape(height, width)
    return values.astype(np.dtype(dtype).newbyteorder("="), copy=False)


def _pick_channels(pixels: np.ndarray, order: tuple[int, int, int]) -> np.ndarray:
    """(H, W, C) -> contiguous (H, W, 3) with the given channel order (one plane copy per channel: 4x faster than a reversed view)."""
    out = np.empty(pixels.shape[:2] + (3,), np.uint8)
    for i, c in enumerate(order):
        out[..., i] = pixels[..., c]
    return out


def decode_color(msg) -> np.ndarray:
    """sensor_msgs/Image (bgra8, rgb8, bgr8, rgba8, mono8) or CompressedImage (jpeg, png) -> (H, W, 3) uint8 RGB."""
    if hasattr(msg, "format") and not hasattr(msg, "encoding"):
        try:
            return np.asarray(Image.open(io.BytesIO(np.asarray(msg.data, dtype=np.uint8).tobytes())).convert("RGB"))
        except Exception as err:  # PIL raises many types on bad data
            raise _SkipMessage("undecodable_image", f"compressed colour image ({msg.format!r}) could not be decoded: {err}") from None
    enc = str(msg.encoding).lower()
    if enc == "bgra8":
        return _pick_channels(_image_rows(msg, 4, np.uint8), (2, 1, 0))
    if enc == "rgba8":
        return _pick_channels(_image_rows(msg, 4, np.uint8), (0, 1, 2))
    if enc == "rgb8":
        return _image_rows(msg, 3, np.uint8)
    if enc == "bgr8":
        return _pick_channels(_image_rows(msg, 3, np.uint8), (2, 1, 0))
    if enc == "mono8":
        return np.repeat(_image_rows(msg, 1, np.uint8)[..., None], 3, axis=-1)
    raise _SkipMessage("unknown_color_encoding", f"colour encoding {msg.encoding!r} is not supported (supported: "
                       f"{', '.join(COLOR_ENCODINGS)}, or a jpeg/png CompressedImage); set the Azure Kinect driver's "
                       "color_format to bgra8")


def decode_depth(msg, scale_16uc1: float = 0.001) -> np.ndarray:
    """sensor_msgs/Image 16UC1 (units of scale_16uc1 metres) or 32FC1 (metres) -> (H, W) float32 metres, 0 = invalid."""
    enc = str(msg.encoding)
    if enc in ("16UC1", "mono16"):
        return _image_rows(msg, 1, np.uint16).astype(np.float32) * np.float32(scale_16uc1)
    if enc == "32FC1":
        depth = _image_rows(msg, 1, np.float32).astype(np.float32)
        return np.where(np.isfinite(depth) & (depth > 0), depth, 0.0).astype(np.float32)
    raise _SkipMessage("unknown_depth_encoding", f"depth encoding {enc!r} is not supported (supported: "
                       f"{', '.join(DEPTH_ENCODINGS)}); record the driver's depth_to_rgb/image_raw topic")


def _stamp_ns(msg, fallback: int) -> int:
    stamp = msg.header.stamp
    t = int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)
    return t if t > 0 else int(fallback)
