"""Decoding and validation of one frame's colour and depth images.

- Colour comes back as HxWx3 uint8 RGB. Files are decoded with OpenCV (BGR -> RGB); an alpha
  channel is dropped; a single-channel (grey) image is repeated to 3 channels; a 16-bit colour image
  is converted to 8 bits (``round(v / 257)``, i.e. 65535 -> 255).
- Depth comes back as HxW uint16 in the source's units (``seq.depth_scale`` units per metre).
  Anything else (8-bit, float, several channels) is an error: the readers do not guess units.
- Depth must be ``seq.intrinsics.width`` x ``height``. Colour must have the same size, except when
  ``seq.color_resize`` is set (ScanNet): then colour is resized to the depth size with
  ``cv2.INTER_AREA`` and its JPEG bytes are not kept, since they no longer match the pixels.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from pipeline.errors import InputError
from pipeline.sources.base import SourceFrame, SourceSequence

_JPEG_SOI = b"\xff\xd8\xff"
_JPEG_EOI = b"\xff\xd9"
_PNG_SIG = b"\x89PNG\r\n\x1a\n"


def _read_bytes(path: Path) -> bytes:
    try:
        return path.read_bytes()
    except FileNotFoundError:
        raise InputError(path, "missing image") from None
    except OSError as exc:
        raise InputError(path, f"cannot read image ({exc.__class__.__name__})") from None


def _decode(data: bytes, path: Path) -> np.ndarray:
    """Decode encoded image bytes (any OpenCV format) with IMREAD_UNCHANGED."""
    if data.startswith(_JPEG_SOI) and _JPEG_EOI not in data[-64:]:
        # libjpeg fills a truncated JPEG with grey and only warns: refuse it instead.
        raise InputError(path, "cannot decode image (truncated JPEG)")
    if data.startswith(_PNG_SIG) and b"IEND" not in data[-12:]:
        # libpng prints its own lines on stderr for a truncated PNG: refuse it before decoding.
        raise InputError(path, "cannot decode image (truncated PNG)")
    img = cv2.imdecode(np.frombuffer(data, dtype=np.uint8), cv2.IMREAD_UNCHANGED) if data else None
    if img is None:
        raise InputError(path, "cannot decode image")
    return img


def _size_text(shape: tuple[int, ...]) -> str:
    return f"{shape[1]}x{shape[0]}"


def _to_rgb8(img: np.ndarray, path: Path | str, bgr: bool) -> np.ndarray:
    """Any decoded colour image -> HxWx3 uint8 RGB (see module docstring)."""
    if img.ndim == 3 and img.shape[2] == 1:
        img = img[:, :, 0]
    if img.ndim == 2:
        img = np.repeat(img[:, :, None], 3, axis=2)
        bgr = False
    if img.ndim != 3 or img.shape[2] not in (3, 4):
        raise InputError(path, f"colour image has unsupported shape {img.shape}")
    img = img[:, :, :3]
    if img.dtype == np.uint16:
        img = ((img.astype(np.uint32) + 128) // 257).astype(np.uint8)
    elif img.dtype != np.uint8:
        raise InputError(path, f"colour image has unsupported dtype {img.dtype}")
    if bgr:
        img = img[:, :, ::-1]
    return np.ascontiguousarray(img)


def read_color(frame: SourceFrame, seq: SourceSequence) -> tuple[np.ndarray, bytes | None]:
    """The frame's colour image as (HxWx3 uint8 RGB, original bytes if the file (or the frame's
    ``color_jpeg``) is JPEG else None).

    H x W equals the depth size (``seq.intrinsics``); see the module docstring for resizing.
    """
    if frame.color_array is not None:
        where: Path | str = frame.color_path or f"{seq.root} (frame {frame.index} colour)"
        rgb, data = _to_rgb8(np.asarray(frame.color_array), where, bgr=False), frame.color_jpeg
    elif frame.color_path is not None:
        where = frame.color_path
        data = _read_bytes(where)
        rgb = _to_rgb8(_decode(data, where), where, bgr=True)
        data = data if data.startswith(_JPEG_SOI) else None
    else:
        raise InputError(seq.root, f"frame {frame.index} has no colour image")
    width, height = seq.intrinsics.width, seq.intrinsics.height
    if rgb.shape[:2] != (height, width):
        if not seq.color_resize:
            raise InputError(where, f"colour size {_size_text(rgb.shape)} differs from depth size {width}x{height}")
        rgb = cv2.resize(rgb, (width, height), interpolation=cv2.INTER_AREA)
        data = None
    return rgb, data


def read_depth(frame: SourceFrame, seq: SourceSequence) -> np.ndarray:
    """The frame's depth image as HxW uint16 in source units, H x W = the intrinsics' size."""
    if frame.depth_array is not None:
        where: Path | str = frame.depth_path or f"{seq.root} (frame {frame.index} depth)"
        depth = np.asarray(frame.depth_array)
    elif frame.depth_path is not None:
        where = frame.depth_path
        depth = _decode(_read_bytes(where), where)
    else:
        raise InputError(seq.root, f"frame {frame.index} has no depth image")
    if depth.ndim == 3 and depth.shape[2] == 1:
        depth = depth[:, :, 0]
    if depth.ndim != 2:
        raise InputError(where, f"depth must be one channel, found shape {depth.shape}")
    if depth.dtype != np.uint16:
        raise InputError(where, f"depth must be 16-bit unsigned, found {depth.dtype}")
    width, height = seq.intrinsics.width, seq.intrinsics.height
    if depth.shape != (height, width):
        raise InputError(where, f"depth size {_size_text(depth.shape)} differs from the intrinsics' {width}x{height}")
    return depth
