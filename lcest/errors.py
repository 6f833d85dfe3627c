"""The exception hierarchy of lcest.

Every failure that a user can cause (a bad log, a bad geometry file, an output path that cannot be
written) is raised as an :class:`LcestError` subclass that names the file and says what is wrong and,
where possible, what to do.  Readers catch third-party errors at their boundary and re-raise them as
one of these, so the CLI can turn any of them into a single ``lcest: error: <file>: <message>`` line.
"""

from __future__ import annotations

import os


class LcestError(Exception):
    """Base class: a problem with a named input or output, reported to the user in one line."""

    def __init__(self, path: str | os.PathLike[str] | None, message: str) -> None:
        self.path = None if path is None else os.fspath(path)
        self.message = " ".join(str(message).split())  # always one line
        super().__init__(str(self))

    def __str__(self) -> str:
        if not self.path:
            return self.message
        # the path once: a third-party text quoting it again reads its file name there
        name = os.path.basename(self.path.rstrip(os.sep)) or self.path
        message = self.message.replace(self.path, name) if name != self.path else self.message
        return f"{self.path}: {message}"


class LogReadError(LcestError):
    """A joint log could not be read or holds no usable joint data."""


class TopicError(LogReadError):
    """The requested topic does not exist, or the choice of JointState topic is ambiguous."""


class GeometryError(LcestError):
    """A geometry, truth or reference YAML file is malformed or names things that do not exist."""


class ModelError(LcestError):
    """A robot model (URDF or built-in) could not be loaded or does not match the log."""


class OutputError(LcestError):
    """An output file or folder cannot be written."""


class SolverError(LcestError):
    """The estimation problem is malformed (too few samples, degenerate data) and cannot be solved."""
