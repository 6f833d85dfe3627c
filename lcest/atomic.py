"""Atomic output files: write to a temporary beside the target, rename when complete.

On any error (or KeyboardInterrupt) the temporary is removed and an existing target is left
untouched, so a reader of the output folder never sees a half-written file.

Several outputs of one command (``estimate -o R.json --report DIR``) appear together or not at
all: inside `atomic_outputs` every `atomic_open`, `atomic_path` and `atomic_directory` only
stages its temporary, and all of them are renamed into place when the outermost block ends
without an exception (in the order they were written); otherwise every temporary is removed.

Ctrl-C safety: a temporary is named before it is created, and its removal is registered before
the ``try`` that creates it (``mkdir`` / ``open(O_EXCL)`` is the first statement inside it).  A
SIGINT becomes a KeyboardInterrupt between any two bytecodes, so with ``mkdtemp`` / ``mkstemp``
before the ``try`` a signal landing just after the temporary appeared left it behind; now either
it does not exist yet or the ``finally`` removes it.  The final renames run with SIGINT held back
(`_interrupts_deferred`): either every output of the set is in place or none is, and an interrupt
received meanwhile takes effect right after (exit 130, outputs complete).
"""

from __future__ import annotations

import contextlib
import os
import secrets
import shutil
import signal
import sys
import threading
from collections.abc import Iterator
from contextvars import ContextVar
from pathlib import Path
from typing import IO, Any

from lcest.errors import OutputError

#: Random bytes in a temporary's name (hex): a collision with another writer is out of reach.
_TOKEN_BYTES = 8
#: Close the temporary's descriptor in child processes (not defined everywhere).
_CLOEXEC = getattr(os, "O_CLOEXEC", 0)


def check_output_path(path: str | os.PathLike[str], inputs: tuple[str, ...] = ()) -> Path:
    """Validate an output path before any work is done.

    Refuses a path equal to one of the input logs, a missing or unwritable parent folder, and a
    path that is an existing directory.
    """
    target = Path(path)
    for log in inputs:
        if log != "-" and Path(log).exists() and target.exists() and os.path.samefile(log, target):
            raise OutputError(target, "output path is one of the input logs; choose another name")
    parent = target.parent if str(target.parent) else Path(".")
    if not parent.is_dir():
        raise OutputError(target, f"output folder {parent} does not exist; create it first")
    if not os.access(parent, os.W_OK):
        raise OutputError(target, f"output folder {parent} is not writable")
    if target.is_dir():
        raise OutputError(target, "output path is a directory; give a file name")
    return target


def check_output_folder(path: str | os.PathLike[str]) -> Path:
    """Validate an output folder (a report directory) before any work is done."""
    target = Path(path)
    parent = target.parent if str(target.parent) else Path(".")
    if not parent.is_dir():
        raise OutputError(target, f"parent folder {parent} does not exist; create it first")
    if not os.access(parent, os.W_OK):
        raise OutputError(target, f"parent folder {parent} is not writable")
    if target.exists() and not target.is_dir():
        raise OutputError(target, "exists and is not a folder")
    return target


def _temporary_name(target: Path, kind: str = "", suffix: str = "") -> Path:
    """A fresh name beside ``target``: ``.NAME.<kind><random><suffix>`` (not created)."""
    return target.parent / f".{target.name}.{kind}{secrets.token_hex(_TOKEN_BYTES)}{suffix}"


def _remove(path: Path) -> None:
    """Remove a temporary file or folder if it exists."""
    if path.is_dir() and not path.is_symlink():
        shutil.rmtree(path, ignore_errors=True)
    else:
        with contextlib.suppress(FileNotFoundError):
            path.unlink()


class OutputSet:
    """The outputs of one command, staged in temporaries and renamed into place together.

    Made by `atomic_outputs`; `atomic_open`, `atomic_path` and `atomic_directory` inside its
    block add to it.
    """

    def __init__(self) -> None:
        self._temporaries: list[Path] = []  # removed at the end, whatever happened
        self._staged: list[tuple[Path, Path]] = []  # (complete temporary, target), in order

    def temporary(self, target: Path, suffix: str = "") -> Path:
        """A fresh temporary name beside ``target``, registered for removal before it exists."""
        path = _temporary_name(target, suffix=suffix)
        self._temporaries.append(path)
        return path

    def stage(self, temporary: Path, target: Path) -> None:
        """``temporary`` is complete: rename it onto ``target`` when the set commits."""
        self._staged.append((temporary, target))

    def staged(self, path: str | os.PathLike[str]) -> Path:
        """Where the content written for ``path`` is until the set commits (``path`` itself when
        the set holds nothing for it), for a command that reads one output to make another."""
        wanted = os.path.abspath(path)
        for temporary, target in reversed(self._staged):
            if os.path.abspath(target) == wanted:
                return temporary
        return Path(path)

    def commit(self) -> None:
        """Rename every staged temporary onto its target, with SIGINT held back meanwhile."""
        with _interrupts_deferred():
            for temporary, target in self._staged:
                try:
                    _swap_into_place(temporary, target)
                except OSError as exc:
                    raise _write_error(target, exc) from None
        self._staged.clear()

    def discard(self) -> None:
        """Remove every temporary still there (after a commit: the emptied folders)."""
        for path in reversed(self._temporaries):
            _remove(path)
        self._temporaries.clear()


