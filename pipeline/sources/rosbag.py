"""ROS 2 bag reader (sqlite3 or MCAP storage): ``sensor_msgs/msg/Image`` + ``CameraInfo`` topics,
for example a RealSense recording. Read through ``rosbags``.

- Accepts a bag directory (``metadata.yaml`` + ``.db3``/``.mcap``) or a single ``.mcap`` file that
  holds ROS 2 ``sensor_msgs/msg/Image`` channels (an MCAP with Foxglove schemas is not a bag).
- Topics: the colour topic has encoding rgb8/bgr8/rgba8/bgra8, the depth topic 16UC1/mono16
  (millimetres) or 32FC1 (metres, converted to uint16 millimetres; non-finite, non-positive or
  over 65.535 m -> 0). Where several fit, a topic naming ``color`` (colour) or ``aligned`` then
  ``depth`` (depth) is preferred; ``color_topic`` / ``depth_topic`` override. Depth scale is 1000.
- Frames: each depth is associated one-to-one with the nearest colour header stamp within
  ``max_time_diff``; a frame's timestamp is the colour stamp (seconds). Poses are None.
- Intrinsics: ``k`` of the CameraInfo next to the colour topic (same namespace), else next to
  the depth topic, else the only CameraInfo topic. Colour, depth and CameraInfo must agree in size.
- Frames carry ``color_array`` (HxWx3 uint8 RGB) and ``depth_array`` (HxW uint16); they are
  decoded while streaming, so ``frames()`` re-reads the bag each time it is called.
"""

from __future__ import annotations

from contextlib import contextmanager
from pathlib import Path, PurePosixPath
from typing import Any, Generator, Iterator

import numpy as np

from pipeline.errors import InputError
from pipeline.sources import common
from pipeline.sources.base import Intrinsics, SourceFrame, SourceSequence
from spslam.traj_metrics import associate

IMAGE = "sensor_msgs/msg/Image"
CAMERA_INFO = "sensor_msgs/msg/CameraInfo"
COLOR_ENCODINGS = {"rgb8": (3, False), "bgr8": (3, True), "rgba8": (4, False), "bgra8": (4, True)}
DEPTH_ENCODINGS = {"16UC1": "u2", "mono16": "u2", "32FC1": "f4"}
DEPTH_SCALE = 1000.0


def _mcap_has_ros_images(path: Path) -> bool:
    from mcap.reader import make_reader

    try:
        with path.open("rb") as stream:
            reader = make_reader(stream)
            summary = reader.get_summary()
            if summary is not None:
                return any(s.name == IMAGE for s in summary.schemas.values())
            return any(
                schema is not None and schema.name == IMAGE
                for schema, _, _ in reader.iter_messages()
            )
    except Exception:  # any unreadable file is simply "not a bag"
        return False


def looks_like(path: Path) -> bool:
    """A bag directory with a rosbag2 ``metadata.yaml``, or a ROS 2 ``.mcap`` with Image
    channels."""
    if path.is_dir():
        meta = path / "metadata.yaml"
        try:
            return meta.is_file() and "rosbag2_bagfile_information" in meta.read_text(
                errors="replace"
            )
        except OSError:
            return False
    return path.is_file() and path.suffix == ".mcap" and _mcap_has_ros_images(path)


@contextmanager
def _open_reader(bag: Path):
    """An open ``AnyReader``; its errors become InputError naming the bag."""
    from rosbags.highlevel import AnyReader
    from rosbags.typesys import Stores, get_typestore

    try:
        reader = AnyReader([bag], default_typestore=get_typestore(Stores.ROS2_HUMBLE))
        reader.open()
    except Exception as exc:  # rosbags raises several unrelated types
        raise InputError(bag, f"cannot read bag ({exc})") from None
    try:
        yield reader
    finally:
        reader.close()


def _messages(reader, bag: Path, connections) -> Generator[tuple[Any, Any], None, None]:
    """(connection, deserialised message) in log order; decode errors -> InputError."""
    try:
        for conn, _, raw in reader.messages(connections=connections):
            yield conn, reader.deserialize(raw, conn.msgtype)
    except InputError:
        raise
    except Exception as exc:
        raise InputError(bag, f"cannot read bag message ({exc})") from None


def _first(reader, bag: Path, conn) -> Any:
    """The first message on ``conn``, or None."""
    gen = _messages(reader, bag, [conn])
    try:
        item = next(gen, None)
    finally:
        gen.close()
    return None if item is None else item[1]


