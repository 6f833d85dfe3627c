"""Reference files are checked against the contacts they refer to."""

from __future__ import annotations

from pathlib import Path

import pytest
from lcest.calib.reference import load_references

from lcest.errors import GeometryError

REFERENCE = (
    "lcest: 1\nreferences:\n  - log: a.csv\n    contact: {contact}\n"
    "    point: [0.1, 0.2, 0.3]\n    std: 0.002\n"
)


def test_a_reference_point_on_a_plane_contact_is_refused(tmp_path: Path) -> None:
    ref = tmp_path / "ref.yaml"
    ref.write_text(REFERENCE.format(contact="probe"))
    with pytest.raises(GeometryError, match=r"references\[0\]\.contact: probe touches a plane"):
        load_references(ref, ["a.csv"], ["probe"], {"probe": "plane"})


def test_a_reference_point_on_a_point_contact_is_loaded(tmp_path: Path) -> None:
    ref = tmp_path / "ref.yaml"
    ref.write_text(REFERENCE.format(contact="edge"))
    (loaded,) = load_references(ref, ["a.csv"], ["edge"], {"edge": "point"})
    assert loaded.contact == "edge" and loaded.log == "a.csv"
    assert loaded.point.tolist() == [0.1, 0.2, 0.3] and loaded.std == 0.002
