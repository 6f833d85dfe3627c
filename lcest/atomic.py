"""Atomic output files: write to a temporary file beside the target, rename when complete.

On any error (or KeyboardInterrupt) the temporary file is removed and an existing target is left
untouched, so a reader of the output folder never sees a half-written file.
"""

from __future__ import annotations

import contextlib
import os
import shutil
import sys
import tempfile
from collections.abc import Iterator
from pathlib import Path
from typing import IO, Any

from lcest.errors import OutputError


def _current_umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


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


@contextlib.contextmanager
def atomic_open(
    path: str | os.PathLike[str], mode: str = "w", **kwargs: Any
) -> Iterator[IO[Any]]:
    """Open ``path`` for writing through a temporary file renamed into place on success.

    ``path == "-"`` writes to stdout instead (text or binary following ``mode``).
    """
    if os.fspath(path) == "-":
        stream: IO[Any] = sys.stdout.buffer if "b" in mode else sys.stdout
        yield stream
        stream.flush()
        return
    target = check_output_path(path)
    try:
        fd, tmp_name = tempfile.mkstemp(prefix=f".{target.name}.", suffix=".tmp", dir=target.parent)
    except OSError as exc:
        raise _write_error(target, exc) from None
    try:
        # mkstemp creates the file private (0600); an output is meant to be shared like any
        # file the user writes, so give it the permissions the umask allows.
        os.chmod(fd, 0o666 & ~_current_umask())
        with os.fdopen(fd, mode, **kwargs) as handle:
            yield handle
            handle.flush()
            os.fsync(handle.fileno())
        os.replace(tmp_name, target)
    except OSError as exc:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp_name)
        raise _write_error(target, exc) from None
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp_name)
        raise


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike[str]) -> Iterator[Path]:
    """Yield a temporary path beside ``path``; it is renamed onto ``path`` if the block succeeds.

    For writers that want a file name rather than a handle (matplotlib, bag writers).  The
    temporary name keeps the target's suffix so format detection by extension still works.
    """
    target = check_output_path(path)
    try:
        tmp_dir = Path(tempfile.mkdtemp(prefix=f".{target.name}.", dir=target.parent))
    except OSError as exc:
        raise _write_error(target, exc) from None
    tmp_path = tmp_dir / target.name
    try:
        yield tmp_path
        if not tmp_path.exists():
            raise OutputError(target, "the writer produced no output")
        _swap_into_place(tmp_path, target)
    except OSError as exc:
        raise _write_error(target, exc) from None
    finally:
        shutil.rmtree(tmp_dir, ignore_errors=True)


@contextlib.contextmanager
def atomic_directory(path: str | os.PathLike[str]) -> Iterator[Path]:
    """Build a whole output folder in a temporary folder and move it into place at the end.

    An existing folder at ``path`` is replaced only once the new one is complete.
    """
    target = check_output_folder(path)
    parent = target.parent if str(target.parent) else Path(".")
    try:
        tmp_dir = Path(tempfile.mkdtemp(prefix=f".{target.name}.", dir=parent))
        tmp_dir.chmod(0o777 & ~_current_umask())
    except OSError as exc:
        raise _write_error(target, exc) from None
    try:
        yield tmp_dir
        _swap_into_place(tmp_dir, target)
    except OSError as exc:
        raise _write_error(target, exc) from None
    finally:
        shutil.rmtree(tmp_dir, ignore_errors=True)


def _swap_into_place(new: Path, target: Path) -> None:
    """Rename ``new`` onto ``target``; an existing directory there is moved aside first and
    removed only once the new one is in place (so a failed rename keeps the old output)."""
    if not (target.is_dir() and not target.is_symlink()):
        os.replace(new, target)
        return
    aside = Path(tempfile.mkdtemp(prefix=f".{target.name}.old.", dir=target.parent))
    os.replace(target, aside / "previous")
    try:
        os.replace(new, target)
    except BaseException:  # OSError or Ctrl-C during the rename: put the old output back
        os.replace(aside / "previous", target)
        raise
    finally:
        shutil.rmtree(aside, ignore_errors=True)


def _write_error(target: Path, exc: OSError) -> OutputError:
    return OutputError(target, f"cannot write: {exc.strerror or exc}")
