"""MCAP scans with the Foxglove well-known schemas (protobuf), so a scan opens in Foxglove.

Topics, one message each per frame, all with the frame's timestamp as log time and the frame index
as the message sequence number:

- ``/camera/color``: ``foxglove.RawImage`` (rgb8, lossless) or ``foxglove.CompressedImage`` (the
  source's own JPEG bytes);
- ``/camera/depth``: ``foxglove.RawImage`` 16UC1 in the source's depth units (bit-exact);
- ``/camera/calibration``: ``foxglove.CameraCalibration`` (pinhole, no distortion);
- ``/camera/pose_gt``: ``foxglove.PoseInFrame`` in frame ``world``, when ground truth exists;
- ``/tf``: ``foxglove.FrameTransform`` world -> camera_gt and camera_gt -> camera (identity), when
  ground truth exists, so Foxglove's 3D panel places the images at the ground-truth camera.

The frames (:data:`FRAME_WORLD` and the rest): ``world`` is the ground-truth world; images and
calibration are in ``camera``. A trajectory MCAP (the slam and refine stages' ``poses.mcap``,
:func:`pipeline.io.frames.write_trajectory_mcap`) publishes world -> ``<stage>_world`` (the
estimated world, aligned to the ground truth when the scan has it, else the identity) and
``<stage>_world`` -> ``camera_<stage>``, and, for a scan without ground truth,
``camera_<stage>`` -> camera: every frame a message names is reachable in /tf from ``world`` once
the scan and its trajectory MCAP are open together.

Poses are camera-to-world in the OpenCV camera frame (x right, y down, z forward). A metadata record
``spslam.scan`` holds the source format, depth scale, invalid depth values, intrinsics, frame count
and the sha256 of every source file.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator

import cv2
import numpy as np
from foxglove_schemas_protobuf.CameraCalibration_pb2 import CameraCalibration
from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
from foxglove_schemas_protobuf.FrameTransform_pb2 import FrameTransform
from foxglove_schemas_protobuf.PoseInFrame_pb2 import PoseInFrame
from foxglove_schemas_protobuf.RawImage_pb2 import RawImage
from mcap.exceptions import McapError
from mcap.reader import make_reader
from mcap.writer import CompressionType
from mcap_protobuf.decoder import DecoderFactory
from mcap_protobuf.writer import Writer
from scipy.spatial.transform import Rotation

from pipeline.errors import InputError

TOPIC_COLOR = "/camera/color"
TOPIC_DEPTH = "/camera/depth"
TOPIC_CALIB = "/camera/calibration"
TOPIC_POSE_GT = "/camera/pose_gt"
TOPIC_TF = "/tf"
METADATA_NAME = "spslam.scan"
POSES_METADATA_NAME = "spslam.poses"
FRAME_WORLD = "world"
FRAME_CAMERA = "camera"
FRAME_CAMERA_GT = "camera_gt"
FRAME_TOPICS = (TOPIC_COLOR, TOPIC_DEPTH, TOPIC_POSE_GT)
DEPTH_ENCODINGS = ("16UC1", "mono16")

_COMPRESSION = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4,
                "none": CompressionType.NONE}


def _stamp(msg_time, t: float) -> None:
    sec = int(np.floor(t))
    msg_time.seconds = sec
    msg_time.nanos = int(round((t - sec) * 1e9)) % 1_000_000_000


def _pose_fields(target, T: np.ndarray) -> None:
    """Fill a foxglove Pose-like (position/orientation) from a 4x4 matrix."""
    target.position.x, target.position.y, target.position.z = (float(v) for v in T[:3, 3])
    _rotation_fields(target.orientation, T[:3, :3])


def _rotation_fields(target, R: np.ndarray) -> None:
    """Fill a foxglove Quaternion (x y z w) from a 3x3 rotation."""
    target.x, target.y, target.z, target.w = (float(v) for v in Rotation.from_matrix(R).as_quat())


def pose_matrix(position, orientation) -> np.ndarray:
    """4x4 camera-to-world from foxglove position / orientation messages."""
    T = np.eye(4)
    T[:3, :3] = Rotation.from_quat(
        [orientation.x, orientation.y, orientation.z, orientation.w]).as_matrix()
    T[:3, 3] = [position.x, position.y, position.z]
    return T


class ScanWriter:
    """Writes frames of one scan. Use as a context manager; metadata is written at close."""

    def __init__(self, path: Path, compression: str = "zstd"):
        self._file = open(path, "wb")
        self._writer = Writer(self._file, compression=_COMPRESSION[compression],
                              chunk_size=4 * 1024 * 1024)
        self.count = 0

    def write_frame(self, index: int, t: float, rgb: np.ndarray, depth: np.ndarray,
                    K: np.ndarray, pose: np.ndarray | None, jpeg: bytes | None = None) -> None:
        """rgb (H,W,3) uint8; depth (H,W) uint16 in source units; K (3,3); pose 4x4 or None."""
        h, w = depth.shape
        ns = int(round(t * 1e9))
        if jpeg is not None:
            msg = CompressedImage(frame_id=FRAME_CAMERA, data=jpeg, format="jpeg")
        else:
            msg = RawImage(frame_id=FRAME_CAMERA, width=w, height=h, encoding="rgb8", step=w * 3,
                           data=np.ascontiguousarray(rgb).tobytes())
        _stamp(msg.timestamp, t)
        self._put(TOPIC_COLOR, msg, ns, index)
        d = RawImage(frame_id=FRAME_CAMERA, width=w, height=h, encoding="16UC1", step=w * 2,
                     data=np.ascontiguousarray(depth, dtype="<u2").tobytes())
        _stamp(d.timestamp, t)
        self._put(TOPIC_DEPTH, d, ns, index)
        self._put(TOPIC_CALIB, _calibration(K, w, h, t), ns, index)
        if pose is not None:
            self.write_pose(TOPIC_POSE_GT, index, t, pose, FRAME_WORLD, FRAME_CAMERA_GT)
            self.write_transform(index, t, FRAME_CAMERA_GT, FRAME_CAMERA, np.eye(4))
        self.count += 1

    def write_pose(self, topic: str, index: int, t: float, pose: np.ndarray, parent: str,
                   child: str) -> None:
        """A PoseInFrame in frame ``parent`` on ``topic`` plus the matching ``parent`` ->
        ``child`` FrameTransform."""
        ns = int(round(t * 1e9))
        p = PoseInFrame(frame_id=parent)
        _stamp(p.timestamp, t)
        _pose_fields(p.pose, pose)
        self._put(topic, p, ns, index)
        self.write_transform(index, t, parent, child, pose)

    def write_transform(self, index: int, t: float, parent: str, child: str,
                        T: np.ndarray) -> None:
        """A ``parent`` -> ``child`` FrameTransform on /tf: ``T`` (4x4) maps child coordinates
        to parent coordinates."""
        ns = int(round(t * 1e9))
        tf = FrameTransform(parent_frame_id=parent, child_frame_id=child)
        _stamp(tf.timestamp, t)
        tf.translation.x, tf.translation.y, tf.translation.z = (float(v) for v in T[:3, 3])
        _rotation_fields(tf.rotation, T[:3, :3])
        self._put(TOPIC_TF, tf, ns, index)

    def _put(self, topic: str, msg, ns: int, index: int) -> None:
        self._writer.write_message(topic, msg, log_time=ns, publish_time=ns, sequence=index)

    def add_metadata(self, data: dict, name: str = METADATA_NAME) -> None:
        """Plain data, stored as JSON strings under the record ``name`` (``spslam.scan``)."""
        self._writer.add_metadata(name, {k: json.dumps(v) for k, v in data.items()})

    def close(self) -> None:
        self._writer.finish()
        self._file.flush()
        self._file.close()

    def __enter__(self) -> "ScanWriter":
        return self

    def __exit__(self, *exc) -> None:
        if exc[0] is None:
            self.close()
        else:
            self._file.close()


def _calibration(K: np.ndarray, w: int, h: int, t: float) -> CameraCalibration:
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    c = CameraCalibration(frame_id=FRAME_CAMERA, width=w, height=h, distortion_model="plumb_bob",
                          D=[0.0] * 5, K=[float(v) for v in K.reshape(-1)],
                          R=[1.0, 0, 0, 0, 1.0, 0, 0, 0, 1.0],
                          P=[float(fx), 0, float(cx), 0, 0, float(fy), float(cy), 0, 0, 0, 1.0, 0])
    _stamp(c.timestamp, t)
    return c


@dataclass
class ScanFrame:
    """A decoded frame. rgb (H,W,3) uint8; depth (H,W) float32 metres with 0 = invalid;
    depth_raw (H,W) uint16 as stored; pose_gt 4x4 camera-to-world (OpenCV frame) or None."""

    index: int
    timestamp: float
    rgb: np.ndarray
    depth: np.ndarray
    depth_raw: np.ndarray
    pose_gt: np.ndarray | None


@dataclass(frozen=True)
class ScanInfo:
    """The ``spslam.scan`` metadata record, decoded."""

    format: str
    num_frames: int
    width: int
    height: int
    K: np.ndarray
    depth_scale: float
    depth_invalid: tuple[int, ...]
    raw: dict


def scan_info(record: dict[str, str]) -> ScanInfo:
    """Decode and check the ``spslam.scan`` record (JSON strings); ValueError, KeyError or
    TypeError when a value is not JSON, a required key is missing or a value is out of shape."""
    raw = {k: json.loads(v) for k, v in record.items()}
    info = ScanInfo(format=str(raw["format"]), num_frames=int(raw["num_frames"]),
                    width=int(raw["width"]), height=int(raw["height"]),
                    K=np.array(raw["K"], dtype=np.float64).reshape(3, 3),
                    depth_scale=float(raw["depth_scale"]),
                    depth_invalid=tuple(int(v) for v in raw.get("depth_invalid", [0])), raw=raw)
    if min(info.num_frames, info.width, info.height) < 1 or not info.depth_scale > 0:
        raise ValueError("num_frames, width, height and depth_scale must be positive")
    if not np.isfinite(info.K).all():
        raise ValueError("K must be finite")
    return info


class ScanReader:
    """Streams frames of a scan MCAP one at a time (never the whole scan in memory)."""

    def __init__(self, path: Path):
        self.path = Path(path)
        if not self.path.is_file():
            raise InputError(self.path, "no such scan file")
        self.info = self._read_info()

    def _open(self):
        f = open(self.path, "rb")
        return f, make_reader(f, decoder_factories=[DecoderFactory()])

    def _read_info(self) -> ScanInfo:
        try:
            f, reader = self._open()
            try:
                summary = reader.get_summary()
                if summary is None:
                    raise InputError(self.path, "truncated or incomplete MCAP (no summary section)")
                meta = [m for m in reader.iter_metadata() if m.name == METADATA_NAME]
            finally:
                f.close()
        except (McapError, ValueError, EOFError) as e:
            raise InputError(self.path, f"not a readable MCAP ({e})") from None
        for ch in summary.channels.values():
            if ch.topic in FRAME_TOPICS and ch.message_encoding != "protobuf":
                raise InputError(self.path, f"channel {ch.topic}: message encoding "
                                            f"'{ch.message_encoding}', expected 'protobuf'")
        if not meta:
            raise InputError(self.path, f"MCAP has no '{METADATA_NAME}' metadata record")
        try:
            return scan_info(meta[0].metadata)
        except (ValueError, KeyError, TypeError) as e:
            raise InputError(self.path, f"damaged '{METADATA_NAME}' metadata record "
                                        f"({type(e).__name__}: {e})") from None

    def __len__(self) -> int:
        return self.info.num_frames

    def gt_poses(self) -> dict[int, np.ndarray]:
        """Frame index -> ground-truth 4x4 camera-to-world pose of the frames that carry one
        (only the pose topic is read)."""
        f, reader = self._open()
        try:
            return {m.sequence: pose_matrix(d.pose.position, d.pose.orientation)
                    for _, _, m, d in reader.iter_decoded_messages(topics=[TOPIC_POSE_GT])}
        except McapError as e:
            raise InputError(self.path, f"corrupt MCAP ({e})") from None
        finally:
            f.close()

    def __iter__(self) -> Iterator[ScanFrame]:
        return self.iter_frames(0)

    def iter_frames(self, start: int = 0) -> Iterator[ScanFrame]:
        """Frames with index >= ``start``, in order; earlier frames are skipped undecoded."""
        f, reader = self._open()
        factory = DecoderFactory()
        decoders: dict = {}
        try:
            parts: dict = {}
            current = None
            for schema, channel, message in reader.iter_messages(topics=list(FRAME_TOPICS),
                                                                 log_time_order=True):
                if message.sequence < start:
                    continue
                if current is not None and message.sequence != current:
                    yield self._frame(current, parts)
                    parts = {}
                current = message.sequence
                if schema.id not in decoders:
                    decoders[schema.id] = factory.decoder_for(channel.message_encoding, schema)
                parts[channel.topic] = (message.log_time, decoders[schema.id](message.data))
            if current is not None:
                yield self._frame(current, parts)
        except McapError as e:
            raise InputError(self.path, f"corrupt MCAP ({e})") from None
        finally:
            f.close()

    def _frame(self, index: int, parts: dict) -> ScanFrame:
        if TOPIC_COLOR not in parts or TOPIC_DEPTH not in parts:
            raise InputError(self.path, f"frame {index} lacks colour or depth")
        log_time, depth_msg = parts[TOPIC_DEPTH]
        if getattr(depth_msg, "encoding", None) not in DEPTH_ENCODINGS:
            raise InputError(self.path, f"frame {index}: depth encoding "
                                        f"'{getattr(depth_msg, 'encoding', '?')}', expected "
                                        f"one of {', '.join(DEPTH_ENCODINGS)}")
        try:
            depth_raw = decode_raw_image(depth_msg)
            rgb = decode_color(parts[TOPIC_COLOR][1])
        except ValueError as e:
            raise InputError(self.path, f"frame {index}: {e}") from None
        valid = ~np.isin(depth_raw, self.info.depth_invalid)
        depth = np.where(valid, depth_raw.astype(np.float32) / self.info.depth_scale, 0.0)
        pose = None
        if TOPIC_POSE_GT in parts:
            p = parts[TOPIC_POSE_GT][1].pose
            pose = pose_matrix(p.position, p.orientation)
        return ScanFrame(index=index, timestamp=log_time / 1e9,
                         rgb=rgb,
                         depth=depth.astype(np.float32), depth_raw=depth_raw, pose_gt=pose)


def decode_raw_image(msg) -> np.ndarray:
    """foxglove.RawImage -> (H,W,3) uint8 for rgb8, (H,W) uint16 for 16UC1."""
    if msg.encoding == "rgb8":
        arr = np.frombuffer(msg.data, np.uint8).reshape(msg.height, msg.step)
        return arr[:, : msg.width * 3].reshape(msg.height, msg.width, 3)
    if msg.encoding in DEPTH_ENCODINGS:
        arr = np.frombuffer(msg.data, "<u2").reshape(msg.height, msg.step // 2)
        return arr[:, : msg.width].astype(np.uint16)
    raise ValueError(f"unsupported RawImage encoding {msg.encoding!r}")


def decode_color(msg) -> np.ndarray:
    """RawImage (rgb8) or CompressedImage (jpeg/png) -> (H,W,3) uint8 RGB."""
    if hasattr(msg, "encoding"):
        return decode_raw_image(msg)
    bgr = cv2.imdecode(np.frombuffer(msg.data, np.uint8), cv2.IMREAD_COLOR)
    if bgr is None:
        raise ValueError("cannot decode compressed colour image")
    return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)


class DepthStream:
    """``i -> (H, W)`` float32 metres (0 = invalid) of frame ``i`` of a scan, read forward.

    Calls must come with increasing ``i`` (as :func:`spslam.meshing.cull_mesh` makes them); frames
    in between are skipped, so only one frame is in memory at a time."""

    def __init__(self, reader: ScanReader):
        self._frames = reader.iter_frames(0)
        self._path = reader.path

    def __call__(self, i: int) -> np.ndarray:
        for frame in self._frames:
            if frame.index == i:
                return frame.depth
            if frame.index > i:
                break
        raise InputError(self._path, f"frame {i} missing or requested out of order")
