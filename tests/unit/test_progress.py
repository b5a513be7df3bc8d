"""A log line printed while a progress bar is live clears the bar first (no garbled line)."""

import re

from pipeline.progress import progress_bar, stage_logger


def test_log_lines_clear_the_live_bar(tmp_path, capsys, monkeypatch):
    monkeypatch.delenv("SPSLAM_NO_PROGRESS", raising=False)
    monkeypatch.setenv("SPSLAM_PROGRESS", "1")
    log = stage_logger(tmp_path / "refine.log")
    with progress_bar(4, "refine", "it") as bar:
        bar.update(1)
        capsys.readouterr()
        log("refine: iteration 1/4")
        cap = capsys.readouterr()
    assert cap.out == "refine: iteration 1/4\n"
    assert re.match(r"\r +\r\rrefine: +25%", cap.err), repr(cap.err)  # erased, redrawn
    assert "refine: iteration 1/4" in (tmp_path / "refine.log").read_text()
