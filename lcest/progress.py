"""Progress of long work, reported by the library and drawn (or not) by its caller.

The library never prints: a long loop calls `tracked` (an iterable of known length: logs read,
figures drawn) or `advance` (a count: solver evaluations), which do nothing unless a caller
installed a reporter with `reporting`.  The CLI installs one that draws click progress bars on
a terminal (`lcest.cli.progress`); scripts and tests see no output.

A reporter is a callable ``(stage, done, total)``: ``stage`` says what is counted ("reading
logs"), ``done`` how many so far, ``total`` how many in all (None when not known in advance);
``done == total`` (or a call with ``done=-1``) ends the stage.
"""

from __future__ import annotations

import contextlib
import contextvars
from collections.abc import Callable, Iterable, Iterator
from typing import TypeVar

T = TypeVar("T")

Reporter = Callable[[str, int, "int | None"], None]

_REPORTER: contextvars.ContextVar[Reporter | None] = contextvars.ContextVar(
    "lcest_progress", default=None
)

#: ``done`` value that ends a stage of unknown length.
END = -1


@contextlib.contextmanager
def reporting(reporter: Reporter | None) -> Iterator[None]:
    """Within the block, progress goes to ``reporter`` (None: nowhere)."""
    token = _REPORTER.set(reporter)
    try:
        yield
    finally:
        _REPORTER.reset(token)


def active() -> bool:
    """Someone listens (a caller installed a reporter)."""
    return _REPORTER.get() is not None


def tracked(items: Iterable[T], total: int, stage: str) -> Iterator[T]:
    """``items``, reporting ``stage`` after each one (``total``: how many there are)."""
    reporter = _REPORTER.get()
    if reporter is None:
        yield from items
        return
    reporter(stage, 0, total)
    done = 0
    try:
        for item in items:
            yield item
            done += 1
            reporter(stage, done, total)
    finally:
        if done != total:
            reporter(stage, END, total)


def advance(stage: str, done: int, total: int | None = None) -> None:
    """Report that ``done`` units of ``stage`` are finished (``END`` closes the stage)."""
    reporter = _REPORTER.get()
    if reporter is not None:
        reporter(stage, done, total)
