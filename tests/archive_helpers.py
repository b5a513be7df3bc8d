"""Building and altering ``.tar.zst`` archives in tests (tarfile + zstandard)."""

from __future__ import annotations

import io
import tarfile
from pathlib import Path

import zstandard


def raw_tar(archive: Path) -> bytes:
    with open(archive, "rb") as f:
        return zstandard.ZstdDecompressor().stream_reader(f).read()


def write_zst(path: Path, tar_bytes: bytes) -> Path:
    path.write_bytes(zstandard.ZstdCompressor().compress(tar_bytes))
    return path


def flip_member_byte(archive: Path, member: str, out: Path) -> Path:
    """A copy of ``archive`` with one bit of one byte in the middle of ``member``'s data flipped."""
    raw = bytearray(raw_tar(archive))
    with tarfile.open(fileobj=io.BytesIO(bytes(raw))) as tar:
        info = tar.getmember(member)
    assert info.size > 0, member
    raw[info.offset_data + info.size // 2] ^= 0x01
    return write_zst(out, bytes(raw))


def build_tar(members: list[tarfile.TarInfo | tuple[str, bytes]]) -> bytes:
    """A tar of regular files ``(name, data)`` and ready-made TarInfo entries (links, devices)."""
    buf = io.BytesIO()
    with tarfile.open(fileobj=buf, mode="w", format=tarfile.PAX_FORMAT) as tar:
        for m in members:
            if isinstance(m, tarfile.TarInfo):
                tar.addfile(m)
            else:
                info = tarfile.TarInfo(m[0])
                info.size = len(m[1])
                tar.addfile(info, io.BytesIO(m[1]))
    return buf.getvalue()
