"""Entry point: the click group, logging set-up and the one place errors become exit codes.

Exit codes: 0 success; 1 bad input or runtime failure (one ``lcest: error:`` line, no traceback
unless ``--debug``); 2 usage error (click); 3 the run finished but its quality gate failed.
"""

from __future__ import annotations

import contextlib
import logging
import os
import sys
from collections.abc import Sequence
from typing import Any

import click
from lcest.cli.examples import examples
from lcest.cli.options import cli_setting

from lcest import __version__
from lcest.errors import LcestError, spelling

EXIT_OK = 0
EXIT_ERROR = 1
EXIT_USAGE = 2
EXIT_QUALITY = 3


#: Longest message line on stderr, not counting the folders of the file it names (a test's
#: temporary folder is not the message's fault); longer details belong in the report (and -v).
MAX_MESSAGE = 400


class QualityGateFailed(Exception):
    """Raised by a command whose output is written but whose quality gate failed (exit 3).

    ``reason`` is one reason or a sequence of them; the message names the first and counts the
    rest (the report and the JSON ``quality_gate`` list every one).
    """

    def __init__(self, reason: str | Sequence[str], *, where: str = "the report") -> None:
        reasons = [reason] if isinstance(reason, str) else list(reason)
        self.reasons = reasons
        self.reason = reasons[0] if len(reasons) == 1 else (
            f"{reasons[0]} (and {len(reasons) - 1} more: see {where})")
        super().__init__(self.reason)


def short_message(message: str, limit: int = MAX_MESSAGE) -> str:
    """``message`` on one line of at most ``limit`` characters: when longer, its middle is cut
    (the start names the file and the problem, the end says what to do) and the full text goes
    to the log at info level (``-v``)."""
    line = " ".join(message.split())
    if len(_without_folders(line)) <= limit:
        return line
    limit += len(line) - len(_without_folders(line))
    logging.getLogger("lcest.cli").info("full message: %s", line)
    # keep the start (the file and the problem) and the end (what to do), cut the middle
    tail = line[-90:].lstrip()
    return line[: limit - len(tail) - 5].rstrip(" ,;") + " ... " + tail


def _without_folders(line: str) -> str:
    """``line`` with each absolute path that exists cut to its file name (what length counts)."""
    import re

    return re.sub(r"(?<![\w:])/[^\s:;,()'\"]+",
                  lambda m: os.path.basename(m.group(0)) if os.path.exists(m.group(0))
                  else m.group(0), line)


class _Formatter(logging.Formatter):
    def format(self, record: logging.LogRecord) -> str:
        level = record.levelname.lower()
        return f"lcest: {level}: {record.getMessage()}"


def _setup_logging(verbose: int, quiet: bool) -> None:
    level = logging.ERROR if quiet else (logging.WARNING, logging.INFO, logging.DEBUG)[
        min(verbose, 2)
    ]
    handler = logging.StreamHandler(sys.stderr)
    handler.setFormatter(_Formatter())
    root = logging.getLogger("lcest")
    root.handlers[:] = [handler]
    root.setLevel(level)
    root.propagate = False


@click.group(
    context_settings={"help_option_names": ["-h", "--help"], "max_content_width": 100},
    epilog=examples("lcest estimate puma_e.mcap --geometry puma_true.yaml --json",
                    "lcest estimate --help"),
)
@click.version_option(__version__, prog_name="lcest")
@click.option("-v", "--verbose", count=True, help="More log output on stderr (-vv for debug).")
@click.option("-q", "--quiet", is_flag=True, help="Only errors on stderr.")
@click.option("--debug", is_flag=True, help="Show tracebacks for errors.")
@click.pass_context
def cli(ctx: click.Context, verbose: int, quiet: bool, debug: bool) -> None:
    """Find where a robot's links touch the world from its logged joint angles."""
    _setup_logging(verbose, quiet)
    ctx.ensure_object(dict)
    ctx.obj["debug"] = debug


