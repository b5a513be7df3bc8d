"""Ingest the real recordings in ../shared/data (skipped when the folder is absent)."""

import cv2
import numpy as np
import pytest

from pipeline.io.mcap_io import ScanReader
from tests.helpers import run_cli

CASES = [
    # folder, format, frames, first depth file (relative), has ground truth
    ("7scenes-redkitchen-150-199", "7scenes", 50, "frame-000150.depth.png", True),
    ("shelf-box-50", "7scenes", 50, "frame-000015.depth.png", True),
    ("redwood-livingroom1-5", "redwood", 5, "RGBD/depth/00000.png", True),
    ("icl-livingroom1-micro-211", "redwood", 211, "depth/00000.png", False),
]


@pytest.mark.parametrize("folder,fmt,n,depth_file,has_gt", CASES, ids=[c[0] for c in CASES])
def test_ingest_real_folder(shared_data, tmp_path, capsys, folder, fmt, n, depth_file, has_gt):
    src = shared_data / folder
    if not src.is_dir():
        pytest.skip(f"{src} not present")
    ws = tmp_path / "ws"
    code, out, err = run_cli(capsys, "ingest", src, ws)
    assert code == 0, err
    reader = ScanReader(ws / "ingest" / "scan.mcap")
    assert reader.info.format == fmt and len(reader) == n
    first = next(iter(reader))
    ref = cv2.imread(str(src / depth_file), cv2.IMREAD_UNCHANGED)
    np.testing.assert_array_equal(first.depth_raw, ref)
    ys, xs = np.nonzero((ref > 0) & (ref < 65535))
    y, x = ys[len(ys) // 2], xs[len(xs) // 2]
    assert first.depth[y, x] == pytest.approx(ref[y, x] / reader.info.depth_scale, rel=1e-6)
    assert (first.pose_gt is not None) == has_gt
