"""The benchmarks' shared helpers: per-seed summary, --seeds parser, results name."""

import argparse
import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "bench"))

from benchlib import _seed_list, result_file, result_tag, summarise


def test_summarise_means_and_sample_std_over_seeds():
    runs = [{"case": "clean", "seed": 0, "ate_rmse_cm": 0.5, "f1": 99.0, "device": "cpu"},
            {"case": "clean", "seed": 1, "ate_rmse_cm": 0.3, "f1": 99.4, "device": "cpu"},
            {"case": "clean", "seed": 2, "ate_rmse_cm": 0.4, "f1": None, "device": "cpu"}]
    s = summarise("clean", runs)
    assert s["case"] == "clean (mean of 3)" and s["seeds"] == [0, 1, 2]
    assert s["ate_rmse_cm"] == pytest.approx(0.4)
    assert s["ate_rmse_cm_std"] == pytest.approx(0.1)
    assert "f1" not in s  # missing in one run: no mean of the others passed off as all three
    assert "device" not in s and "seed" not in s


def test_summarise_leaves_out_skipped_runs():
    runs = [{"case": "x", "skipped": "source not present"}]
    assert summarise("x", runs)["skipped"] == "no run"


def test_seed_list():
    assert _seed_list("0, 1,2") == [0, 1, 2]
    for bad in ("", "a,b"):
        with pytest.raises(argparse.ArgumentTypeError):
            _seed_list(bad)


def test_result_file_keeps_the_dots_of_the_tag(tmp_path):
    tag = result_tag(False, ["noisy"], [], ["volume.fusion=true"])
    base = tmp_path / ("slam-2026-12-14-vm" + tag)
    assert result_file(base, ".json").name == "slam-2026-12-14-vm-noisy-volume.fusiontrue.json"
    assert result_file(tmp_path / "priors-2026-12-14", ".md").name == "priors-2026-12-14.md"


def test_result_tag_names_every_option():
    assert result_tag(False, [], [], []) == ""
    assert result_tag(True, ["clean"], [0, 1], []) == "-quick-clean-seeds0_1"
    assert (result_tag(False, ["clean", "noisy"], [], ["mapping.lr.pose=0.0005", "a.b=x/y"])
            == "-clean-noisy-mapping.lr.pose0.0005-a.bxy")
