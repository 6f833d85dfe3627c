"""Shared fixtures: where the real third-party logs are, and a CLI runner."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
REAL_LOGS = Path(os.environ.get("LCEST_REAL_LOGS", REPO.parent / "shared" / "real_logs"))


@pytest.fixture(scope="session")
def real_logs() -> Path:
    """``../shared/real_logs`` beside the checkout.

    Absent on a user's fresh clone: the tests that need it skip.  With ``CI=true`` absence is a
    failure, so CI can never pass by skipping them.
    """
    if not REAL_LOGS.is_dir():
        if os.environ.get("CI", "").lower() == "true":
            pytest.fail(f"real logs folder {REAL_LOGS} is missing on CI")
        pytest.skip(f"real logs folder {REAL_LOGS} not present (see shared/real_logs/MANIFEST.md)")
    return REAL_LOGS




class CliResult:
    """Outcome of one ``lcest`` invocation."""

    def __init__(self, exit_code: int, stdout: str, stderr: str) -> None:
        self.exit_code = exit_code
        self.stdout = stdout
        self.stderr = stderr

    def __repr__(self) -> str:
        return f"CliResult(exit={self.exit_code}, stdout={self.stdout[:300]!r}, stderr={self.stderr[:300]!r})"


@pytest.fixture
def run_cli():
    """Run ``lcest ARGS`` in-process through the real entry point (exit-code mapping included)."""
    import io
    import sys

    from lcest.cli.main import main

    def run(*args: object, stdin: str | None = None) -> CliResult:
        out = io.TextIOWrapper(io.BytesIO(), encoding="utf-8", newline="")
        err = io.StringIO()
        saved = sys.stdout, sys.stderr, sys.stdin
        sys.stdout, sys.stderr = out, err
        if stdin is not None:
            sys.stdin = io.TextIOWrapper(io.BytesIO(stdin.encode()), encoding="utf-8")
        try:
            main([str(a) for a in args])
            code = 0
        except SystemExit as exc:
            code = int(exc.code or 0)
        finally:
            sys.stdout, sys.stderr, sys.stdin = saved
        out.flush()
        return CliResult(code, out.buffer.getvalue().decode("utf-8"), err.getvalue())

    return run
