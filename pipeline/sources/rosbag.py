"""ROS 2 bag reader (sqlite3 or MCAP storage): ``sensor_msgs/msg/Image`` or ``CompressedImage`` +
``CameraInfo`` topics, for example a RealSense recording. Read through ``rosbags``.

- Accepts a bag directory (``metadata.yaml`` + ``.db3``/``.mcap``) or a single ``.mcap`` file that
  holds ROS 2 ``sensor_msgs/msg/Image`` or ``CompressedImage`` channels (an MCAP with Foxglove
  schemas is not a bag).
- Topics: colour is an Image with encoding rgb8/bgr8/rgba8/bgra8 or a CompressedImage JPEG/PNG;
  depth an Image 16UC1/mono16 (millimetres) or 32FC1 (metres, converted to uint16 millimetres;
  non-finite, non-positive or over 65.535 m -> 0), or a ``compressedDepth`` CompressedImage
  (:mod:`pipeline.sources.ros_images`). Where several fit, a topic naming ``color`` (colour) or
  ``aligned`` then ``depth`` (depth) is preferred, a raw Image before a CompressedImage;
  ``color_topic`` / ``depth_topic`` / ``info_topic`` (config ``ingest.*_topic``) choose instead,
  and a chosen topic that is not in the bag is an error listing the bag's topics. Depth scale is 1000.
- Frames: each depth is associated one-to-one with the nearest colour header stamp within
  ``max_time_diff``; a frame's timestamp is the colour stamp (seconds). Poses are None.
- Intrinsics: ``k`` of the CameraInfo next to the colour topic (same namespace, or its parent's
  for a ``.../compressed`` topic), else next to the depth topic, else the only CameraInfo topic.
  Colour, depth and CameraInfo must agree in size.
- Distortion: a CameraInfo with non-zero ``d`` is never ignored. Colour and depth (assumed
  registered to the colour camera, as the shared size implies) are undistorted to the same K
  (:mod:`pipeline.sources.undistort`: colour bilinear, depth nearest neighbour); an unsupported
  model is an error. ``extra`` records the CameraInfo topic, the model, the coefficients and
  whether the images were undistorted.
- Frames carry ``color_array`` (HxWx3 uint8 RGB) and ``depth_array`` (HxW uint16), and
  ``color_jpeg`` for a JPEG CompressedImage left undistorted (the scan keeps those bytes); they
  are decoded while streaming, so ``frames()`` re-reads the bag each time it is called.
"""

from __future__ import annotations

from contextlib import contextmanager
from pathlib import Path, PurePosixPath
from typing import Iterator

import numpy as np

from pipeline.errors import InputError
from pipeline.sources import common, ros_images
from pipeline.sources.base import Intrinsics, SourceFrame, SourceSequence
from pipeline.sources.undistort import Undistorter, is_distorted, undistorter

CAMERA_INFO = "sensor_msgs/msg/CameraInfo"
ENCODINGS = {"colour": tuple(ros_images.COLOR_ENCODINGS), "depth": tuple(ros_images.DEPTH_ENCODINGS)}
DEPTH_SCALE = 1000.0
image_array = ros_images.image_array


def _mcap_has_ros_images(path: Path) -> bool:
    from mcap.reader import make_reader

    try:
        with path.open("rb") as stream:
            reader = make_reader(stream)
            summary = reader.get_summary()
            if summary is not None:
                return any(s.name in ros_images.IMAGE_TYPES for s in summary.schemas.values())
            return any(schema is not None and schema.name in ros_images.IMAGE_TYPES
                       for schema, _, _ in reader.iter_messages())
    except Exception:  # noqa: BLE001 - any unreadable file is simply "not a bag"
        return False


def looks_like(path: Path) -> bool:
    """A bag directory with a rosbag2 ``metadata.yaml``, or a ROS 2 ``.mcap`` with Image channels."""
    if path.is_dir():
        meta = path / "metadata.yaml"
        try:
            return meta.is_file() and "rosbag2_bagfile_information" in meta.read_text(errors="replace")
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
    except Exception as exc:  # noqa: BLE001 - rosbags raises several unrelated types
        raise InputError(bag, f"cannot read bag ({exc})") from None
    try:
        yield reader
    finally:
        reader.close()


def _messages(reader, bag: Path, connections) -> Iterator[tuple[object, object]]:
    """(connection, deserialised message) in log order; decode errors -> InputError."""
    try:
        for conn, _, raw in reader.messages(connections=connections):
            yield conn, reader.deserialize(raw, conn.msgtype)
    except InputError:
        raise
    except Exception as exc:  # noqa: BLE001
        raise InputError(bag, f"cannot read bag message ({exc})") from None


def _first(reader, bag: Path, conn) -> object:
    """The first message on ``conn``, or None."""
    gen = _messages(reader, bag, [conn])
    try:
        item = next(gen, None)
    finally:
        gen.close()
    return None if item is None else item[1]


