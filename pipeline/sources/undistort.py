"""Undistortion of colour and depth images whose camera has lens distortion (e.g. a ROS CameraInfo
with non-zero ``d``).

The undistorted images keep the camera matrix K: the pixel (u, v) of the output shows the ray
``K^-1 (u, v, 1)``, so the recorded intrinsics stay K and distortion becomes zero. No rectifying
rotation is applied (R = I), so a point's z-depth does not change and depth values can be moved
without being recomputed. Colour is resampled bilinearly; depth with the nearest neighbour (a
depth value is never mixed with its neighbours, so no depth appears between an edge's two sides).
Pixels whose source lies outside the image become black (colour) and 0 (no reading, depth).

Models: ``plumb_bob`` / ``rational_polynomial`` (OpenCV's radial-tangential model, 4, 5, 8, 12 or
14 coefficients) and ``equidistant`` / ``fisheye`` (OpenCV's fisheye model, 4 coefficients).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from pipeline.errors import InputError

PINHOLE_MODELS = ("plumb_bob", "rational_polynomial")
FISHEYE_MODELS = ("equidistant", "fisheye")
PINHOLE_COUNTS = (4, 5, 8, 12, 14)


@dataclass(frozen=True)
class Undistorter:
    """Precomputed maps for one camera: ``map_x``, ``map_y`` (H, W) float32 source pixel
    coordinates of each output pixel, and their rounded copies for depth."""

    model: str
    coefficients: tuple[float, ...]
    map_x: np.ndarray
    map_y: np.ndarray

    def color(self, rgb: np.ndarray) -> np.ndarray:
        """(H, W, 3) uint8 -> undistorted (H, W, 3) uint8, bilinear."""
        return cv2.remap(rgb, self.map_x, self.map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT,
                         borderValue=0)

    def depth(self, depth: np.ndarray) -> np.ndarray:
        """(H, W) depth (any dtype, 0 = no reading) -> undistorted, nearest source pixel."""
        h, w = depth.shape[:2]
        xi, yi = np.rint(self.map_x).astype(np.int64), np.rint(self.map_y).astype(np.int64)
        inside = (xi >= 0) & (xi < w) & (yi >= 0) & (yi < h)
        out = np.zeros_like(depth)
        out[inside] = depth[yi[inside], xi[inside]]
        return out


def is_distorted(coefficients) -> bool:
    """True when any distortion coefficient is non-zero."""
    return bool(np.any(np.asarray(coefficients, dtype=np.float64) != 0))


def undistorter(model: str, coefficients, K: np.ndarray, size: tuple[int, int], where: str) -> Undistorter:
    """Maps for images of ``size`` = (width, height) from camera matrix ``K`` (3, 3) and the
    distortion ``model`` / ``coefficients``; InputError for an unknown model or coefficient count."""
    d = np.asarray(coefficients, dtype=np.float64).reshape(-1)
    if not np.all(np.isfinite(d)):
        raise InputError(where, f"distortion coefficients are not finite: {d.tolist()}")
    K = np.asarray(K, dtype=np.float64)
    if model in PINHOLE_MODELS:
        if d.size not in PINHOLE_COUNTS:
            raise InputError(where, f"distortion model {model!r} with {d.size} coefficients "
                                    f"(OpenCV takes {', '.join(map(str, PINHOLE_COUNTS))})")
        mx, my = cv2.initUndistortRectifyMap(K, d, None, K, size, cv2.CV_32FC1)
    elif model in FISHEYE_MODELS:
        if d.size < 4 or np.any(d[4:] != 0):
            raise InputError(where, f"distortion model {model!r} needs 4 coefficients, got {d.tolist()}")
        mx, my = cv2.fisheye.initUndistortRectifyMap(K, d[:4], np.eye(3), K, size, cv2.CV_32FC1)
    else:
        raise InputError(where, f"unsupported distortion model {model!r} with non-zero coefficients "
                                f"{d.tolist()} (supported: {', '.join(PINHOLE_MODELS + FISHEYE_MODELS)})")
    return Undistorter(model, tuple(float(x) for x in d), mx, my)
