"""Unit tests of the ROS 2 bag reader. Tiny bags (16x12 images) are written with rosbags' Writer."""

from __future__ import annotations

from pathlib import Path
from typing import Any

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
    with pytest.raises(InputError, match="not an Image topic"):
        open_source(bag, color_topic="/nope")
    with pytest.raises(InputError, match="unsupported encoding"):
        open_source(bag, color_topic="/camera/depth/image_rect_raw")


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