def _topic_list(reader) -> str:
    return ", ".join(f"{c.topic} [{c.msgtype}]" for c in sorted(reader.connections, key=lambda c: c.topic))


def _wanted(reader, bag: Path, wanted: str, kind: str, types: tuple[str, ...]) -> None:
    """InputError unless topic ``wanted`` is in the bag with one of ``types``."""
    found = {c.topic: c.msgtype for c in reader.connections}
    if wanted not in found:
        raise InputError(bag, f"{kind} topic {wanted!r} is not in the bag (topics: {_topic_list(reader)})")
    if found[wanted] not in types:
        raise InputError(bag, f"{kind} topic {wanted!r} is a {found[wanted]} topic, not {' or '.join(types)}")


def _pick(reader, bag: Path, images: dict[str, object], firsts: dict[str, object], wanted: str | None,
          kind: str, prefer: tuple[str, ...]) -> str:
    """Choose the colour or depth topic among the image topics (see the module docstring)."""
    roles = {t: None if m is None else ros_images.role(images[t].msgtype, m) for t, m in firsts.items()}
    if wanted:
        _wanted(reader, bag, wanted, kind, ros_images.IMAGE_TYPES)
        if roles[wanted] != kind:
            got = "no messages" if firsts[wanted] is None else repr(ros_images.label(images[wanted].msgtype, firsts[wanted]))
            raise InputError(bag, f"{kind} topic {wanted!r} has unsupported encoding for {kind}: {got}")
        return wanted
    # raw Image before CompressedImage (lossless), then by name
    fits = sorted((t for t in images if roles[t] == kind), key=lambda t: (images[t].msgtype != ros_images.IMAGE, t))
    if not fits:
        raise InputError(bag, f"no {kind} image topic (Image {', '.join(ENCODINGS[kind])}, or CompressedImage "
                              f"{'jpeg/png' if kind == 'colour' else 'compressedDepth'}) in the bag "
                              f"(topics: {_topic_list(reader)})")
    for word in prefer:
        named = [t for t in fits if word in t]
        if named:
            return named[0]
    return fits[0]


def _camera_info(reader, bag: Path, infos: dict[str, object], topics: tuple[str, str], wanted: str | None) -> str:
    """The CameraInfo topic: ``wanted``, else the one next to the colour (then depth) topic, else the
    only one. A compressed topic's namespace is its image topic's (``.../image_raw/compressed``)."""
    if wanted:
        _wanted(reader, bag, wanted, "CameraInfo", (CAMERA_INFO,))
        return wanted
    parents = []
    for t in topics:
        parent = PurePosixPath(t).parent
        parents += [str(parent), str(parent.parent)]
    chosen = next((t for p in parents for t in sorted(infos) if str(PurePosixPath(t).parent) == p), None)
    if chosen is None and len(infos) == 1:
        chosen = next(iter(infos))
    if chosen is None:
        raise InputError(bag, f"missing intrinsics: no CameraInfo topic for {topics[0]} (has: {sorted(infos)}; "
                              "choose one with ingest.info_topic)")
    return chosen


def _intrinsics(reader, bag: Path, infos: dict[str, object], topics: tuple[str, str], size: tuple[int, int],
                wanted: str | None) -> tuple[Intrinsics, Undistorter | None, dict]:
    """Intrinsics from the CameraInfo (see :func:`_camera_info`); ``size`` is (w, h). With non-zero
    distortion, the undistortion maps too (the images are undistorted to the same K)."""
    chosen = _camera_info(reader, bag, infos, topics, wanted)
    msg = _first(reader, bag, infos[chosen])
    where = f"{bag} (topic {chosen})"
    if msg is None:
        raise InputError(where, "missing intrinsics: CameraInfo topic has no messages")
    w, h = (int(msg.width), int(msg.height)) if msg.width and msg.height else size
    if (w, h) != size:
        raise InputError(where, f"CameraInfo size {w}x{h} differs from the image size {size[0]}x{size[1]}")
    K = np.asarray(msg.k, dtype=np.float64).reshape(3, 3)
    intr = common.intrinsics_from_k(Path(where), K, w, h)
    record = {"info_topic": chosen, "distortion_model": str(msg.distortion_model),
              "distortion": [float(x) for x in np.asarray(msg.d, dtype=np.float64).reshape(-1)]}
    if not is_distorted(msg.d):
        return intr, None, {**record, "undistorted": False}
    undo = undistorter(str(msg.distortion_model), msg.d, K, size, where)
    return intr, undo, {**record, "undistorted": True, "undistortion": "colour bilinear, depth nearest "
                        "neighbour, to the same K (intrinsics unchanged, distortion now zero)"}


