"""The exception hierarchy of lcest.

Every failure that a user can cause (a bad log, a bad geometry file, an output path that cannot be
written) is raised as an :class:`LcestError` subclass that names the file and says what is wrong and,
where possible, what to do.  Readers catch third-party errors at their boundary and re-raise them as
one of these, so the CLI can turn any of them into a single ``lcest: error: <file>: <message>`` line.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass


@dataclass(frozen=True)
class Setting:
    """A library parameter that a message tells the user to set, e.g. ``time_source="log"``.

    The library names its own parameter; a front end that spells it differently (the CLI's
    ``--time-source log``) renders it with `LcestError.render`.  ``value`` None: the parameter
    itself (``topic``), no particular value.
    """

    name: str
    value: str | float | None = None

    @property
    def value_text(self) -> str:
        """The value as a user types it: a string as is, a number in its shortest form up to 15
        digits (``50``, ``2.5``, ``12.345678``: an episode's start to the microsecond)."""
        return self.value if isinstance(self.value, str) else f"{self.value:.15g}"

    def __str__(self) -> str:
        if self.value is None:
            return self.name
        value = f'"{self.value}"' if isinstance(self.value, str) else self.value_text
        return f"{self.name}={value}"


#: The parts of a message: text, and the settings it names in between.
MessagePart = str | Setting

#: How a `Setting` is spelled, e.g. as a CLI flag (``Setting("topic")`` -> ``"--topic"``).
Spelling = Callable[[Setting], str]

#: How plain text (warnings, fit verdicts, report text) spells settings: library parameter names
#: unless a front end installed its own (`spelling`, the CLI's flags for one command).  Errors do
#: not read it: they keep their parts and the front end renders them (`LcestError.render`).
_SPELLING: list[Spelling] = [str]  # one entry: the current spelling


def spell(*parts: MessagePart) -> str:
    """Text of ``parts`` with each `Setting` spelled the current front end's way.

    A library that logs a warning or builds a verdict names its parameters with this, e.g.
    ``spell("read it with ", Setting("angle_unit", "deg"))`` is ``read it with angle_unit="deg"``
    from Python and ``read it with --angle-unit deg`` under the CLI.

    Args:
        parts: Text and the settings it names, in order.

    Returns:
        The joined text (not cut to one line: report text may hold line breaks).
    """
    show = _SPELLING[0]
    return "".join(show(p) if isinstance(p, Setting) else p for p in parts)


def current_spelling() -> Spelling:
    """The spelling `spell` uses now (for handing on to worker processes)."""
    return _SPELLING[0]


def use_spelling(show: Spelling) -> None:
    """Install ``show`` as the spelling of settings in plain text, for this process (a worker
    process's initializer; a command wraps itself in `spelling`)."""
    _SPELLING[0] = show


@contextmanager
def spelling(show: Spelling) -> Iterator[None]:
    """Settings in plain text spelled by ``show`` within the block (the CLI: one command)."""
    before = _SPELLING[0]
    use_spelling(show)
    try:
        yield
    finally:
        use_spelling(before)


def _one_line(parts: Sequence[MessagePart], show: Callable[[Setting], str]) -> str:
    text = "".join(show(p) if isinstance(p, Setting) else p for p in parts)
    return " ".join(text.split())


class LcestError(Exception):
    """Base class: a problem with a named input or output, reported to the user in one line.

    Args:
        path: The file the problem is about, or None when it concerns no one file.
        message: What is wrong and what to do: a string, or a sequence of strings and
            `Setting` s (the parameters the user may change), rendered in order.
    """

    def __init__(
        self, path: str | os.PathLike[str] | None, message: str | Sequence[MessagePart]
    ) -> None:
        self.path = None if path is None else os.fspath(path)
        self.parts: tuple[MessagePart, ...] = (
            (str(message),) if isinstance(message, str) else tuple(message)
        )
        self.message = _one_line(self.parts, str)  # always one line, in the library's terms
        super().__init__(str(self))

    @property
    def settings(self) -> tuple[Setting, ...]:
        """The parameters the message names, in order."""
        return tuple(p for p in self.parts if isinstance(p, Setting))

    def render(self, show: Callable[[Setting], str]) -> str:
        """The one-line message with every `Setting` spelled by ``show`` (e.g. as a CLI flag).

        Args:
            show: Text for one setting, e.g. ``Setting("topic")`` -> ``"--topic"``.

        Returns:
            ``<path>: <message>``, or the message alone when there is no path.
        """
        message = _one_line(self.parts, show)
        if not self.path:
            return message
        # the path once: a third-party text quoting it again reads its file name there
        name = os.path.basename(self.path.rstrip(os.sep)) or self.path
        message = message.replace(self.path, name) if name != self.path else message
        return f"{self.path}: {message}"

    def __str__(self) -> str:
        return self.render(str)

    def __reduce__(self) -> tuple[object, ...]:
        # Exception pickles by its args (the one rendered line); keep the path and the parts, so
        # an error that crossed a process boundary still renders its settings.
        return _rebuild, (type(self), self.path, self.parts, self.__dict__)


def _rebuild(
    cls: type[LcestError], path: str | None, parts: tuple[MessagePart, ...], state: dict[str, object]
) -> LcestError:
    error = cls.__new__(cls)
    LcestError.__init__(error, path, parts)
    error.__dict__.update(state)
    return error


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
