"""A face and a capsule contact on a small URDF arm (not the PUMA) recover their true parameters.

The arm: joint1 about z, joint2 about y (6 cm off the joint-1 axis), joint3 about y (elbow),
links along x.  A face on the forearm (link3) presses against a point; the forearm's capsule
rolls sideways and pivots over another point.  Two joints are swept and the third keeps the
contact, so each log explores a two-parameter family of contact poses.  Three seeded logs each
at different start configurations; the ruler geometry is millimetres and degrees off.  Every
parameter the data determine must be within 3 of its reported std of the truth.
"""

from __future__ import annotations

import math
from pathlib import Path

import pytest
from lcest.calib.calibrate import CalibrationOptions, calibrate
from lcest.calib.sessions import session_from_joint_log

from lcest.geometry import load_geometry
from lcest.jointlog import JointLog, LogSource
from lcest.simulate import SimulationOptions, simulate, truth_from_dict

URDF = """<?xml version="1.0"?>
<robot name="arm3">
  <link name="base"/>
  <link name="link1"/>
  <link name="link2"/>
  <link name="link3"/>
  <joint name="joint1" type="revolute">
    <parent link="base"/><child link="link1"/>
    <origin xyz="0 0 0.3" rpy="0 0 0"/><axis xyz="0 0 1"/>
    <limit lower="-3" upper="3" effort="10" velocity="1"/>
  </joint>
  <joint name="joint2" type="revolute">
    <parent link="link1"/><child link="link2"/>
    <origin xyz="0.06 0 0.1" rpy="0 0 0"/><axis xyz="0 1 0"/>
    <limit lower="-3" upper="3" effort="10" velocity="1"/>
  </joint>
  <joint name="joint3" type="revolute">
    <parent link="link2"/><child link="link3"/>
    <origin xyz="0.4 0 0" rpy="0 0 0"/><axis xyz="0 1 0"/>
    <limit lower="-3" upper="3" effort="10" velocity="1"/>
  </joint>
</robot>
"""

FACE_TRUE = "{type: face, point: [0.15, 0.0, 0.03], normal: [0, 0, 1]}"
FACE_RULER = "{type: face, point: [0.15, 0.0, 0.036], normal: [0.035, -0.02, 1]}"
CAPSULE_TRUE = (
    "{type: capsule, point: [0.02, 0, 0], direction: [1, 0, 0], length: 0.3, radius: 0.05}"
)
CAPSULE_RULER = (
    "{type: capsule, point: [0.02, 0.004, -0.005], direction: [1, 0.03, 0.02], length: 0.3, "
    "radius: 0.045}"
)


def geometry(folder: Path, name: str, face: str, capsule: str) -> Path:
    path = folder / name
    path.write_text(
        "lcest: 1\nrobot: arm3.urdf\ncontacts:\n"
        f"  - name: pad\n    link: link3\n    shape: {face}\n    environment: point\n"
        "    prior: {point: 0.01, direction_deg: 3}\n"
        f"  - name: forearm\n    link: link3\n    shape: {capsule}\n    environment: point\n"
        "    prior: {point: 0.01, direction_deg: 3, radius: 0.01}\n"
    )
    return path


FACE_LOGS = [  # start values, swept joints (offset ranges, rad); joint3 keeps the contact
    ({"joint1": 0.0, "joint2": 0.3, "joint3": -0.9}, {"joint1": [-0.4, 0.4], "joint2": [-0.2, 0.2]}),
    ({"joint1": 0.8, "joint2": 0.5, "joint3": -1.3}, {"joint1": [-0.4, 0.4], "joint2": [-0.2, 0.2]}),
    ({"joint1": -0.7, "joint2": 0.1, "joint3": -0.5}, {"joint1": [-0.4, 0.4], "joint2": [-0.2, 0.2]}),
]
CAPSULE_LOGS = [  # the forearm rolls sideways (joint1) and pivots (joint2); joint3 follows
    ({"joint1": 0.0, "joint2": 0.4, "joint3": 0.3}, {"joint1": [-0.06, 0.06], "joint2": [-0.2, 0.2]}),
    ({"joint1": 1.0, "joint2": 0.6, "joint3": 0.2}, {"joint1": [-0.06, 0.06], "joint2": [-0.2, 0.2]}),
    ({"joint1": -0.9, "joint2": 0.2, "joint3": 0.5}, {"joint1": [-0.06, 0.06], "joint2": [-0.2, 0.2]}),
]
#: Where along the forearm each capsule log touches (link3 x, metres), so tilts are seen too.
CAPSULE_ALONG = [0.1, 0.28, 0.18]