_CURRENT: ContextVar[OutputSet | None] = ContextVar("lcest_output_set", default=None)


@contextlib.contextmanager
def atomic_outputs() -> Iterator[OutputSet]:
    """A block whose atomic outputs appear together when it ends without an exception, or not
    at all.  Nested blocks join the outermost one."""
    outer = _CURRENT.get()
    if outer is not None:
        yield outer
        return
    outputs = OutputSet()
    token = _CURRENT.set(outputs)
    try:
        yield outputs
        outputs.commit()
    finally:
        _CURRENT.reset(token)
        outputs.discard()


@contextlib.contextmanager
def _interrupts_deferred() -> Iterator[None]:
    """Hold SIGINT back for the block and deliver it (to the previous handler) right after.

    Only the main thread receives Python signal handlers; elsewhere, or when the handler was not
    installed from Python, the block runs as it is.
    """
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    previous = signal.getsignal(signal.SIGINT)
    if previous is None:
        yield
        return
    received: list[int] = []
    signal.signal(signal.SIGINT, lambda signum, _frame: received.append(signum))
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, previous)
    if received:
        signal.raise_signal(signal.SIGINT)


@contextlib.contextmanager
def atomic_open(
    path: str | os.PathLike[str], mode: str = "w", **kwargs: Any
) -> Iterator[IO[Any]]:
    """Open ``path`` for writing through a temporary file renamed into place on success.

    ``path == "-"`` writes to stdout instead (text or binary following ``mode``).  The file gets
    the permissions the umask allows (like any file the user writes), not a private 0600.
    """
    if os.fspath(path) == "-":
        stream: IO[Any] = sys.stdout.buffer if "b" in mode else sys.stdout
        yield stream
        stream.flush()
        return
    target = check_output_path(path)
    with atomic_outputs() as outputs:
        temporary = outputs.temporary(target, suffix=".tmp")
        try:
            fd = os.open(temporary, os.O_WRONLY | os.O_CREAT | os.O_EXCL | _CLOEXEC, 0o666)
            with os.fdopen(fd, mode, **kwargs) as handle:
                yield handle
                handle.flush()
                os.fsync(handle.fileno())
        except OSError as exc:
            raise _write_error(target, exc) from None
        outputs.stage(temporary, target)


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike[str]) -> Iterator[Path]:
    """Yield a temporary path beside ``path``; it is renamed onto ``path`` if the block succeeds.

    For writers that want a file name rather than a handle (matplotlib, bag writers, which may
    create a file or a folder there).  The path lies in a private temporary folder and keeps the
    target's name, so format detection by extension still works.
    """
    target = check_output_path(path)
    with atomic_outputs() as outputs:
        folder = outputs.temporary(target)
        try:
            folder.mkdir(mode=0o700)
            temporary = folder / target.name
            yield temporary
            if not temporary.exists():
                raise OutputError(target, "the writer produced no output")
        except OSError as exc:
            raise _write_error(target, exc) from None
        outputs.stage(temporary, target)


@contextlib.contextmanager
def atomic_directory(path: str | os.PathLike[str]) -> Iterator[Path]:
    """Build a whole output folder in a temporary folder and move it into place at the end.

    An existing folder at ``path`` is replaced only once the new one is complete.  The folder
    gets the permissions the umask allows.
    """
    target = check_output_folder(path)
    with atomic_outputs() as outputs:
        folder = outputs.temporary(target)
        try:
            folder.mkdir(mode=0o777)
            # what is written into the folder is part of it, not an output of the set: those
            # writes rename into the folder at once (the report reads its figures back)
            token = _CURRENT.set(None)
            try:
                yield folder
            finally:
                _CURRENT.reset(token)
        except OSError as exc:
            raise _write_error(target, exc) from None
        outputs.stage(folder, target)


def _swap_into_place(new: Path, target: Path) -> None:
    """Rename ``new`` onto ``target``; an existing directory there is moved aside first and
    removed only once the new one is in place (so a failed rename keeps the old output).
    Called with SIGINT held back (`OutputSet.commit`): no interrupt between the two renames."""
    if not (target.is_dir() and not target.is_symlink()):
        os.replace(new, target)
        return
    aside = _temporary_name(target, kind="old.")
    try:
        aside.mkdir(mode=0o700)
        os.replace(target, aside / "previous")
        try:
            os.replace(new, target)
        except BaseException:  # the rename failed: put the old output back
            os.replace(aside / "previous", target)
            raise
    finally:
        shutil.rmtree(aside, ignore_errors=True)


def _write_error(target: Path, exc: OSError) -> OutputError:
    return OutputError(target, f"cannot write: {exc.strerror or exc}")
