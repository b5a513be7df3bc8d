"""Stage ``ingest``: a raw recording (any supported layout) -> ``WS/ingest/scan.mcap``.

The MCAP keeps depth bit-exact in the source's units and colour losslessly (or as the source's own
JPEG bytes), with calibration, ground-truth poses when the dataset has them, and a metadata record
with the source format, depth scale and the sha256 of every source file.
"""

from __future__ import annotations

import dataclasses
import itertools
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

from pipeline.errors import InputError
from pipeline.io.mcap_io import ScanWriter
from pipeline.progress import progress_bar
from pipeline.provenance import provenance, write_provenance
from pipeline.sources import open_source
from pipeline.sources.base import SourceSequence
from pipeline.sources.images import read_color, read_depth
from pipeline.workspace import ARTIFACTS, Workspace, sha256_json
from spslam.config import Config, IngestConfig
from spslam.hashing import sha256_file

TOPIC_KEYS = ("color_topic", "depth_topic", "info_topic")


@dataclass(frozen=True)
class IngestResult:
    """What the stage produced."""

    mcap: Path
    frames: int
    bytes: int
    skipped: bool


def fingerprint(files: list[Path]) -> str:
    """Cheap change detector for the stage key: path, size and mtime of every source file."""
    rows = []
    for p in files:
        st = p.stat()
        rows.append((str(p), st.st_size, st.st_mtime_ns))
    return sha256_json(rows)


def _selection(cfg: IngestConfig) -> slice:
    return slice(cfg.start, None if cfg.end < 0 else cfg.end, max(cfg.stride, 1))


def _write(seq: SourceSequence, cfg: IngestConfig, out: Path) -> tuple[int, dict]:
    K = seq.intrinsics.matrix()
    sel = _selection(cfg)
    total = len(range(seq.num_frames)[sel])
    n = 0
    with ScanWriter(out, compression=cfg.compression) as writer:
        with progress_bar(total, "ingest", "frame") as bar:
            for frame in itertools.islice(seq.frames(), sel.start, sel.stop, sel.step):
                depth = read_depth(frame, seq)
                rgb, jpeg = read_color(frame, seq)
                writer.write_frame(n, frame.timestamp, rgb, depth, K, frame.pose, jpeg=jpeg)
                n += 1
                bar.update(1)
        if n == 0:
            raise InputError(seq.root, "empty sequence: no frames selected")
        hashes = {_rel(p, seq.root): sha256_file(p) for p in seq.files}
        meta = {
            "format": seq.format, "num_frames": n, "width": seq.intrinsics.width,
            "height": seq.intrinsics.height, "K": K.reshape(-1).tolist(),
            "depth_scale": seq.depth_scale, "depth_invalid": list(seq.depth_invalid),
            "source_root": str(seq.root), "source_files": hashes, "extra": seq.extra,
            "selection": dataclasses.asdict(cfg),
            "gt_mesh": str(seq.gt_mesh.resolve()) if seq.gt_mesh else None,
        }
        writer.add_metadata(meta)
    return n, hashes


def _rel(p: Path, root: Path) -> str:
    try:
        return p.resolve().relative_to(root.resolve()).as_posix()
    except ValueError:
        return str(p)


def run(ws: Workspace, cfg: Config, src: Path, force: bool = False,
        log: Callable[[str], None] = print) -> IngestResult:
    """Ingest ``src`` into ``ws``. Skipped when the source, config and code are unchanged."""
    src = Path(src)
    topics = {k: v for k in TOPIC_KEYS if (v := getattr(cfg.ingest, k))}
    seq = open_source(src, cfg.ingest.format, max_time_diff=cfg.ingest.max_time_diff, **topics)
    stage_cfg = {"ingest": dataclasses.asdict(cfg.ingest), "source": str(src.resolve())}
    inputs = {"source": fingerprint(seq.files)}
    log(f"ingest: {seq.format} sequence at {src} ({seq.num_frames} frames, "
        f"{seq.intrinsics.width}x{seq.intrinsics.height})")
    if seq.extra.get("undistorted"):
        log(
            f"ingest: undistorting colour and depth ({seq.extra['distortion_model']} "
            f"{seq.extra['distortion']}); the scan's intrinsics are the undistorted images', "
            "distortion zero"
        )

    def body(tmp: Path, key: str) -> dict:
        mcap = tmp / ARTIFACTS["ingest"]["scan"]
        n, hashes = _write(seq, cfg.ingest, mcap)
        write_provenance(
            tmp / ARTIFACTS["ingest"]["provenance"],
            provenance("ingest", stage_cfg, {"source_files": hashes}, key),
        )
        return {"frames": n, "format": seq.format, "bytes": mcap.stat().st_size}

    outcome = ws.run_stage("ingest", stage_cfg, inputs, body, force=force, log=log)
    mcap = ws.artifact("ingest", "scan")
    res = outcome.record.get("result", {})
    if not outcome.skipped:
        log(
            f"ingest: wrote {res['frames']} frames to {mcap} "
            f"({res['bytes'] / max(res['frames'], 1) / 1e6:.2f} MB/frame)"
        )
    return IngestResult(mcap, res.get("frames", 0), res.get("bytes", 0), outcome.skipped)