def sessions_for(folder: Path, contact: str, logs: list[tuple[dict, dict]], solve: str,
                 touches: list[dict]) -> list[object]:
    true = load_geometry(folder / "true.yaml")
    ruler = load_geometry(folder / "ruler.yaml")
    out = []
    for k, (start, sweep) in enumerate(logs):
        truth = truth_from_dict({"lcest": 1, "sessions": [{
            "name": f"{contact}{k}", "contact": contact, "environment": {"touch": touches[k]},
            "motion": {"start": start, "sweep": sweep, "solve": [solve], "cycles": 2},
        }]})
        sim = simulate(true, truth, SimulationOptions(samples=800, noise_deg=0.02, seed=10 + k))
        joint_log = JointLog(
            stamps_ns=sim.stamps_ns, joint_names=sim.joint_names, position=sim.position,
            velocity=None, effort=None, source=LogSource(path=f"{contact}{k}", format="csv"),
        )
        out.append(session_from_joint_log(joint_log, ruler, name=f"{contact}{k}",
                                          contacts=[contact]))
    return out


@pytest.fixture(scope="module")
def arm(tmp_path_factory: pytest.TempPathFactory) -> Path:
    folder = tmp_path_factory.mktemp("arm3")
    (folder / "arm3.urdf").write_text(URDF)
    geometry(folder, "true.yaml", FACE_TRUE, CAPSULE_TRUE)
    geometry(folder, "ruler.yaml", FACE_RULER, CAPSULE_RULER)
    return folder


def true_offsets(model: object, true_shape: object) -> dict[str, float]:
    """The true shape expressed in the ruler's parametrisation (offsets from nominal)."""
    from lcest.shapes import Capsule, Face

    m = model  # a ShapeModel
    nominal = m.nominal  # type: ignore[attr-defined]
    e1, e2 = m.e1, m.e2  # type: ignore[attr-defined]
    if isinstance(true_shape, Face):
        n0, n = nominal.normal, true_shape.normal
        return {
            "offset": float(n @ (true_shape.point - nominal.point) / (n @ n0)),
            f"normal.{m.names[1].split('.')[1]}": float(n @ e1 / (n @ n0)),  # type: ignore[attr-defined]
            f"normal.{m.names[2].split('.')[1]}": float(n @ e2 / (n @ n0)),  # type: ignore[attr-defined]
        }
    assert isinstance(true_shape, Capsule)
    u0, u = nominal.direction, true_shape.direction
    # the true axis crosses the plane through the nominal point perpendicular to u0 here:
    t = float((nominal.point - true_shape.point) @ u0 / (u @ u0))
    crossing = true_shape.point + t * u
    names = m.names  # type: ignore[attr-defined]
    return {
        names[0]: float((crossing - nominal.point) @ e1),
        names[1]: float((crossing - nominal.point) @ e2),
        names[2]: float(u @ e1 / (u @ u0)),
        names[3]: float(u @ e2 / (u @ u0)),
        "radius": true_shape.radius - nominal.radius,
    }


@pytest.mark.parametrize(
    ("contact", "logs", "solve", "touches"),
    [
        ("pad", FACE_LOGS, "joint3", [{}] * 3),
        ("forearm", CAPSULE_LOGS, "joint3",
         [{"link_point": [x, 0.0, 0.08]} for x in CAPSULE_ALONG]),
    ],
)
def test_shape_recovered_within_three_std(
    arm: Path, contact: str, logs: list[tuple[dict, dict]], solve: str, touches: list[dict]
) -> None:
    sessions = sessions_for(arm, contact, logs, solve, touches)
    ruler = load_geometry(arm / "ruler.yaml")
    true = load_geometry(arm / "true.yaml")
    spec = ruler.contact(contact)
    result = calibrate([spec], sessions, [], CalibrationOptions(leave_one_out=False))  # type: ignore[arg-type]
    assert result.converged
    truth = true_offsets(result.shapes[0], true.contact(contact).shape)
    checked = 0
    for p in result.parameters:
        if not p.free or p.held:
            continue
        error = p.offset - truth[p.name]
        assert abs(error) < 3 * p.std, (p.name, p.offset, truth[p.name], p.std)
        checked += 1
    assert checked >= 3
    ruler_error = math.sqrt(sum(v * v for v in truth.values()))
    calibrated_error = math.sqrt(sum(
        (p.offset - truth[p.name]) ** 2 for p in result.parameters if p.free and not p.held
    ))
    assert calibrated_error < 0.2 * ruler_error
    for log in result.logs:
        assert log.rms_after < log.rms_before
