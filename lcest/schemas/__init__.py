"""JSON Schemas (draft 2020-12) of lcest's JSON outputs, one file per command.

``estimate.json``: the estimate document (``--json``, ``-o``, a report folder's report.json), a
``--jsonl`` line and a ``--follow`` line; ``calibrate.json``: ``calibrate --json`` and its
report.json; ``info.json``: ``info --json``.  The ``lcest`` key of every output is the schema
version; a breaking change bumps it.  ``lcest schema NAME`` prints one.
"""

from __future__ import annotations

import json
from importlib.resources import files
from typing import Any

#: Commands with a published schema.
SCHEMAS = ("estimate", "calibrate", "info")


def schema_text(name: str) -> str:
    """The schema file of command ``name`` (one of `SCHEMAS`), as text."""
    if name not in SCHEMAS:
        raise ValueError(f"no schema {name!r}; expected one of {', '.join(SCHEMAS)}")
    return (files("lcest.schemas") / f"{name}.json").read_text(encoding="utf-8")


def load_schema(name: str) -> dict[str, Any]:
    """The schema of command ``name``, parsed."""
    document: dict[str, Any] = json.loads(schema_text(name))
    return document
