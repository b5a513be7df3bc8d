import cv2
import numpy as np
import pytest
from mcap.reader import make_reader

from pipeline.errors import InputError
from pipeline.io.mcap_io import ScanReader, ScanWriter

K = np.array([[50.0, 0, 15.5], [0, 51.0, 11.5], [0, 0, 1]])


def _frames(n=3, h=24, w=32):
    rng = np.random.default_rng(0)
    for i in range(n):
        rgb = rng.integers(0, 256, (h, w, 3), dtype=np.uint8)
        depth = rng.integers(0, 65536, (h, w), dtype=np.uint16)
        pose = np.eye(4)
        pose[:3, 3] = [i * 0.1, 0.2, -0.3]
        yield i, 1000.0 + i / 30, rgb, depth, pose


def _write(path, frames, meta_extra=None, jpeg=False):
    with ScanWriter(path) as w:
        for i, t, rgb, depth, pose in frames:
            enc = cv2.imencode(".jpg", rgb[..., ::-1])[1].tobytes() if jpeg else None
            w.write_frame(i, t, rgb, depth, K, pose if i != 1 else None, jpeg=enc)
        w.add_metadata({"format": "test", "num_frames": w.count, "width": 32, "height": 24,
                        "K": K.reshape(-1).tolist(), "depth_scale": 1000.0,
                        "depth_invalid": [0, 65535], **(meta_extra or {})})


def test_round_trip_bit_exact(tmp_path):
    p = tmp_path / "scan.mcap"
    src = list(_frames())
    _write(p, src)
    reader = ScanReader(p)
    assert len(reader) == 3 and reader.info.format == "test"
    np.testing.assert_array_equal(reader.info.K, K)
    got = list(reader)
    assert [f.index for f in got] == [0, 1, 2]
    for f, (i, t, rgb, depth, pose) in zip(got, src, strict=True):
        np.testing.assert_array_equal(f.rgb, rgb)
        np.testing.assert_array_equal(f.depth_raw, depth)
        assert abs(f.timestamp - t) < 1e-6
        valid = (depth != 0) & (depth != 65535)
        np.testing.assert_allclose(f.depth[valid], depth[valid] / 1000.0, rtol=1e-6)
        assert (f.depth[~valid] == 0).all()
        if i == 1:
            assert f.pose_gt is None
        else:
            np.testing.assert_allclose(f.pose_gt, pose, atol=1e-9)


def test_declares_foxglove_schemas(tmp_path):
    p = tmp_path / "scan.mcap"
    _write(p, _frames(2))
    with open(p, "rb") as f:
        summary = make_reader(f).get_summary()
    schemas = {s.name for s in summary.schemas.values()}
    assert {"foxglove.RawImage", "foxglove.CameraCalibration", "foxglove.PoseInFrame",
            "foxglove.FrameTransform"} <= schemas
    topics = {c.topic for c in summary.channels.values()}
    assert {"/camera/color", "/camera/depth", "/camera/calibration", "/camera/pose_gt"} <= topics


def test_jpeg_kept_as_compressed_image(tmp_path):
    p = tmp_path / "scan.mcap"
    src = list(_frames(2))
    _write(p, src, jpeg=True)
    with open(p, "rb") as f:
        schemas = {s.name for s in make_reader(f).get_summary().schemas.values()}
    assert "foxglove.CompressedImage" in schemas
    f0 = next(iter(ScanReader(p)))
    ref = cv2.imdecode(cv2.imencode(".jpg", src[0][2][..., ::-1])[1], cv2.IMREAD_COLOR)[..., ::-1]
    np.testing.assert_array_equal(f0.rgb, ref)


def test_truncated_mcap_is_a_clear_error(tmp_path):
    p = tmp_path / "scan.mcap"
    _write(p, _frames(3))
    data = p.read_bytes()
    p.write_bytes(data[: len(data) // 2])
    with pytest.raises(InputError, match="scan.mcap"):
        ScanReader(p)
    with pytest.raises(InputError, match="no such scan"):
        ScanReader(tmp_path / "missing.mcap")
