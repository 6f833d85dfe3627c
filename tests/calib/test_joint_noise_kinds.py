"""Calibrate's joint noise per kind on a Cartesian stage with a wrist (tests/calib/test_mesh_box.py).

One variance for revolute (rad) and prismatic (m) joints together read 0.0016 deg on this stage
at 0.02 deg and 0.02 mm, so the revolute part of the bias came out ~150 times too small.  Each
kind must come back within 15 % (three logs of 2400 samples: the spread over seeds was 3-4 %).
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from lcest.calib import calibrate as calibrate_module
from lcest.calib.bias import BiasEstimate
from lcest.calib.calibrate import CalibrationOptions, calibrate

from lcest.geometry import load_geometry
from lcest.simulate import SimulationOptions, simulate, truth_from_dict

from .test_mesh_box import (
    FACES,
    HALF,
    RULER_RPY,
    RULER_XYZ,
    THREE_FACES,
    TRUE_RPY,
    TRUE_XYZ,
    sessions_of,
    write_box_stl,
    write_geometry,
)

SAMPLES = 2400
NOISE = 0.02  # deg on the wrist, mm on the stage


@pytest.fixture(scope="module")
def box_stage(tmp_path_factory: pytest.TempPathFactory, stage_urdf: str) -> Path:
    folder = tmp_path_factory.mktemp("stage_noise")
    (folder / "stage.urdf").write_text(stage_urdf)
    write_box_stl(folder / "box.stl", HALF)
    write_geometry(folder, "box_true.yaml", "box", TRUE_XYZ, TRUE_RPY)
    write_geometry(folder, "box_ruler.yaml", "box", RULER_XYZ, RULER_RPY)
    return folder


def test_revolute_and_prismatic_noise_recovered(
    box_stage: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    seen: list[BiasEstimate] = []
    original = calibrate_module.eiv_bias

    def keep(*args: object, **kwargs: object) -> BiasEstimate | None:
        found = original(*args, **kwargs)  # type: ignore[arg-type]
        if found is not None:
            seen.append(found)
        return found

    monkeypatch.setattr(calibrate_module, "eiv_bias", keep)
    true = load_geometry(box_stage / "box_true.yaml")
    ruler = load_geometry(box_stage / "box_ruler.yaml")
    logs = []
    for k, (face, start) in enumerate(THREE_FACES):
        centre, sweep, solve = FACES[face]
        point = np.array(centre) + [start.get(axis, 0.0) for axis in "xyz"]
        truth = truth_from_dict({"lcest": 1, "sessions": [{
            "name": f"{face}{k}", "environment": {"point": point.tolist()},
            "motion": {"start": start, "sweep": sweep, "solve": [solve], "cycles": 2},
        }]})
        logs.append(simulate(true, truth, SimulationOptions(samples=SAMPLES, noise_deg=NOISE,
                                                            seed=900 + k)))
    result = calibrate(list(ruler.contacts), sessions_of(box_stage, "box", logs), [],
                       CalibrationOptions(leave_one_out=False))
    # the result and its report carry both kinds: revolute (rad) and prismatic (m)
    assert math.degrees(result.joint_noise["tool"]) == pytest.approx(NOISE, rel=0.15)
    assert result.joint_noise_prismatic["tool"] * 1e3 == pytest.approx(NOISE, rel=0.15)
    from lcest.calib.report import render_text, result_document

    assert " mm" in render_text(result).split("joint noise", 1)[1].splitlines()[0]
    assert result_document(result, None)["calibration"]["joint_noise_mm"]["tool"] == pytest.approx(
        NOISE, rel=0.15
    )
    found = seen[-1]
    assert set(found.revolute) == {"rx", "ry", "rz"}
    assert set(found.joints) - set(found.revolute) == {"x", "y", "z"}
    assert math.degrees(found.joint_std["tool"]) == pytest.approx(NOISE, rel=0.15)
    assert found.prismatic_std["tool"] * 1e3 == pytest.approx(NOISE, rel=0.15)
