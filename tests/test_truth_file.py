"""A truth file is validated like a geometry file: did-you-mean for keys, shapes checked by the
geometry file's own parser, ``package://`` mesh files resolved through package_dirs."""

from __future__ import annotations

from pathlib import Path

import pytest
import yaml

from lcest.errors import GeometryError
from lcest.simulate import load_truth

SESSION = {
    "contact": "forearm_edge",
    "environment": {"point": [0.6, -0.2, 0.7]},
    "motion": {"start": {"joint2": 0.3, "joint3": -1.9}, "sweep": {"joint2": [-0.1, 0.1]}},
}


def _write(folder: Path, document: dict) -> Path:
    path = folder / "truth.yaml"
    path.write_text(yaml.safe_dump(document))
    return path


def test_package_uris_resolve_through_the_truth_files_package_dirs(tmp_path: Path) -> None:
    mesh = tmp_path / "robots" / "arm_description" / "meshes" / "forearm.stl"
    mesh.parent.mkdir(parents=True)
    mesh.write_text("solid empty\nendsolid empty\n")
    session = dict(SESSION, shape={"type": "mesh",
                                   "file": "package://arm_description/meshes/forearm.stl",
                                   "scale": 0.001})
    truth = load_truth(_write(tmp_path, {"lcest": 1, "package_dirs": ["robots"],
                                         "sessions": [session]}))
    shape = truth.sessions[0].shape
    assert shape is not None and Path(shape.file) == mesh.resolve()  # not "package:/..."
    # the geometry file's package_dirs serve too
    plain = _write(tmp_path, {"lcest": 1, "sessions": [session]})
    assert Path(load_truth(plain, package_dirs=[tmp_path / "robots"]).sessions[0].shape.file) \
        == mesh.resolve()
    with pytest.raises(GeometryError, match=r"mesh package://arm_description/.* not found in "
                                            r"package_dirs"):
        load_truth(plain)


@pytest.mark.parametrize("edit,message", [
    (lambda d: d["sessions"][0].update(enviroment=d["sessions"][0].pop("environment")),
     r"sessions\[0\]\.enviroment: unknown key \(did you mean environment\?\)"),
    (lambda d: d.update(start_tim=0.0), r"start_tim: unknown key \(did you mean start_time\?\)"),
    (lambda d: d["sessions"][0].update(shape={"type": "egde", "point": [0, 0, 0]}),
     r"sessions\[0\]\.shape\.type: unknown shape type 'egde' \(did you mean edge\?\)"),
    (lambda d: d["sessions"][0].update(shape={"type": "edge", "point": [0, 0, 0],
                                              "directon": [0, 0, 1]}),
     r"sessions\[0\]\.shape\.directon: unknown key \(did you mean direction\?\)"),
])
def test_truth_keys_get_did_you_mean(tmp_path: Path, edit, message) -> None:
    document = {"lcest": 1, "sessions": [dict(SESSION)]}
    edit(document)
    with pytest.raises(GeometryError, match=message) as info:
        load_truth(_write(tmp_path, document))
    assert str(info.value).startswith(str(tmp_path / "truth.yaml"))
