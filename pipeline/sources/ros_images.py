"""Decoding of ROS 2 image messages: ``sensor_msgs/msg/Image`` and ``sensor_msgs/msg/CompressedImage``.

- ``Image``: colour rgb8/bgr8/rgba8/bgra8; depth 16UC1/mono16 (millimetres) or 32FC1 (metres).
- ``CompressedImage`` colour (``compressed_image_transport``): ``format`` ``jpeg`` / ``png`` or
  ``<encoding>; jpeg|png compressed <target>`` (e.g. ``rgb8; jpeg compressed bgr8``). The payload
  is what ``cv::imencode`` wrote, so it decodes to BGR (or grey for mono8, repeated to 3 channels).
- ``CompressedImage`` depth (``compressed_depth_image_transport``): ``format``
  ``16UC1; compressedDepth [png]`` or ``32FC1; compressedDepth [png]``. The payload is a 12-byte
  header (int32 format, float32 quantisation parameters A and B, little-endian) and a 16-bit PNG:
  for 16UC1 the depth in millimetres, for 32FC1 the quantised inverse depth ``q = A / z + B``
  (``z = A / (q - B)`` metres; q = 0: no reading). The ``rvl`` codec is refused. A 16UC1 image
  sent through the plain ``compressed`` transport (``16UC1; png compressed ...``) is depth too.
- Depth comes back as HxW uint16 millimetres: metres are rounded to millimetres; non-finite,
  non-positive or over 65.535 m readings become 0.
"""

from __future__ import annotations

import struct

import cv2
import numpy as np

from pipeline.errors import InputError

IMAGE = "sensor_msgs/msg/Image"
COMPRESSED = "sensor_msgs/msg/CompressedImage"
IMAGE_TYPES = (IMAGE, COMPRESSED)
COLOR_ENCODINGS = {"rgb8": (3, False), "bgr8": (3, True), "rgba8": (4, False), "bgra8": (4, True)}
DEPTH_ENCODINGS = {"16UC1": "u2", "mono16": "u2", "32FC1": "f4"}
COMPRESSED_COLOR = ("rgb8", "bgr8", "rgba8", "bgra8", "mono8", "rgb16", "bgr16", "mono16", "8UC3", "8UC1")
DEPTH_HEADER = struct.Struct("<iff")  # compressed_depth_image_transport's ConfigHeader: 12 bytes


def role(msgtype: str, msg) -> str | None:
    """'colour', 'depth' or None (not usable) for an image message of type ``msgtype``."""
    if msgtype == IMAGE:
        return "colour" if msg.encoding in COLOR_ENCODINGS else "depth" if msg.encoding in DEPTH_ENCODINGS else None
    fmt = str(msg.format)
    encoding, _, rest = fmt.partition(";")
    encoding, rest = encoding.strip(), rest.strip()
    if "compressedDepth" in fmt:
        return "depth" if encoding in ("16UC1", "32FC1") else None
    if not rest:
        return "colour" if encoding.lower() in ("jpeg", "jpg", "png") else None
    if encoding in ("16UC1", "mono16") and rest.startswith("png"):
        return "depth"
    return "colour" if encoding in COMPRESSED_COLOR and rest.startswith(("jpeg", "png")) else None


def label(msgtype: str, msg) -> str:
    """The encoding (Image) or format (CompressedImage) string, for messages."""
    return str(msg.encoding if msgtype == IMAGE else msg.format)


def size(msgtype: str, msg, where: str) -> tuple[int, int]:
    """(width, height) of the image; CompressedImage payloads are decoded for it."""
    if msgtype == IMAGE:
        return int(msg.width), int(msg.height)
    img = decode(msgtype, msg, where)
    return int(img.shape[1]), int(img.shape[0])


def decode(msgtype: str, msg, where: str) -> np.ndarray:
    """The image as HxWx3 uint8 RGB (colour) or HxW uint16 millimetres (depth)."""
    if msgtype == IMAGE:
        return image_array(msg, where)
    kind = role(msgtype, msg)
    if kind is None:
        raise InputError(where, f"unsupported CompressedImage format {msg.format!r}")
    data = np.asarray(msg.data, dtype=np.uint8).tobytes()
    if kind == "depth" and "compressedDepth" in str(msg.format):
        return _compressed_depth(data, str(msg.format), where)
    img = _imdecode(data, where)
    if kind == "depth":
        if img.dtype != np.uint16 or img.ndim != 2:
            raise InputError(where, f"compressed depth is not a 16-bit one-channel PNG ({img.dtype}, {img.shape})")
        return img
    return _bgr_to_rgb8(img, where)


