"""Provenance stored with every stage's outputs: enough to verify and reproduce an archived scan."""

from __future__ import annotations

import importlib.metadata
import json
import platform
import sys
from pathlib import Path

from pipeline.code_version import code_version
from pipeline.workspace import ARTIFACTS

PACKAGES = ("torch", "numpy", "scipy", "open3d-cpu", "open3d", "mcap", "mcap-protobuf-support",
            "foxglove-schemas-protobuf", "protobuf", "opencv-python-headless", "trimesh",
            "pymeshlab", "rosbags", "scikit-image", "xatlas", "click", "pyyaml")


def package_versions() -> dict[str, str]:
    out = {}
    for name in PACKAGES:
        try:
            out[name] = importlib.metadata.version(name)
        except importlib.metadata.PackageNotFoundError:
            continue
    return out


def config_sections(cfg, names) -> dict:
    """The named top-level sections (or values) of a config as plain data: what a stage's key
    and provenance record of the config."""
    from spslam.config import to_dict

    full = to_dict(cfg)
    return {k: full[k] for k in names}


def provenance(stage: str, config: dict, inputs: dict, key: str, extra: dict | None = None) -> dict:
    return {
        "stage": stage,
        "key": key,
        "code_version": code_version(stage),
        "python": sys.version.split()[0],
        "platform": platform.platform(),
        "packages": package_versions(),
        "config": config,
        "inputs": inputs,
        **(extra or {}),
    }


def write_provenance(path: Path, data: dict) -> None:
    path.write_text(json.dumps(data, indent=2, sort_keys=True, default=str) + "\n")


def write_stage_provenance(tmp: Path, stage: str, config: dict, inputs: dict, key: str,
                           extra: dict | None = None) -> None:
    """Write the stage's ``provenance.json`` into its temp output folder ``tmp``."""
    write_provenance(tmp / ARTIFACTS[stage]["provenance"],
                     provenance(stage, config, inputs, key, extra))
