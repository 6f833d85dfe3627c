"""Reference files: independently measured environment points for some logs (world, metres).

::

    lcest: 1
    references:
      - log: session_ref.csv       # as given on the command line, or its file name
        contact: forearm_edge      # optional when the geometry has one contact
        point: [0.61, -0.19, 0.55]
        std: 0.002
"""

from __future__ import annotations

import math
import os
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np
from lcest.calib.problem import ReferencePoint

from lcest.errors import GeometryError
from lcest.geometry import load_yaml_file

_TOP_KEYS = ("lcest", "references")
_ENTRY_KEYS = ("log", "contact", "point", "std")


def load_references(
    path: str | os.PathLike[str], logs: Sequence[str], contacts: Sequence[str],
    environments: Mapping[str, str] | None = None,
) -> list[ReferencePoint]:
    """Load and check a reference file against the logs and contacts of this calibration.

    Each entry's ``log`` must match one log by the path given or by file name; its ``contact``
    must be one of ``contacts`` and, when ``environments`` (contact -> environment kind) is
    given, touch a point (a measured point says nothing definite about a plane or a line).  Any
    problem is a GeometryError naming the key.
    """
    file = Path(path)
    document = load_yaml_file(file, "reference")
    for key in document:
        if key not in _TOP_KEYS:
            raise GeometryError(file, f"{key}: unknown key; expected one of {', '.join(_TOP_KEYS)}")
    entries = document.get("references")
    if not isinstance(entries, list) or not entries:
        raise GeometryError(file, "references: expected a non-empty list of reference points")
    out: list[ReferencePoint] = []
    seen: set[tuple[str, str]] = set()
    for i, entry in enumerate(entries):
        where = f"references[{i}]"
        if not isinstance(entry, dict):
            raise GeometryError(file, f"{where}: expected a mapping with log, point and std")
        for key in entry:
            if key not in _ENTRY_KEYS:
                raise GeometryError(
                    file, f"{where}.{key}: unknown key; expected one of {', '.join(_ENTRY_KEYS)}"
                )
        for key in ("log", "point", "std"):
            if key not in entry:
                raise GeometryError(file, f"{where}.{key}: missing")
        log = _match_log(file, where, entry["log"], logs)
        contact = entry.get("contact")
        if contact is None:
            if len(contacts) != 1:
                raise GeometryError(
                    file, f"{where}.contact: missing; the geometry has {', '.join(contacts)}"
                )
            contact = contacts[0]
        if contact not in contacts:
            raise GeometryError(
                file, f"{where}.contact: {contact!r} is not a calibrated contact; "
                f"expected one of {', '.join(contacts)}",
            )
        kind = (environments or {}).get(contact, "point")
        if kind != "point":
            raise GeometryError(
                file, f"{where}.contact: {contact} touches a {kind}; a reference point needs a "
                "contact against a point environment",
            )
        point = entry["point"]
        if (
            not isinstance(point, list)
            or len(point) != 3
            or not all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in point)
            or not all(math.isfinite(float(v)) for v in point)
        ):
            raise GeometryError(file, f"{where}.point: expected 3 finite numbers (metres)")
        std = entry["std"]
        if isinstance(std, bool) or not isinstance(std, (int, float)) or not (
            math.isfinite(float(std)) and float(std) > 0
        ):
            raise GeometryError(file, f"{where}.std: expected a positive number (metres)")
        if (log, contact) in seen:
            raise GeometryError(file, f"{where}: a second reference for {log} / {contact}")
        seen.add((log, contact))
        out.append(ReferencePoint(log, contact, np.array(point, dtype=np.float64), float(std)))
    return out


def _match_log(file: Path, where: str, written: object, logs: Sequence[str]) -> str:
    if not isinstance(written, str):
        raise GeometryError(file, f"{where}.log: expected a log file name")
    for log in logs:
        if written == log:
            return log
    by_name = [log for log in logs if Path(log).name == Path(written).name]
    if len(by_name) == 1:
        return by_name[0]
    if len(by_name) > 1:
        raise GeometryError(
            file, f"{where}.log: {written!r} matches several logs ({', '.join(by_name)}); "
            "give the path as on the command line",
        )
    raise GeometryError(
        file, f"{where}.log: {written!r} is not one of the calibrated logs "
        f"({', '.join(logs)})",
    )
