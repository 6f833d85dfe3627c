"""Progress bars (click's) on stderr, and the final "wrote ..." line: only on a terminal.

Pipes, CI logs and ``-q`` runs get nothing extra.  The library reports progress through
`lcest.progress`; `on_terminal` installs a reporter that draws one click progress bar per stage.
"""

from __future__ import annotations

import contextlib
import itertools
import logging
import sys
from collections.abc import Iterator, Sequence
from typing import Any

import click

from lcest.progress import END, reporting


def interactive() -> bool:
    """stderr is a terminal and the run is not ``-q``."""
    quiet = logging.getLogger("lcest").getEffectiveLevel() > logging.WARNING
    return not quiet and sys.stderr.isatty()


class _Bars:
    """A `lcest.progress` reporter: one click progress bar per stage, closed when it ends."""

    def __init__(self) -> None:
        self._stage: str | None = None
        self._bar: Any = None

    def __call__(self, stage: str, done: int, total: int | None) -> None:
        if stage != self._stage or (self._bar is not None and 0 <= done < self._bar.pos):
            self.close()  # a new stage, or the same one started again (another solve)
            self._stage = stage
            # an unknown total: click draws a moving marker and the count
            items = itertools.count() if total is None else None
            self._bar = click.progressbar(items, length=total, label=stage, file=sys.stderr,
                                          show_pos=True)
            self._bar.__enter__()
        if done == END:
            self.close()
            return
        self._bar.update(done - self._bar.pos)
        if total is not None and done >= total:
            self.close()

    def close(self) -> None:
        if self._bar is not None:
            self._bar.__exit__(None, None, None)
        self._bar = None
        self._stage = None


@contextlib.contextmanager
def on_terminal() -> Iterator[None]:
    """Within the block, the library's progress is drawn on stderr when it is a terminal."""
    if not interactive():
        yield
        return
    bars = _Bars()
    try:
        with reporting(bars):
            yield
    finally:
        bars.close()


def progress(items: Any, length: int, label: str) -> Any:
    """``items`` wrapped in a progress bar on stderr, only when stderr is a terminal and the run
    is not ``-q``; otherwise ``items`` unchanged (pipes and CI logs stay clean)."""
    if length < 2 or not interactive():
        return contextlib.nullcontext(items)
    return click.progressbar(items, length=length, label=label, file=sys.stderr, show_pos=True)


def wrote(paths: Sequence[str | None]) -> None:
    """The final ``lcest: wrote a, b`` line on a terminal (stdout, ``-`` and None left out)."""
    shown = [p for p in paths if p is not None and p != "-"]
    if not shown:
        return
    if interactive():
        click.echo(f"lcest: wrote {', '.join(shown)}", err=True)
    else:
        logging.getLogger("lcest.cli").info("wrote %s", ", ".join(shown))
