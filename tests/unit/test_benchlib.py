"""The benchmarks' shared helpers: per-seed summary, --seeds parser, results name, seed splits."""

import argparse
import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "bench"))

from benchlib import (
    SPLITS,
    _seed_list,
    case_runs,
    cases,
    result_file,
    result_tag,
    scene_dir,
    split_note,
    summarise,
    verdict_fields,
)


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


def test_verdict_fields_name_the_verdict_and_the_flags_per_reason():
    health = {"verdict": "failed", "reason": "12 of 300 frames flagged (loss_spike 12)",
              "flagged_frames": list(range(14, 26)), "counts": {"loss_spike": 12, "off_map": 2}}
    assert verdict_fields(health) == {"verdict": "failed", "flagged": "loss_spike 12, off_map 2"}
    assert verdict_fields({"verdict": "ok", "reason": "no frame of 30 flagged",
                           "flagged_frames": [], "counts": {}}) == {"verdict": "ok",
                                                                    "flagged": "none"}
    assert verdict_fields(None) == {}  # a run without a verdict adds no columns
    assert "verdict" not in summarise("x", [{"case": "x", "verdict": "ok"}])  # not averaged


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
    assert result_tag(True, ["clean"], [100], [], "report") == "-quick-report-clean-seeds100"


def test_splits_are_disjoint_and_report_is_held_out():
    names = list(SPLITS)
    for i, a in enumerate(names):
        for b in names[i + 1:]:
            assert not SPLITS[a].scenes & SPLITS[b].scenes, (a, b)
    report = SPLITS["report"]
    assert not report.tuning and report.family == "wide" and len(report.runs) >= 3
    assert all(s.tuning for s in SPLITS.values() if s is not report)
    # the tuning split is what the settings so far were chosen on: scene 0, run seeds 0-2
    assert SPLITS["tune"].family == "default" and SPLITS["tune"].runs == ((0, 0), (0, 1), (0, 2))
    for s in SPLITS.values():  # one row per run seed in a split's table
        assert len({seed for _, seed in s.runs}) == len(s.runs)


def test_case_runs_draw_a_splits_scenes_for_generated_cases_only():
    all_cases = cases(quick=True)
    report = SPLITS["report"]
    runs = case_runs(all_cases["noisy"], report, report.runs, None)
    assert [(c["synth"].family, c["synth"].seed, c["synth"].noise, seed, scene)
            for c, seed, scene in runs] == [
        ("wide", s, True, r, f"wide/{s}") for s, r in report.runs]
    assert all(c["synth"].frames == 60 for c, _, _ in runs)  # --quick kept
    real = case_runs(all_cases["tum-rpy"], report, report.runs, None)
    assert real == [(all_cases["tum-rpy"], None, None)]  # real data once
    plain = case_runs(all_cases["clean"], None, (), [0, 1])  # --seeds: run seeds, scene 0
    assert [(c["synth"].seed, seed) for c, seed, _ in plain] == [(0, 0), (0, 1)]
    assert case_runs(all_cases["clean"], None, (), None) == [(all_cases["clean"], None, None)]
    assert scene_dir("clean", all_cases["clean"]["synth"]) == "clean-60-320x240"  # as before
    assert scene_dir("noisy", runs[0][0]["synth"]) == "noisy-wide100-60-320x240"
    note = split_note(report, report.runs[:1])
    assert "Split `report`" in note and "wide 100 (run seed 100)" in note
    assert "Settings were not chosen on these scenes." in note