def _scan(reader, bag: Path, color_topic: str | None, depth_topic: str | None, info_topic: str | None):
    """Choose topics and read intrinsics and the header stamps of every colour and depth image."""
    images = {c.topic: c for c in reader.connections if c.msgtype in ros_images.IMAGE_TYPES}
    infos = {c.topic: c for c in reader.connections if c.msgtype == CAMERA_INFO}
    firsts = {t: _first(reader, bag, c) for t, c in images.items()}
    ctopic = _pick(reader, bag, images, firsts, color_topic, "colour", ("color",))
    dtopic = _pick(reader, bag, images, firsts, depth_topic, "depth", ("aligned", "depth"))
    csize, dsize = (ros_images.size(images[t].msgtype, firsts[t], f"{bag} (topic {t})") for t in (ctopic, dtopic))
    if csize != dsize:
        raise InputError(bag, f"colour topic {ctopic} is {csize[0]}x{csize[1]} but depth topic {dtopic} is "
                              f"{dsize[0]}x{dsize[1]}; pick a depth topic aligned to colour (ingest.depth_topic)")
    intr, undo, record = _intrinsics(reader, bag, infos, (ctopic, dtopic), dsize, info_topic)
    stamps: dict[str, list[float]] = {ctopic: [], dtopic: []}
    for conn, msg in _messages(reader, bag, [images[ctopic], images[dtopic]]):
        stamps[conn.topic].append(msg.header.stamp.sec + msg.header.stamp.nanosec * 1e-9)
    return (ctopic, dtopic), intr, undo, record, stamps[ctopic], stamps[dtopic]


def _decoded(conn, msg, bag: Path, colour: bool, undo: Undistorter | None) -> tuple[np.ndarray, bytes | None]:
    """The decoded (and undistorted) image, and its JPEG bytes when the pixels are theirs."""
    img = ros_images.decode(conn.msgtype, msg, f"{bag} (topic {conn.topic})")
    if undo is None:
        return img, ros_images.jpeg_bytes(conn.msgtype, msg)
    return (undo.color(img) if colour else undo.depth(img)), None


def _stream(bag: Path, topics: tuple[str, str], pairs: list[tuple[int, int]], times: list[float],
            undo: Undistorter | None) -> Iterator[SourceFrame]:
    """Frames in pair order, decoding each image once and buffering only unmatched ones."""
    slot = {(topics[0], c): k for k, (_, c) in enumerate(pairs)}
    slot.update({(topics[1], d): k for k, (d, _) in enumerate(pairs)})
    with _open_reader(bag) as reader:
        conns = [c for t in topics for c in reader.connections
                 if c.topic == t and c.msgtype in ros_images.IMAGE_TYPES]
        counts = {t: 0 for t in topics}
        pending: dict[int, dict[str, tuple[np.ndarray, bytes | None]]] = {}
        next_k = 0
        for conn, msg in _messages(reader, bag, conns):
            key = (conn.topic, counts[conn.topic])
            counts[conn.topic] += 1
            if key in slot:
                pending.setdefault(slot[key], {})[conn.topic] = _decoded(conn, msg, bag, conn.topic == topics[0], undo)
            while len(pending.get(next_k, {})) == 2:
                arrays = pending.pop(next_k)
                (rgb, jpeg), (depth, _) = arrays[topics[0]], arrays[topics[1]]
                yield SourceFrame(index=next_k, timestamp=times[next_k], color_array=rgb, depth_array=depth,
                                  color_jpeg=jpeg)
                next_k += 1


def open(path: Path, max_time_diff: float = 0.02, color_topic: str | None = None,  # noqa: A001
         depth_topic: str | None = None, info_topic: str | None = None) -> SourceSequence:
    """Open a ROS 2 bag directory or ROS 2 ``.mcap`` file (see the module docstring)."""
    bag = Path(path)
    if not bag.exists():
        raise InputError(bag, "missing bag")
    if not looks_like(bag):
        raise InputError(bag, "not a ROS 2 bag (no rosbag2 metadata.yaml, or an .mcap without sensor_msgs "
                              "Image or CompressedImage)")
    with _open_reader(bag) as reader:
        topics, intr, undo, record, color_t, depth_t = _scan(reader, bag, color_topic, depth_topic, info_topic)
    if not color_t or not depth_t:
        raise InputError(bag, "empty sequence: no colour or no depth images")
    pairs = sorted(common.associate(depth_t, color_t, max_time_diff), key=lambda p: color_t[p[1]])
    if not pairs:
        raise InputError(bag, f"no depth stamp on {topics[1]} within {max_time_diff} s of any colour stamp on "
                              f"{topics[0]}")
    times = [color_t[c] for _, c in pairs]
    files = sorted(p for p in bag.iterdir() if p.is_file()) if bag.is_dir() else [bag]
    extra = {"color_topic": topics[0], "depth_topic": topics[1], **record, "timestamps": "colour header stamps",
             "pose_convention": "no poses"}
    return SourceSequence(format="rosbag", root=bag, intrinsics=intr, depth_scale=DEPTH_SCALE,
                          frames=lambda: _stream(bag, topics, pairs, times, undo), num_frames=len(pairs),
                          files=files, extra=extra)
