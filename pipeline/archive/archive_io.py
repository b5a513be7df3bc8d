"""Reading and writing scan archives (``.tar.zst``) safely.

Reading streams the archive once and refuses, before any byte of it is used, a member whose name
is not a clean relative path (absolute, a ``..`` component, an empty segment, not normalised), a
symbolic or hard link (whatever it points to), a device file or FIFO, anything that is not a
regular file or folder, a name that appears twice, or a size over ``max_bytes``. Each refusal is
an :class:`ArchiveError` naming the archive and the member.
Extraction writes regular files only, below the destination, never through an existing link.
"""

from __future__ import annotations

import contextlib
import hashlib
import io
import os
import posixpath
import tarfile
from pathlib import Path, PurePosixPath
from typing import IO, AbstractSet, Callable, Iterator

import zstandard

from pipeline.errors import ArchiveError

MAX_MEMBER_BYTES = 8 << 30  # 8 GiB: far above a scan's MCAP, far below a decompression bomb
_CHUNK = 1 << 20


def name_problem(name: str) -> str | None:
    """Why ``name`` is not a clean relative POSIX path (an archive member's), or None."""
    if name.startswith("/") or PurePosixPath(name).is_absolute():
        return "absolute path"
    if ".." in name.split("/"):
        return "path with '..'"
    if "" in name.split("/"):
        return "path with an empty segment"
    if posixpath.normpath(name) != name or "\\" in name:
        return "path that is not normalised"
    return None


def member_problem(m: tarfile.TarInfo, max_bytes: int) -> str | None:
    """Why a member may not be extracted, or None when it is safe."""
    problem = name_problem(m.name)
    if problem:
        return problem
    if m.issym() or m.islnk():
        return f"link (to {m.linkname!r}); archives hold regular files only"
    if m.isdev():
        return "device file or FIFO"
    if not (m.isreg() or m.isdir()):
        return "unsupported member type"
    if m.size > max_bytes:
        return f"{m.size} bytes, over the limit of {max_bytes}"
    return None


def _fail(archive: Path, name: str, problem: str) -> ArchiveError:
    return ArchiveError(f"{archive}: member {name}: {problem}")


def iter_files(archive: Path, max_bytes: int = MAX_MEMBER_BYTES
               ) -> Iterator[tuple[str, IO[bytes]]]:
    """``(name, stream)`` for every regular file of ``archive``, in order, after safety checks.

    Each stream must be consumed before the next member is asked for (the archive is read once).
    """
    archive = Path(archive)
    seen: set[str] = set()
    with readable(archive), open(archive, "rb") as raw, \
            zstandard.ZstdDecompressor().stream_reader(raw) as zr, \
            tarfile.open(fileobj=zr, mode="r|") as tar:
        for m in tar:
            problem = member_problem(m, max_bytes)
            if problem is None and m.name in seen:
                problem = "appears twice"
            if problem:
                raise _fail(archive, m.name, problem)
            seen.add(m.name)
            stream = tar.extractfile(m) if m.isreg() else None
            if stream is not None:
                yield m.name, stream


@contextlib.contextmanager
def readable(archive: Path) -> Iterator[None]:
    """Turn the errors of reading a missing, damaged or truncated archive into an ArchiveError.
    Wraps both the member iteration and the reading of each member's stream (which runs in the
    caller's frame, not in :func:`iter_files`)."""
    try:
        yield
    except FileNotFoundError:
        raise ArchiveError(f"{archive}: no such archive") from None
    except (tarfile.TarError, zstandard.ZstdError, EOFError) as e:
        detail = " ".join(str(e).split()) or type(e).__name__
        raise ArchiveError(f"{archive}: not a readable .tar.zst archive ({detail})") from None


def _copy(stream: IO[bytes], sink: Callable[[bytes], object]) -> str:
    h = hashlib.sha256()
    while block := stream.read(_CHUNK):
        h.update(block)
        sink(block)
    return h.hexdigest()


def read_archive(archive: Path, keep: AbstractSet[str] = frozenset(),
                 max_bytes: int = MAX_MEMBER_BYTES) -> tuple[dict[str, str], dict[str, bytes]]:
    """sha256 of every file member, and the bytes of the members named in ``keep``."""
    hashes, kept = {}, {}
    with readable(archive):
        for name, stream in iter_files(archive, max_bytes):
            parts: list[bytes] = []
            hashes[name] = _copy(stream, parts.append if name in keep else (lambda b: None))
            if name in keep:
                kept[name] = b"".join(parts)
    return hashes, kept


def extract(archive: Path, dest: Path, names: set[str] | None = None,
            max_bytes: int = MAX_MEMBER_BYTES) -> dict[str, Path]:
    """Extract the file members in ``names`` (all when None) below ``dest``; name -> path."""
    dest = Path(dest)
    dest.mkdir(parents=True, exist_ok=True)
    base = dest.resolve()
    out = {}
    with readable(archive):
        for name, stream in iter_files(archive, max_bytes):
            if names is not None and name not in names:
                continue
            out[name] = _extract_one(archive, dest, base, name, stream)
    return out


def _extract_one(archive: Path, dest: Path, base: Path, name: str, stream: IO[bytes]) -> Path:
    """Write one member's stream to ``base / name`` (never outside ``base``, never through a
    link); its path."""
    target = base / name
    if not target.resolve().is_relative_to(base):
        raise _fail(archive, name, f"would be written outside {dest}")
    target.parent.mkdir(parents=True, exist_ok=True)
    fd = os.open(target, os.O_WRONLY | os.O_CREAT | os.O_EXCL | os.O_NOFOLLOW, 0o644)
    with os.fdopen(fd, "wb") as f:
        _copy(stream, f.write)
    return target


def write_archive_file(out: Path, members: list[tuple[str, bytes | Path]], level: int = 10) -> None:
    """Write ``members`` (name, bytes or file) as a zstd-compressed tar, atomically."""
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(f".{out.name}.tmp-{os.getpid()}")
    try:
        with open(tmp, "wb") as raw:
            with zstandard.ZstdCompressor(level=level).stream_writer(raw, closefd=False) as zw, \
                    tarfile.open(fileobj=zw, mode="w|", format=tarfile.PAX_FORMAT) as tar:
                for name, content in members:
                    _add(tar, name, content)
            raw.flush()
            os.fsync(raw.fileno())
        os.replace(tmp, out)
    finally:
        tmp.unlink(missing_ok=True)


def _add(tar: tarfile.TarFile, name: str, content: bytes | Path) -> None:
    info = tarfile.TarInfo(name)
    info.mode = 0o644
    if isinstance(content, bytes):
        info.size = len(content)
        tar.addfile(info, io.BytesIO(content))
        return
    st = content.stat()
    info.size, info.mtime = st.st_size, int(st.st_mtime)
    with open(content, "rb") as f:
        tar.addfile(info, f)
