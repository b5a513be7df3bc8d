"""Reading MCAP files back with the mcap reader and the Foxglove protobuf schemas, and the /tf tree
they publish (for the frame tests)."""

from __future__ import annotations

from collections import defaultdict
from pathlib import Path

import numpy as np
from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory
from scipy.spatial.transform import Rotation


def messages(*paths: Path) -> list[tuple[str, str, int, object]]:
    """(topic, schema name, sequence, decoded message) of every message in the files."""
    out = []
    for path in paths:
        with open(path, "rb") as f:
            reader = make_reader(f, decoder_factories=[DecoderFactory()])
            for schema, channel, message, decoded in reader.iter_decoded_messages():
                out.append((channel.topic, schema.name if schema else "", message.sequence,
                            decoded))
    return out


def tf_edges(msgs) -> dict[str, set[str]]:
    """parent -> children of every FrameTransform."""
    edges: dict[str, set[str]] = defaultdict(set)
    for _, schema, _, m in msgs:
        if schema == "foxglove.FrameTransform":
            edges[m.parent_frame_id].add(m.child_frame_id)
    return edges


def reachable(edges: dict[str, set[str]], root: str = "world") -> set[str]:
    seen, todo = {root}, [root]
    while todo:
        for child in edges.get(todo.pop(), ()):
            if child not in seen:
                seen.add(child)
                todo.append(child)
    return seen


def named_frames(msgs) -> set[str]:
    """Every frame id a message names (images, calibration, poses, both ends of transforms)."""
    names = set()
    for _, schema, _, m in msgs:
        if schema == "foxglove.FrameTransform":
            names |= {m.parent_frame_id, m.child_frame_id}
        else:
            names.add(m.frame_id)
    return names


def parents(msgs) -> dict[str, set[str]]:
    """child -> the parents that publish it (one each in a tree)."""
    out: dict[str, set[str]] = defaultdict(set)
    for parent, children in tf_edges(msgs).items():
        for c in children:
            out[c].add(parent)
    return out


def transform(m) -> np.ndarray:
    """4x4 of a FrameTransform (child coordinates to parent coordinates)."""
    T = np.eye(4)
    r, t = m.rotation, m.translation
    T[:3, :3] = Rotation.from_quat([r.x, r.y, r.z, r.w]).as_matrix()
    T[:3, 3] = [t.x, t.y, t.z]
    return T


def transforms(msgs, parent: str, child: str) -> dict[int, np.ndarray]:
    """Frame index -> the ``parent`` -> ``child`` transform published for it."""
    return {seq: transform(m) for _, schema, seq, m in msgs
            if schema == "foxglove.FrameTransform" and m.parent_frame_id == parent
            and m.child_frame_id == child}
