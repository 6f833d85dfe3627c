"""The ``Examples`` epilog of every ``--help``: commands that run as written inside
``sample_logs/`` (of the source tree, or a copy of it); tests/cli/test_help_examples.py runs each
one there."""

from __future__ import annotations

#: First line of every examples block (the test finds the examples after it).
HEADING = "Examples (run inside lcest's sample_logs/ folder, or a copy of it):"


def examples(*commands: str) -> str:
    """An epilog listing ``commands``, one per line, kept as written (click's ``\\b``)."""
    return "\b\n" + HEADING + "\n" + "\n".join(f"  {command}" for command in commands)
