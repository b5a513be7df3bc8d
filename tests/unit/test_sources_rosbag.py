"""Unit tests of the ROS 2 bag reader. Tiny bags (16x12 images) are written with rosbags' Writer."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pytest
from rosbags.rosbag2 import StoragePlugin, Writer
from rosbags.typesys import Stores, get_typestore

from pipeline.errors import InputError
from pipeline.sources import detect_format, open_source, rosbag
from pipeline.sources.base import Intrinsics
from pipeline.sources.images import read_color, read_depth

W, H = 16, 12
TS = get_typestore(Stores.ROS2_HUMBLE)
Image = TS.types["sensor_msgs/msg/Image"]
CameraInfo = TS.types["sensor_msgs/msg/CameraInfo"]
Header = TS.types["std_msgs/msg/Header"]
Time = TS.types["builtin_interfaces/msg/Time"]
ROI = TS.types["sensor_msgs/msg/RegionOfInterest"]


def header(t: float) -> Any:
    return Header(stamp=Time(sec=int(t), nanosec=int(round((t % 1) * 1e9))), frame_id="camera")


def image_msg(t: float, array: np.ndarray, encoding: str) -> Any:
    h, w = array.shape[:2]
    data = np.ascontiguousarray(array).view(np.uint8).reshape(-1)
    return Image(header=header(t), height=h, width=w, encoding=encoding, is_bigendian=0,
                 step=data.size // h, data=data)


def info_msg(t: float) -> Any:
    k = np.array([10.0, 0, 7.5, 0, 11.0, 5.5, 0, 0, 1])
    return CameraInfo(
        header=header(t),
        height=H,
        width=W,
        distortion_model="plumb_bob",
        d=np.zeros(5),
        k=k,
        r=np.eye(3).ravel(),
        p=np.zeros(12),
        binning_x=0,
        binning_y=0,
        roi=ROI(x_offset=0, y_offset=0, height=0, width=0, do_rectify=False),
    )


def frames_data(n: int = 3):
    rng = np.random.default_rng(0)
    colours = [rng.integers(0, 256, (H, W, 3), dtype=np.uint8) for _ in range(n)]
    depths = [rng.integers(1, 60000, (H, W), dtype=np.uint16) for _ in range(n)]
    return colours, depths


def write_bag(
    path: Path,
    storage=StoragePlugin.MCAP,
    color_enc="rgb8",
    depth_enc="16UC1",
    depth_offset=0.005,
    info=True,
    n=3,
    crop_depth=False,
) -> tuple[list, list]:
    """A bag with /camera/color/image_raw, /camera/depth/image_rect_raw and CameraInfo at 30 Hz."""
    colours, depths = frames_data(n)
    with Writer(path, version=9, storage_plugin=storage) as writer:
        conns = {
            "c": writer.add_connection("/camera/color/image_raw", Image.__msgtype__, typestore=TS),
            "d": writer.add_connection(
                "/camera/depth/image_rect_raw", Image.__msgtype__, typestore=TS
            ),
        }
        if info:
            conns["i"] = writer.add_connection(
                "/camera/color/camera_info", CameraInfo.__msgtype__, typestore=TS
            )
        for k in range(n):
            t = 100.0 + k / 30
            c = colours[k][:, :, ::-1] if color_enc == "bgr8" else colours[k]
            if color_enc == "rgba8":
                c = np.concatenate([c, np.full((H, W, 1), 255, np.uint8)], axis=2)
            d = depths[k].astype(np.float32) / 1000 if depth_enc == "32FC1" else depths[k]
            d = np.ascontiguousarray(d[:, :-2]) if crop_depth else d
            msgs = [
                ("c", image_msg(t, c, color_enc)),
                ("d", image_msg(t + depth_offset, d, depth_enc)),
            ]
            if info:
                msgs.append(("i", info_msg(t)))
            for key, msg in msgs:
                writer.write(
                    conns[key], int((t + 0.001) * 1e9), TS.serialize_cdr(msg, msg.__msgtype__)
                )
    return colours, depths


@pytest.mark.parametrize("storage", [StoragePlugin.MCAP, StoragePlugin.SQLITE3])
def test_bag_directory(tmp_path, storage):
    bag = tmp_path / "rec"
    colours, depths = write_bag(bag, storage)
    assert detect_format(bag) == "rosbag"
    seq = open_source(bag)
    assert seq.format == "rosbag" and seq.num_frames == 3 and seq.depth_scale == 1000.0
    assert seq.intrinsics == Intrinsics(10.0, 11.0, 7.5, 5.5, W, H)
    assert seq.extra["color_topic"] == "/camera/color/image_raw"
    assert bag / "metadata.yaml" in seq.files
    frames = list(seq.frames())
    assert [f.timestamp for f in frames] == pytest.approx([100.0, 100 + 1 / 30, 100 + 2 / 30])
    for k, f in enumerate(frames):
        assert f.index == k and f.pose is None and f.color_path is None
        rgb, data = read_color(f, seq)
        assert np.array_equal(rgb, colours[k]) and data is None
        assert np.array_equal(read_depth(f, seq), depths[k])
    assert len(list(seq.frames())) == 3


def test_single_mcap_file_bgr_and_float_depth(tmp_path):
    bag = tmp_path / "rec"
    colours, depths = write_bag(bag, color_enc="bgr8", depth_enc="32FC1")
    mcap_file = next(bag.glob("*.mcap"))
    assert rosbag.looks_like(mcap_file) and detect_format(mcap_file) == "rosbag"
    frames = list(open_source(mcap_file).frames())
    assert np.array_equal(frames[1].color_array, colours[1])
    assert np.abs(frames[1].depth_array.astype(int) - depths[1]).max() <= 1
    assert frames[1].depth_array.dtype == np.uint16


def test_float_depth_invalid_values_become_zero():
    d = np.array([[np.nan, -1.0, 0.0, 1.25, 70.0, np.inf]], dtype=np.float32)
    out = rosbag.image_array(image_msg(0.0, d, "32FC1"), "x")
    assert out.dtype == np.uint16 and out.tolist() == [[0, 0, 0, 1250, 0, 0]]
    rgba = np.arange(2 * 3 * 4, dtype=np.uint8).reshape(2, 3, 4)
    assert np.array_equal(rosbag.image_array(image_msg(0.0, rgba, "bgra8"), "x"), rgba[:, :, 2::-1])


def test_foxglove_mcap_is_not_a_rosbag(tmp_path):
    from mcap.writer import Writer as McapWriter

    path = tmp_path / "scan.mcap"
    with path.open("wb") as stream:
        writer = McapWriter(stream)
        writer.start()
        schema = writer.register_schema("foxglove.RawImage", "protobuf", b"")
        channel = writer.register_channel("/camera/image", "protobuf", schema)
        writer.add_message(channel, log_time=1, data=b"", publish_time=1)
        writer.finish()
    assert not rosbag.looks_like(path)
    with pytest.raises(InputError, match="no known dataset layout"):
        detect_format(path)
    with pytest.raises(InputError, match="not a ROS 2 bag"):
        open_source(path, fmt="rosbag")


def test_topic_override_and_unassociable(tmp_path):
    bag = tmp_path / "rec"
    write_bag(bag, depth_offset=0.015)
    assert open_source(bag, max_time_diff=0.02).num_frames == 3
    with pytest.raises(
        InputError, match="no depth stamp on /camera/depth/image_rect_raw within 0.01 s"
    ):
        open_source(bag, max_time_diff=0.01)
    with pytest.raises(
        InputError,
        match=r"colour topic '/nope' is not in the bag \(topics: "
        r"/camera/color/camera_info \[sensor_msgs/msg/CameraInfo\], "
        r"/camera/color/image_raw \[sensor_msgs/msg/Image\], ",
    ):
        open_source(bag, color_topic="/nope")
    with pytest.raises(InputError, match="unsupported encoding for colour: '16UC1'"):
        open_source(bag, color_topic="/camera/depth/image_rect_raw")
    with pytest.raises(InputError, match="is a sensor_msgs/msg/CameraInfo topic, not"):
        open_source(bag, depth_topic="/camera/color/camera_info")


def test_missing_camera_info_and_missing_bag(tmp_path):
    bag = tmp_path / "rec"
    write_bag(bag, info=False)
    with pytest.raises(InputError, match="missing intrinsics: no CameraInfo"):
        open_source(bag)
    with pytest.raises(InputError, match="missing bag"):
        open_source(tmp_path / "absent", fmt="rosbag")


def test_corrupt_bag_is_an_input_error(tmp_path):
    bag = tmp_path / "rec"
    write_bag(bag)
    mcap_file = next(bag.glob("*.mcap"))
    mcap_file.write_bytes(mcap_file.read_bytes()[:200])
    with pytest.raises(InputError, match="cannot read bag"):
        open_source(bag)


def test_colour_and_depth_sizes_must_agree(tmp_path):
    bag = tmp_path / "rec"
    write_bag(bag, crop_depth=True)
    with pytest.raises(
        InputError, match="is 16x12 but depth topic /camera/depth/image_rect_raw is 14x12"
    ):
        open_source(bag)


# --------------------------------------------------------------------------- CompressedImage

Compressed = TS.types["sensor_msgs/msg/CompressedImage"]
DEPTH_Z0, DEPTH_MAX = 100.0, 10.0  # compressed_depth_image_transport's default quantisation


def compressed_msg(t: float, fmt: str, payload: bytes) -> object:
    return Compressed(header=header(t), format=fmt, data=np.frombuffer(payload, dtype=np.uint8))


def compressed_depth_payload(depth, encoding: str) -> bytes:
    """What compressed_depth_image_transport's png codec writes: a 12-byte header (int32 format,
    float32 quantisation A, B) then the PNG of the depth (16UC1) or of the quantised inverse
    depth."""
    import struct

    if encoding == "16UC1":
        a = b = np.float32(0.0)
        img = depth
    else:
        a = np.float32(DEPTH_Z0 * (DEPTH_Z0 + 1.0))
        b = np.float32(1.0 - a / DEPTH_MAX)
        ok = (depth > 0) & (depth < DEPTH_MAX)  # NaN compares False, as in the C++ codec
        q = np.zeros(depth.shape, np.float32)
        q[ok] = a / depth[ok].astype(np.float32) + b
        img = q.astype(np.uint16)  # C++ float -> unsigned short truncates
    ok, png = cv2.imencode(".png", img)
    assert ok
    return struct.pack("<iff", 0, a, b) + png.tobytes()


def write_compressed_bag(path: Path, colour_fmt: str, depth_enc: str, n: int = 3):
    """/camera/color/image_raw/compressed + /camera/aligned_depth_to_color/image_raw/compressedDepth
    + /camera/color/camera_info, as image_transport names them."""
    colours, _ = frames_data(n)
    if "jpeg" in colour_fmt:  # JPEG keeps smooth pictures: one level per channel plus a ramp
        ramp = np.add.outer(np.arange(H), np.arange(W))[:, :, None]
        colours = [(np.array([200, 100, 30]) + ramp + 5 * k).astype(np.uint8) for k in range(n)]
    rng = np.random.default_rng(1)
    if depth_enc == "16UC1":
        depths = [rng.integers(0, 60000, (H, W), dtype=np.uint16) for _ in range(n)]
    else:
        depths = [rng.uniform(0.5, 3.0, (H, W)).astype(np.float32) for _ in range(n)]
        depths[0][0, :3] = [np.nan, 0.0, 12.0]  # no reading, no reading, beyond depth_max
    payloads = []
    with Writer(path, version=9, storage_plugin=StoragePlugin.MCAP) as writer:
        c = writer.add_connection(
            "/camera/color/image_raw/compressed", Compressed.__msgtype__, typestore=TS
        )
        d = writer.add_connection(
            "/camera/aligned_depth_to_color/image_raw/compressedDepth",
            Compressed.__msgtype__,
            typestore=TS,
        )
        i = writer.add_connection("/camera/color/camera_info", CameraInfo.__msgtype__, typestore=TS)
        for k in range(n):
            t = 100.0 + k / 30
            ext = ".jpg" if "jpeg" in colour_fmt else ".png"
            _, enc = cv2.imencode(ext, colours[k][:, :, ::-1])
            payloads.append(enc.tobytes())
            msgs = [
                (c, compressed_msg(t, colour_fmt, payloads[-1])),
                (
                    d,
                    compressed_msg(
                        t + 0.005,
                        f"{depth_enc}; compressedDepth png",
                        compressed_depth_payload(depths[k], depth_enc),
                    ),
                ),
                (i, info_msg(t)),
            ]
            for conn, msg in msgs:
                writer.write(conn, int((t + 0.001) * 1e9), TS.serialize_cdr(msg, msg.__msgtype__))
    return colours, depths, payloads


@pytest.mark.parametrize("colour_fmt", ["rgb8; png compressed bgr8", "png"])
def test_compressed_png_colour_and_16bit_compressed_depth_are_exact(tmp_path, colour_fmt):
    bag = tmp_path / "rec"
    colours, depths, _ = write_compressed_bag(bag, colour_fmt, "16UC1")
    seq = open_source(bag)
    assert seq.extra["color_topic"] == "/camera/color/image_raw/compressed"
    assert seq.extra["depth_topic"] == "/camera/aligned_depth_to_color/image_raw/compressedDepth"
    assert (
        seq.extra["info_topic"] == "/camera/color/camera_info" and seq.extra["undistorted"] is False
    )
    assert seq.intrinsics == Intrinsics(10.0, 11.0, 7.5, 5.5, W, H)
    frames = list(seq.frames())
    assert len(frames) == 3
    for k, f in enumerate(frames):
        assert np.array_equal(read_color(f, seq)[0], colours[k]) and read_color(f, seq)[1] is None
        assert np.array_equal(read_depth(f, seq), depths[k])


def test_compressed_jpeg_colour_and_float_compressed_depth(tmp_path):
    bag = tmp_path / "rec"
    colours, depths, payloads = write_compressed_bag(bag, "rgb8; jpeg compressed bgr8", "32FC1")
    frames = list(open_source(bag).frames())
    for k, f in enumerate(frames):
        # the JPEG's own pixels (decoded independently), in RGB order
        assert np.array_equal(
            f.color_array,
            cv2.imdecode(np.frombuffer(payloads[k], np.uint8), cv2.IMREAD_COLOR)[:, :, ::-1],
        )
        assert (
            np.abs(f.color_array.astype(int) - colours[k]).max() < 12
        )  # lossy, same picture, RGB order
        truth = depths[k].astype(np.float64)
        valid = np.isfinite(truth) & (truth > 0) & (truth < DEPTH_MAX)
        # inverse-depth quantisation: one step of q is z^2 / A metres
        step_mm = 1000.0 * truth[valid] ** 2 / (DEPTH_Z0 * (DEPTH_Z0 + 1.0))
        err = np.abs(f.depth_array[valid].astype(float) - 1000.0 * truth[valid])
        assert np.all(err <= step_mm + 1.0) and f.depth_array.dtype == np.uint16
        assert np.all(f.depth_array[~valid] == 0)
    assert frames[0].depth_array[0, :3].tolist() == [0, 0, 0]
    assert [f.color_jpeg for f in frames] == payloads  # kept as recorded


def test_jpeg_payload_is_kept_in_the_scan(tmp_path, capsys):
    from mcap.reader import make_reader

    from tests.helpers import run_cli

    bag = tmp_path / "rec"
    _, _, payloads = write_compressed_bag(bag, "rgb8; jpeg compressed bgr8", "16UC1")
    code, _, err = run_cli(capsys, "ingest", bag, tmp_path / "ws")
    assert code == 0, err
    with (tmp_path / "ws" / "ingest" / "scan.mcap").open("rb") as stream:
        colour = [
            (schema.name, msg.data)
            for schema, channel, msg in make_reader(stream).iter_messages()
            if channel.topic == "/camera/color"
        ]
    assert [name for name, _ in colour] == ["foxglove.CompressedImage"] * 3
    assert all(
        payload in data for payload, (_, data) in zip(payloads, colour, strict=True)
    )  # the bytes, not a re-encoding


def test_raw_image_preferred_and_compressed_topic_selectable(tmp_path):
    bag = tmp_path / "rec"
    colours, _ = frames_data(3)
    with Writer(bag, version=9, storage_plugin=StoragePlugin.MCAP) as writer:
        raw = writer.add_connection("/camera/color/image_raw", Image.__msgtype__, typestore=TS)
        comp = writer.add_connection(
            "/camera/color/image_raw/compressed", Compressed.__msgtype__, typestore=TS
        )
        dep = writer.add_connection("/camera/depth/image_rect_raw", Image.__msgtype__, typestore=TS)
        info = writer.add_connection(
            "/camera/color/camera_info", CameraInfo.__msgtype__, typestore=TS
        )
        for k in range(3):
            t = 100.0 + k / 30
            grey = np.full(
                (H, W, 3), 17 * k, np.uint8
            )  # the compressed topic shows another picture
            msgs = [
                (raw, image_msg(t, colours[k], "rgb8")),
                (comp, compressed_msg(t, "png", cv2.imencode(".png", grey)[1].tobytes())),
                (dep, image_msg(t, np.full((H, W), 1000, np.uint16), "16UC1")),
                (info, info_msg(t)),
            ]
            for conn, msg in msgs:
                writer.write(conn, int((t + 0.001) * 1e9), TS.serialize_cdr(msg, msg.__msgtype__))
    assert open_source(bag).extra["color_topic"] == "/camera/color/image_raw"
    seq = open_source(bag, color_topic="/camera/color/image_raw/compressed")
    assert [int(f.color_array[0, 0, 0]) for f in seq.frames()] == [0, 17, 34]


def test_compressed_depth_rvl_and_garbage_are_refused():
    msg = compressed_msg(0.0, "16UC1; compressedDepth rvl", b"\0" * 40)
    with pytest.raises(InputError, match="rvl is not supported"):
        rosbag.ros_images.decode(Compressed.__msgtype__, msg, "x")
    with pytest.raises(InputError, match="cannot decode"):
        rosbag.ros_images.decode(
            Compressed.__msgtype__, compressed_msg(0.0, "jpeg", b"\xff\xd8junk"), "x"
        )
    assert (
        rosbag.ros_images.role(Compressed.__msgtype__, compressed_msg(0.0, "theora", b"")) is None
    )


# --------------------------------------------------------------------------- distortion

DW, DH = 64, 48
DK = np.array([[50.0, 0, 31.5], [0, 52.0, 23.5], [0, 0, 1]])
DD = np.array([-0.25, 0.06, 0.002, -0.0015, 0.0])  # plumb_bob k1 k2 p1 p2 k3
EDGE_X = 0.5  # depth steps from 1 m to 3 m at normalised x = EDGE_X


def _distort(x, y, d=DD):
    """The plumb_bob model (written out here, not OpenCV's code): undistorted -> distorted
    normalised coordinates."""
    k1, k2, p1, p2, k3 = d
    r2 = x * x + y * y
    radial = 1 + k1 * r2 + k2 * r2**2 + k3 * r2**3
    return (
        x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x),
        y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y,
    )


def _undistort(xd, yd):
    """Inverse of :func:`_distort` by fixed-point iteration."""
    x, y = xd.copy(), yd.copy()
    for _ in range(50):
        fx, fy = _distort(x, y)
        x, y = x + (xd - fx), y + (yd - fy)
    return x, y


def _truth(x, y):
    """The scene as an ideal pinhole camera sees it, at normalised coordinates (x, y)."""
    rgb = np.stack(
        [128 + 100 * np.sin(3 * x), 128 + 100 * np.cos(2 * y), 128 + 60 * np.sin(2 * (x + y))], -1
    )
    depth = np.where(x < EDGE_X, 1000, 3000).astype(np.uint16)
    return rgb, depth


def _pixel_grid():
    v, u = np.mgrid[0:DH, 0:DW].astype(np.float64)
    return (u - DK[0, 2]) / DK[0, 0], (v - DK[1, 2]) / DK[1, 1]


def write_distorted_bag(path: Path, model="plumb_bob", d=DD):
    """One frame: what a camera with distortion ``DD`` records of the :func:`_truth` scene."""
    xd, yd = _pixel_grid()
    rgb, depth = _truth(*_undistort(xd, yd))
    rgb = np.clip(np.round(rgb), 0, 255).astype(np.uint8)
    info = CameraInfo(
        header=header(100.0),
        height=DH,
        width=DW,
        distortion_model=model,
        d=np.asarray(d, float),
        k=DK.ravel(),
        r=np.eye(3).ravel(),
        p=np.zeros(12),
        binning_x=0,
        binning_y=0,
        roi=ROI(x_offset=0, y_offset=0, height=0, width=0, do_rectify=False),
    )
    with Writer(path, version=9, storage_plugin=StoragePlugin.MCAP) as writer:
        c = writer.add_connection("/cam/color/image_raw", Image.__msgtype__, typestore=TS)
        dc = writer.add_connection(
            "/cam/aligned_depth_to_color/image_raw", Image.__msgtype__, typestore=TS
        )
        i = writer.add_connection("/cam/color/camera_info", CameraInfo.__msgtype__, typestore=TS)
        for conn, msg in (
            (c, image_msg(100.0, rgb, "rgb8")),
            (dc, image_msg(100.0, depth, "16UC1")),
            (i, info),
        ):
            writer.write(conn, int(100.001e9), TS.serialize_cdr(msg, msg.__msgtype__))
    return rgb, depth


def test_distorted_images_are_undistorted_to_the_same_intrinsics(tmp_path):
    bag = tmp_path / "rec"
    raw_rgb, raw_depth = write_distorted_bag(bag)
    seq = open_source(bag)
    assert seq.intrinsics == Intrinsics(50.0, 52.0, 31.5, 23.5, DW, DH)
    assert seq.extra["undistorted"] is True and seq.extra["distortion_model"] == "plumb_bob"
    assert seq.extra["distortion"] == pytest.approx(DD.tolist())
    (frame,) = list(seq.frames())
    want_rgb, want_depth = _truth(*_pixel_grid())
    err = np.abs(frame.color_array.astype(float) - want_rgb).max(axis=2)
    inner = np.zeros_like(err, bool)
    inner[2:-2, 2:-2] = True
    raw_err = np.abs(raw_rgb.astype(float) - want_rgb).max(axis=2)
    assert np.percentile(err[inner], 99) < 3.0 and err[inner].mean() < 1.0
    assert np.percentile(raw_err[inner], 99) > 8 and raw_err[inner].mean() > 2  # it was distorted
    # depth: nearest neighbour only ever copies readings, so no value between 1 m and 3 m appears
    assert set(np.unique(frame.depth_array).tolist()) <= {0, 1000, 3000}
    x, _ = _pixel_grid()
    away = np.abs(x - EDGE_X) > 1.5 / DK[0, 0]  # more than 1.5 pixels from the edge
    assert np.array_equal(frame.depth_array[away & inner], want_depth[away & inner])
    assert not np.array_equal(raw_depth[away & inner], want_depth[away & inner])
    assert frame.depth_array.dtype == np.uint16


def test_unsupported_distortion_model_is_refused_and_zero_distortion_passes(tmp_path):
    write_distorted_bag(tmp_path / "a", model="kannala_brandt_8")
    with pytest.raises(InputError, match="unsupported distortion model 'kannala_brandt_8'"):
        open_source(tmp_path / "a")
    write_distorted_bag(tmp_path / "b", model="plumb_bob", d=DD[:3])
    with pytest.raises(InputError, match="3 coefficients"):
        open_source(tmp_path / "b")
    raw_rgb, _ = write_distorted_bag(tmp_path / "c", model="whatever", d=np.zeros(5))
    seq = open_source(tmp_path / "c")
    assert seq.extra["undistorted"] is False
    assert np.array_equal(next(iter(seq.frames())).color_array, raw_rgb)


# --------------------------------------------------------------------------- config keys, CLI


def test_topic_config_keys_through_ingest(tmp_path, capsys):
    from pipeline.io.mcap_io import ScanReader
    from spslam.config import ConfigError, IngestConfig, from_dict
    from tests.helpers import assert_one_line_error, run_cli

    bag = tmp_path / "rec"
    write_distorted_bag(bag)
    ws = tmp_path / "ws"
    code, _, err = run_cli(capsys, "ingest", bag, ws, "--set", "ingest.color_topic=/cam/nope")
    assert_one_line_error(
        code,
        err,
        str(bag),
        "colour topic '/cam/nope' is not in the bag",
        "/cam/color/image_raw [sensor_msgs/msg/Image]",
    )
    code, _, err = run_cli(capsys, "ingest", bag, ws, "--set", "ingest.info_topic=camera_info")
    assert_one_line_error(code, err, "ingest.info_topic", "absolute topic name")
    code, out, err = run_cli(
        capsys,
        "ingest",
        bag,
        ws,
        "--set",
        "ingest.color_topic=/cam/color/image_raw",
        "--set",
        "ingest.depth_topic=/cam/aligned_depth_to_color/image_raw",
        "--set",
        "ingest.info_topic=/cam/color/camera_info",
    )
    assert code == 0, err
    assert "undistorting colour and depth (plumb_bob" in out
    info = ScanReader(ws / "ingest" / "scan.mcap").info
    assert np.allclose(info.K, DK) and info.raw["extra"]["undistorted"] is True
    assert info.raw["selection"]["color_topic"] == "/cam/color/image_raw"
    with pytest.raises(ConfigError, match="ingest.depth_topic"):
        from_dict({"ingest": {"depth_topic": "/a b"}})
    assert from_dict({"ingest": {"depth_topic": "/a/b_c"}}).ingest.depth_topic == "/a/b_c"
    assert IngestConfig().color_topic == ""


def test_topic_keys_do_not_apply_to_other_formats(tmp_path):
    from tests.helpers import tiny_scene

    scene = tiny_scene(tmp_path)
    with pytest.raises(
        InputError, match="option ingest.color_topic does not apply to a tum source"
    ):
        open_source(scene, color_topic="/x")