def _register() -> None:
    from lcest.cli import commands

    for command in commands.ALL:
        cli.add_command(command)


def _error_line(message: str) -> None:
    click.echo(short_message(f"lcest: error: {message}"), err=True)


#: Options of the group that users also type after the subcommand (`lcest estimate ... -q`).
_GLOBAL_FLAGS = frozenset({"-q", "--quiet", "-v", "-vv", "-vvv", "--verbose", "--debug"})


def _hoist_global_flags(args: list[str]) -> list[str]:
    """Move -q/-v/--debug written after the subcommand in front of it, where click expects them."""
    if "--" in args:
        head, tail = args[: args.index("--")], args[args.index("--"):]
    else:
        head, tail = args, []
    flags = [a for a in head if a in _GLOBAL_FLAGS]
    return flags + [a for a in head if a not in _GLOBAL_FLAGS] + tail


def main(argv: list[str] | None = None) -> Any:
    """Run the CLI and map every outcome to an exit code (used by the console script)."""
    args = _hoist_global_flags(list(sys.argv[1:] if argv is None else argv))
    # lcest's matrices are small; BLAS threads only contend for cores (calibrate's SVDs ran many
    # times slower on a busy 2-core machine).  Before numpy loads; the user's setting wins.
    os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
    debug = "--debug" in args or os.environ.get("LCEST_DEBUG") == "1"
    _register()
    try:
        # make_context + invoke rather than cli.main: click.main turns KeyboardInterrupt into a
        # bare Abort (after printing a blank line), which would hide Ctrl-C's exit code 130.
        # library text (warnings, verdicts, reports) names settings as this CLI's flags
        with spelling(cli_setting), cli.make_context("lcest", list(args)) as ctx:
            cli.invoke(ctx)
    except click.exceptions.Exit as exc:
        return _exit(exc.exit_code)
    except click.ClickException as exc:
        exc.show()
        return _exit(exc.exit_code)
    except click.exceptions.Abort:
        _error_line("aborted")
        return _exit(EXIT_ERROR)
    except QualityGateFailed as exc:
        click.echo(short_message(f"lcest: quality gate failed: {exc.reason}"), err=True)
        return _exit(EXIT_QUALITY)
    except LcestError as exc:
        if debug:
            raise
        _error_line(exc.render(cli_setting))
        return _exit(EXIT_ERROR)
    except KeyboardInterrupt:
        _error_line("interrupted; no partial output was left behind")
        # a process of its own (argv None): no teardown after Ctrl-C; in-process callers get
        # SystemExit as for every other outcome
        return _exit(130) if argv is not None else _exit_now(130)
    except BrokenPipeError:
        # A closed pipe (`lcest ... | head`) is not an error of ours; keep quiet.
        sys.stderr.close()
        return _exit(EXIT_OK)
    except Exception as exc:  # the last line of defence: one line, never a traceback
        if debug:
            raise
        _error_line(f"internal error: {type(exc).__name__}: {exc}; rerun with --debug and report it")
        return _exit(EXIT_ERROR)
    return _exit(EXIT_OK)


def _exit(code: int | None) -> Any:
    sys.exit(code or 0)


def _exit_now(code: int) -> Any:
    """Exit at once, skipping the interpreter's teardown: after a Ctrl-C that teardown could
    end the process by SIGINT itself (exit status -2, not 130; seen under load with
    ``python -m``, the run's outputs already removed or complete).  The streams are flushed."""
    for stream in (sys.stdout, sys.stderr):
        with contextlib.suppress(OSError, ValueError):
            stream.flush()
    os._exit(code)


if __name__ == "__main__":
    # ``python -m lcest.cli.main``: run the package's module, not this ``__main__`` copy, so that
    # the commands' ``QualityGateFailed`` (imported from lcest.cli.main) is the class caught here
    from lcest.cli.main import main as package_main

    package_main()
