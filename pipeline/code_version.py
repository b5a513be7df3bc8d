"""Code versions: a hash of the source files a stage runs, part of its key in the manifest.

A stage's code is its module under ``pipeline/stages/`` and every module of ``pipeline`` and
``spslam`` that it imports, directly or through another such module (found by reading the
``import`` statements, function-level ones included, never by importing). The model stages
(:data:`MODEL_STAGES`) take the whole ``spslam`` package, with the C kernels, whatever they
import: they run the method, and the method's pieces reach each other through its state dicts as
much as through imports. So a docstring edit in ``pipeline/report/report.py`` leaves a finished
slam pass current (slam never imports report), while an edit in ``spslam/render.py`` reruns it.

The shipped encoder weights are not code: the slam stage's key holds their sha256 (see
``pipeline.stages.slam.stage_config``), and later stages see a change through slam's outputs.
"""

from __future__ import annotations

import ast
import functools
import hashlib
from pathlib import Path

PROJECT_ROOT = Path(__file__).resolve().parents[1]
"""The folder holding the ``pipeline`` and ``spslam`` packages: the default ``root`` of
:func:`stage_sources` and :func:`code_version` (read at each call, so a test can point it at a
copy of the tree)."""

PACKAGES = ("pipeline", "spslam")

STAGE_MODULES = {
    "ingest": "pipeline.stages.ingest",
    "slam": "pipeline.stages.slam",
    "refine": "pipeline.stages.refine",
    "mesh": "pipeline.stages.mesh",
    "texture": "pipeline.stages.texture",
    "eval": "pipeline.stages.evaluate",
}
"""Stage name -> the module that runs it."""

MODEL_STAGES = ("slam", "refine", "mesh", "texture", "eval")
"""Stages whose code version covers all of ``spslam``."""

_SUFFIXES = (".py", ".c")


def module_file(name: str, root: Path) -> Path | None:
    """The source file of module ``name`` (``a.b`` -> ``a/b.py`` or ``a/b/__init__.py``) under
    ``root``, or None when it is not one of :data:`PACKAGES`' modules."""
    if name.split(".")[0] not in PACKAGES:
        return None
    base = root.joinpath(*name.split("."))
    for path in (base.with_suffix(".py"), base / "__init__.py"):
        if path.is_file():
            return path
    return None


def _imported_names(path: Path, module: str) -> frozenset[str]:
    """Every module name ``path`` (the source of ``module``) may import: ``import a.b`` gives
    ``a.b``; ``from a import b`` gives ``a`` and ``a.b`` (b may be a submodule); relative imports
    are resolved against ``module``'s package. Parsed once per file state (an edit reparses)."""
    st = path.stat()
    return _parse_imports(path, module, st.st_mtime_ns, st.st_size)


@functools.lru_cache(maxsize=1024)
def _parse_imports(path: Path, module: str, mtime_ns: int, size: int) -> frozenset[str]:
    tree = ast.parse(path.read_bytes(), filename=str(path))
    package = module if path.name == "__init__.py" else module.rpartition(".")[0]
    names: set[str] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                parts = package.split(".")
                base = ".".join(parts[:len(parts) - node.level + 1])
                source = f"{base}.{node.module}" if node.module else base
            else:
                source = node.module or ""
            names.add(source)
            names.update(f"{source}.{alias.name}" for alias in node.names)
    return frozenset(names)


def _with_parents(name: str) -> list[str]:
    """``a.b.c`` -> ``[a, a.b, a.b.c]``: importing a module runs its packages' ``__init__``."""
    parts = name.split(".")
    return [".".join(parts[:i]) for i in range(1, len(parts) + 1)]


def module_closure(module: str, root: Path) -> set[Path]:
    """The source files of ``module`` and of every project module it imports, transitively."""
    seen: set[str] = set()
    files: set[Path] = set()
    todo = _with_parents(module)
    while todo:
        name = todo.pop()
        if name in seen:
            continue
        seen.add(name)
        path = module_file(name, root)
        if path is None:
            continue
        files.add(path)
        for imported in _imported_names(path, name):
            todo.extend(n for n in _with_parents(imported) if n not in seen)
    return files


def package_files(package: str, root: Path) -> set[Path]:
    """Every source file (``.py``, ``.c``) of a package under ``root``."""
    return {p for p in (root / package).rglob("*") if p.suffix in _SUFFIXES and p.is_file()}


def stage_sources(stage: str, root: Path | None = None) -> list[Path]:
    """The source files whose content makes ``stage``'s code version, sorted."""
    root = PROJECT_ROOT if root is None else root
    if stage not in STAGE_MODULES:
        raise ValueError(f"unknown stage {stage!r}")
    files = module_closure(STAGE_MODULES[stage], root)
    if stage in MODEL_STAGES:
        files |= package_files("spslam", root)
    return sorted(files)


def hash_sources(files: list[Path], root: Path) -> str:
    """The project version plus the first 12 hex digits of a sha256 over ``files``' paths
    (relative to ``root``) and contents."""
    from pipeline import __version__

    h = hashlib.sha256()
    for path in sorted(files):
        data = path.read_bytes()
        h.update(f"{path.relative_to(root).as_posix()}\0{len(data)}\0".encode())
        h.update(data)
    return f"{__version__}+{h.hexdigest()[:12]}"


def code_version(stage: str | None = None, root: Path | None = None) -> str:
    """The code version of ``stage`` (see the module docstring), or of the whole project (every
    source file of both packages) when ``stage`` is None: what an archive records."""
    root = PROJECT_ROOT if root is None else root
    if stage is None:
        files = sorted(set().union(*(package_files(p, root) for p in PACKAGES)))
    else:
        files = stage_sources(stage, root)
    return hash_sources(files, root)
