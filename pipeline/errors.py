"""User-facing errors. Each kind of user error has its own type; ``cli.py`` prints them as one line
and exits with code 2. Anything else is a bug and keeps its traceback (shown with ``--debug``)."""

from __future__ import annotations

from pathlib import Path


class PipelineError(Exception):
    """Base of every error the CLI reports as one line."""

    exit_code = 2


class InputError(PipelineError):
    """A source file or folder is missing, unreadable or malformed."""

    def __init__(self, path: str | Path, problem: str):
        self.path = str(path)
        self.problem = problem
        super().__init__(f"{self.path}: {problem}")


class WorkspaceLockedError(PipelineError):
    """Another process holds the workspace lock."""


class StageError(PipelineError):
    """A stage cannot run: a required upstream artifact is missing or stale."""


class RecipeError(PipelineError):
    """A recipe file is missing, unparsable, or names an unknown key."""


class BatchError(PipelineError):
    """A batch file is missing, unparsable or invalid, or its cluster cannot be reached."""


class ArchiveError(PipelineError):
    """An archive is unsafe, damaged or inconsistent, or a rerun does not reproduce it."""