def image_array(msg, where: str) -> np.ndarray:
    """A sensor_msgs/Image -> HxWx3 uint8 RGB (colour) or HxW uint16 millimetres (depth)."""
    enc, h, w = msg.encoding, int(msg.height), int(msg.width)
    if enc in COLOR_ENCODINGS:
        channels, dtype = COLOR_ENCODINGS[enc][0], np.dtype("u1")
    elif enc in DEPTH_ENCODINGS:
        channels, dtype = (
            1,
            np.dtype(DEPTH_ENCODINGS[enc]).newbyteorder(">" if msg.is_bigendian else "<"),
        )
    else:
        raise InputError(where, f"unsupported image encoding {enc!r}")
    row = w * channels * dtype.itemsize
    data = np.asarray(msg.data, dtype=np.uint8)
    if h == 0 or w == 0 or msg.step < row or data.size < msg.step * h:
        raise InputError(where, f"image data too short for {w}x{h} {enc}")
    img = (
        np.ascontiguousarray(data[: msg.step * h].reshape(h, msg.step)[:, :row])
        .view(dtype)
        .reshape(h, w, channels)
    )
    if enc in COLOR_ENCODINGS:
        img = img[:, :, :3]
        return np.ascontiguousarray(img[:, :, ::-1] if COLOR_ENCODINGS[enc][1] else img)
    depth = img[:, :, 0].astype(dtype.newbyteorder("="))
    if enc == "32FC1":
        mm = np.where(np.isfinite(depth) & (depth > 0), np.round(depth * 1000.0), 0.0)
        depth = np.where(mm <= 65535, mm, 0)
    return depth.astype(np.uint16)


def _pick(
    conns: dict[str, object],
    encodings: dict,
    wanted: str | None,
    kind: str,
    prefer: tuple[str, ...],
    encoding_of: dict[str, str],
    bag: Path,
) -> str:
    """Choose the colour or depth topic among Image topics (see the module docstring)."""
    if wanted is not None:
        if wanted not in conns:
            raise InputError(
                bag,
                f"{kind} topic {wanted!r} is not an Image topic of the bag (has: {sorted(conns)})",
            )
        if encoding_of[wanted] not in encodings:
            raise InputError(
                bag, f"{kind} topic {wanted!r} has unsupported encoding {encoding_of[wanted]!r}"
            )
        return wanted
    fits = sorted(t for t in conns if encoding_of[t] in encodings)
    if not fits:
        raise InputError(
            bag, f"no {kind} Image topic (encodings {', '.join(encodings)}) in the bag"
        )
    for word in prefer:
        named = [t for t in fits if word in t]
        if named:
            return named[0]
    return fits[0]


def _intrinsics(
    reader, bag: Path, infos: dict[str, Any], topics: tuple[str, str], size: tuple[int, int]
) -> Intrinsics:
    """Intrinsics from the CameraInfo next to the colour (else depth) topic; ``size`` is (w, h)."""
    parents = [str(PurePosixPath(t).parent) for t in topics]
    chosen = next(
        (t for p in parents for t in sorted(infos) if str(PurePosixPath(t).parent) == p), None
    )
    if chosen is None and len(infos) == 1:
        chosen = next(iter(infos))
    if chosen is None:
        raise InputError(
            bag, f"missing intrinsics: no CameraInfo topic for {topics[0]} (has: {sorted(infos)})"
        )
    msg = _first(reader, bag, infos[chosen])
    where = f"{bag} (topic {chosen})"
    if msg is None:
        raise InputError(where, "missing intrinsics: CameraInfo topic has no messages")
    w, h = (int(msg.width), int(msg.height)) if msg.width and msg.height else size
    if (w, h) != size:
        raise InputError(
            where, f"CameraInfo size {w}x{h} differs from the image size {size[0]}x{size[1]}"
        )
    return common.intrinsics_from_k(
        Path(where), np.asarray(msg.k, dtype=np.float64).reshape(3, 3), w, h
    )