def jpeg_bytes(msgtype: str, msg) -> bytes | None:
    """The payload of a JPEG colour CompressedImage (to keep as it is), else None."""
    if msgtype != COMPRESSED or role(msgtype, msg) != "colour":
        return None
    data = np.asarray(msg.data, dtype=np.uint8).tobytes()
    return data if data.startswith(b"\xff\xd8\xff") else None


def _imdecode(data: bytes, where: str) -> np.ndarray:
    img = cv2.imdecode(np.frombuffer(data, dtype=np.uint8), cv2.IMREAD_UNCHANGED) if data else None
    if img is None:
        raise InputError(where, "cannot decode CompressedImage payload")
    return img


def _bgr_to_rgb8(img: np.ndarray, where: str) -> np.ndarray:
    if img.ndim == 2:
        img = np.repeat(img[:, :, None], 3, axis=2)
    elif img.ndim == 3 and img.shape[2] in (3, 4):
        img = img[:, :, 2::-1]
    else:
        raise InputError(where, f"compressed colour image has unsupported shape {img.shape}")
    if img.dtype == np.uint16:
        img = (img.astype(np.uint32) + 128) // 257
    return np.ascontiguousarray(img.astype(np.uint8))


def _compressed_depth(data: bytes, fmt: str, where: str) -> np.ndarray:
    """A compressedDepth payload (header + PNG) -> HxW uint16 millimetres (module docstring)."""
    if "compressedDepth rvl" in fmt:
        raise InputError(where, f"compressedDepth codec rvl is not supported ({fmt!r}); record with png")
    if len(data) <= DEPTH_HEADER.size:
        raise InputError(where, "compressedDepth payload too short")
    _, quant_a, quant_b = DEPTH_HEADER.unpack_from(data)
    img = _imdecode(data[DEPTH_HEADER.size:], where)
    if img.dtype != np.uint16 or img.ndim != 2:
        raise InputError(where, f"compressedDepth PNG is not 16-bit one-channel ({img.dtype}, {img.shape})")
    if fmt.startswith("16UC1"):
        return img
    q = img.astype(np.float64)
    with np.errstate(divide="ignore", invalid="ignore"):
        metres = np.where(img > 0, np.float32(quant_a) / (q - np.float32(quant_b)), np.nan)
    return metres_to_mm(metres)


def metres_to_mm(depth: np.ndarray) -> np.ndarray:
    """Float metres -> uint16 millimetres; non-finite, non-positive or > 65.535 m -> 0."""
    with np.errstate(invalid="ignore"):
        mm = np.where(np.isfinite(depth) & (depth > 0), np.round(depth * 1000.0), 0.0)
        return np.where(mm <= 65535, mm, 0).astype(np.uint16)


def image_array(msg, where: str) -> np.ndarray:
    """A sensor_msgs/Image -> HxWx3 uint8 RGB (colour) or HxW uint16 millimetres (depth)."""
    enc, h, w = msg.encoding, int(msg.height), int(msg.width)
    if enc in COLOR_ENCODINGS:
        channels, dtype = COLOR_ENCODINGS[enc][0], np.dtype("u1")
    elif enc in DEPTH_ENCODINGS:
        channels, dtype = 1, np.dtype(DEPTH_ENCODINGS[enc]).newbyteorder(">" if msg.is_bigendian else "<")
    else:
        raise InputError(where, f"unsupported image encoding {enc!r}")
    row = w * channels * dtype.itemsize
    data = np.asarray(msg.data, dtype=np.uint8)
    if h == 0 or w == 0 or msg.step < row or data.size < msg.step * h:
        raise InputError(where, f"image data too short for {w}x{h} {enc}")
    img = np.ascontiguousarray(data[: msg.step * h].reshape(h, msg.step)[:, :row]).view(dtype).reshape(h, w, channels)
    if enc in COLOR_ENCODINGS:
        img = img[:, :, :3]
        return np.ascontiguousarray(img[:, :, ::-1] if COLOR_ENCODINGS[enc][1] else img)
    depth = img[:, :, 0].astype(dtype.newbyteorder("="))
    return metres_to_mm(depth) if enc == "32FC1" else depth.astype(np.uint16)