def _scan(reader, bag: Path, color_topic: str | None, depth_topic: str | None):
    """Choose topics and read intrinsics and the header stamps of every colour and depth image."""
    images = {c.topic: c for c in reader.connections if c.msgtype == IMAGE}
    infos = {c.topic: c for c in reader.connections if c.msgtype == CAMERA_INFO}
    firsts = {t: _first(reader, bag, c) for t, c in images.items()}
    encoding_of = {t: (m.encoding if m is not None else "") for t, m in firsts.items()}
    ctopic = _pick(images, COLOR_ENCODINGS, color_topic, "colour", ("color",), encoding_of, bag)
    dtopic = _pick(
        images, DEPTH_ENCODINGS, depth_topic, "depth", ("aligned", "depth"), encoding_of, bag
    )
    csize = (int(firsts[ctopic].width), int(firsts[ctopic].height))
    dsize = (int(firsts[dtopic].width), int(firsts[dtopic].height))
    if csize != dsize:
        raise InputError(
            bag,
            f"colour topic {ctopic} is {csize[0]}x{csize[1]} but depth topic {dtopic} is "
            f"{dsize[0]}x{dsize[1]}; pick a depth topic aligned to colour (depth_topic=...)",
        )
    intr = _intrinsics(reader, bag, infos, (ctopic, dtopic), dsize)
    stamps: dict[str, list[float]] = {ctopic: [], dtopic: []}
    for conn, msg in _messages(reader, bag, [images[ctopic], images[dtopic]]):
        stamps[conn.topic].append(msg.header.stamp.sec + msg.header.stamp.nanosec * 1e-9)
    return ctopic, dtopic, intr, stamps[ctopic], stamps[dtopic]


def _stream(
    bag: Path, topics: tuple[str, str], pairs: list[tuple[int, int]], times: list[float]
) -> Iterator[SourceFrame]:
    """Frames in pair order, decoding each image once and buffering only unmatched ones."""
    slot = {(topics[0], c): k for k, (_, c) in enumerate(pairs)}
    slot.update({(topics[1], d): k for k, (d, _) in enumerate(pairs)})
    with _open_reader(bag) as reader:
        conns = [
            c for t in topics for c in reader.connections if c.topic == t and c.msgtype == IMAGE
        ]
        counts = {t: 0 for t in topics}
        pending: dict[int, dict[str, np.ndarray]] = {}
        next_k = 0
        for conn, msg in _messages(reader, bag, conns):
            key = (conn.topic, counts[conn.topic])
            counts[conn.topic] += 1
            if key in slot:
                pending.setdefault(slot[key], {})[conn.topic] = image_array(
                    msg, f"{bag} (topic {conn.topic})"
                )
            while len(pending.get(next_k, {})) == 2:
                arrays = pending.pop(next_k)
                yield SourceFrame(
                    index=next_k,
                    timestamp=times[next_k],
                    color_array=arrays[topics[0]],
                    depth_array=arrays[topics[1]],
                )
                next_k += 1


def open(
    path: Path,
    max_time_diff: float = 0.02,
    color_topic: str | None = None,
    depth_topic: str | None = None,
) -> SourceSequence:
    """Open a ROS 2 bag directory or ROS 2 ``.mcap`` file (see the module docstring)."""
    bag = Path(path)
    if not bag.exists():
        raise InputError(bag, "missing bag")
    if not looks_like(bag):
        raise InputError(
            bag,
            "not a ROS 2 bag (no rosbag2 metadata.yaml, or an .mcap without sensor_msgs/msg/Image)",
        )
    with _open_reader(bag) as reader:
        ctopic, dtopic, intr, color_t, depth_t = _scan(reader, bag, color_topic, depth_topic)
    if not color_t or not depth_t:
        raise InputError(bag, "empty sequence: no colour or no depth images")
    d_idx, c_idx = associate(depth_t, color_t, max_time_diff)  # in colour time order
    pairs = list(zip(d_idx.tolist(), c_idx.tolist(), strict=True))
    if not pairs:
        raise InputError(
            bag,
            f"no depth stamp on {dtopic} within {max_time_diff} s of any colour stamp on {ctopic}",
        )
    times = [color_t[c] for _, c in pairs]
    files = sorted(p for p in bag.iterdir() if p.is_file()) if bag.is_dir() else [bag]
    extra = {
        "color_topic": ctopic,
        "depth_topic": dtopic,
        "timestamps": "colour header stamps",
        "pose_convention": "no poses",
    }
    return SourceSequence(
        format="rosbag",
        root=bag,
        intrinsics=intr,
        depth_scale=DEPTH_SCALE,
        frames=lambda: _stream(bag, (ctopic, dtopic), pairs, times),
        num_frames=len(pairs),
        files=files,
        extra=extra,
    )
