"""lcest.simulate: the contact holds on every sample, noise and outliers are what was asked."""

from __future__ import annotations

import copy
import math
from pathlib import Path

import numpy as np
import pytest
import yaml

from lcest import simulate as sim
from lcest.errors import GeometryError, SolverError
from lcest.geometry import load_geometry
from lcest.simulate import SimulationOptions, load_truth, simulate, truth_from_dict

# Contacts simulated besides the forearm edge of the shared geometry (`forearm_edge_geometry`),
# between its face and probe (`forearm_face_and_probe`) and its capsule (`forearm_capsule`).
PUMA_MORE_CONTACTS = """\
  - name: ball_plane
    link: link6
    shape: {type: sphere, center: [0.0, 0.0, 0.1], radius: 0.03}
    environment: plane
  - name: ball_point
    link: link6
    shape: {type: sphere, center: [0.0, 0.0, 0.1], radius: 0.03}
    environment: point
  - name: forearm_bar
    link: link3
    shape: {type: edge, point: [0.06, -0.045, 0.0], direction: [0, 0, 1]}
    environment: line
  - name: probe_rail
    link: link6
    shape: {type: point, point: [0.0, 0.0, 0.1]}
    environment: line
  - name: forearm_box
    link: link3
    shape: {type: box, size: [0.12, 0.09, 0.43], origin: {xyz: [0, 0, 0.215]}}
    environment: point
"""

# Forearm about horizontal, pointing away from the base, edge on its underside (x3 points down).
FOREARM_START = {"joint1": 0.2, "joint2": 0.3, "joint3": -1.9}
# Wrist pointing down over a table in front of the robot.
PROBE_START = {"joint2": math.pi / 4, "joint3": math.pi, "joint5": math.pi / 4}

SLIDER_URDF = """\
<robot name="slider">
  <link name="base"/><link name="l1"/><link name="l2"/><link name="l3"/>
  <joint name="turn" type="revolute"><parent link="base"/><child link="l1"/>
    <origin xyz="0 0 0.5"/><axis xyz="0 0 1"/>
    <limit lower="-3" upper="3" effort="1" velocity="1"/></joint>
  <joint name="slide" type="prismatic"><parent link="l1"/><child link="l2"/>
    <origin xyz="0.2 0 0"/><axis xyz="1 0 0"/>
    <limit lower="-0.5" upper="0.5" effort="1" velocity="1"/></joint>
  <joint name="tilt" type="revolute"><parent link="l2"/><child link="l3"/>
    <origin xyz="0.1 0 0"/><axis xyz="0 1 0"/>
    <limit lower="-2" upper="2" effort="1" velocity="1"/></joint>
</robot>
"""

SLIDER_GEOMETRY = """\
lcest: 1
robot: slider.urdf
joint_names: {slider_joint: slide}
contacts:
  - name: tip
    link: l3
    shape: {type: point, point: [0.2, 0.0, 0.0]}
    environment: plane
"""


@pytest.fixture(scope="module")
def puma(tmp_path_factory, forearm_edge_geometry, forearm_face_and_probe, forearm_capsule):
    folder = tmp_path_factory.mktemp("puma")
    (folder / "geometry.yaml").write_text(
        forearm_edge_geometry + forearm_face_and_probe + PUMA_MORE_CONTACTS + forearm_capsule
    )
    return load_geometry(folder / "geometry.yaml")


@pytest.fixture(scope="module")
def slider(tmp_path_factory):
    folder = tmp_path_factory.mktemp("slider")
    (folder / "slider.urdf").write_text(SLIDER_URDF)
    (folder / "geometry.yaml").write_text(SLIDER_GEOMETRY)
    return load_geometry(folder / "geometry.yaml")


def _truth(**session) -> sim.Truth:
    return truth_from_dict(copy.deepcopy({"lcest": 1, "sessions": [session]}))


def _distances(geometry, simulated, *, clean=True) -> np.ndarray:
    """Contact distances from the other helper's model (lcest.solve), not from simulate's own."""
    from lcest.solve import signed_distances

    robot = geometry.robot
    values = simulated.model_values(robot, geometry.joint_names, clean=clean)
    rotations, translations = robot.frame_poses(simulated.spec.link,
                                                robot.q_from_joint_values(values))
    params = sim._environment_params(simulated.environment)
    return signed_distances(simulated.spec, rotations, translations, params)


CASES = {
    "edge-point": {"contact": "forearm_edge", "environment": {"touch": {"along": 0.25}},
                       "motion": {"start": FOREARM_START, "sweep": {"joint2": [-0.15, 0.15]},
                               "solve": ["joint3"]}},
    "face-point": {"contact": "forearm_face", "environment": {"touch": {"link_point": [0, 0, 0.3]}},
                       "motion": {"start": FOREARM_START, "sweep": {"joint2": [-0.15, 0.1]},
                               "solve": ["joint3"]}},
    "point-plane": {"contact": "probe", "environment": {"touch": {"normal": [0, 0, 1]}},
                        "motion": {"start": PROBE_START,
                                "sweep": {"joint1": [-0.3, 0.3], "joint5": [-0.2, 0.2]},
                                "solve": ["joint2", "joint3"], "cycles": 2}},
    "sphere-plane": {"contact": "ball_plane", "environment": {"touch": {"normal": [0, 0, 1]}},
                         "motion": {"start": PROBE_START, "sweep": {"joint1": [-0.3, 0.3]},
                                 "solve": ["joint3"]}},
    "sphere-point": {"contact": "ball_point",
                         "environment": {"touch": {"link_point": [0.0, 0.0, 0.2]}},
                         "motion": {"start": PROBE_START, "sweep": {"joint5": [-0.3, 0.3]},
                                 "solve": ["joint2", "joint3"]}},
    "edge-line": {"contact": "forearm_bar",
                  "environment": {"touch": {"along": 0.25, "direction": [0, 1, 0]}},
                  "motion": {"start": FOREARM_START, "sweep": {"joint2": [-0.15, 0.15]},
                             "solve": ["joint3"]}},
    "point-line": {"contact": "probe_rail", "environment": {"touch": {"direction": [0, 1, 0]}},
                   "motion": {"start": PROBE_START, "sweep": {"joint1": [-0.2, 0.2]},
                              "solve": ["joint2", "joint3"]}},
    # Box: solved through lcest.solve.signed_distances (simulate's generic path).
    "box-point": {"contact": "forearm_box",
                  "environment": {"touch": {"link_point": [0.1, 0.0, 0.25]}},
                  "motion": {"start": FOREARM_START, "sweep": {"joint2": [-0.1, 0.1]},
                             "solve": ["joint3"]}},
    "capsule-point": {"contact": "forearm_capsule",
                          "environment": {"touch": {"link_point": [0.1, 0.0, 0.2]}},
                          "motion": {"start": FOREARM_START, "sweep": {"joint2": [-0.1, 0.1]}}},
}


@pytest.mark.parametrize("case", list(CASES))
def test_contact_holds_on_every_sample_without_noise(puma, case):
    simulated = simulate(puma, _truth(**CASES[case]), SimulationOptions(samples=600, noise_deg=0))
    distances = _distances(puma, simulated)
    assert distances.shape == (600,)
    assert np.abs(distances).max() < 1e-9
    assert simulated.max_contact_error < 1e-9
    np.testing.assert_array_equal(simulated.position, simulated.clean_position)
    # The swept joints really swept their ranges, and the contact link moved.
    motion = CASES[case]["motion"]
    for joint, (low, high) in motion["sweep"].items():
        column = simulated.joint_names.index(joint)
        offsets = simulated.position[:, column] - simulated.position[0, column]
        assert offsets.min() == pytest.approx(low, abs=0.01 * (high - low))
        assert offsets.max() == pytest.approx(high, abs=0.01 * (high - low))
    solve = motion.get("solve")
    if solve is not None:
        fixed = [j for j in simulated.joint_names if j not in solve and j not in motion["sweep"]]
        for joint in fixed:
            assert np.ptp(simulated.position[:, simulated.joint_names.index(joint)]) == 0.0


def test_explicit_environment_start_is_moved_onto_the_contact(puma):
    touching = simulate(puma, _truth(**CASES["edge-point"]), SimulationOptions(samples=50,
                                                                             noise_deg=0))
    point = touching.environment.point
    # Same point given explicitly, start configuration 0.05 rad off in the solve joint.
    start = dict(FOREARM_START, joint3=FOREARM_START["joint3"] + 0.05)
    session = dict(CASES["edge-point"], environment={"point": point.tolist()},
                   motion=dict(CASES["edge-point"]["motion"], start=start))
    simulated = simulate(puma, _truth(**session), SimulationOptions(samples=50, noise_deg=0))
    assert np.abs(_distances(puma, simulated)).max() < 1e-9
    np.testing.assert_allclose(simulated.clean_position, touching.clean_position, atol=1e-9)


def test_prismatic_solve_joint_and_log_names(slider):
    truth = _truth(environment={"touch": {"normal": [1, 0, 1]}},
                   motion={"start": {"slider_joint": 0.1, "tilt": 0.2},
                           "sweep": {"tilt": [-0.3, 0.3]}, "solve": ["slide"]},
                   extra_joints={"gripper": 0.01})
    simulated = simulate(slider, truth, SimulationOptions(samples=300, noise_deg=0))
    assert simulated.joint_names == ("turn", "slider_joint", "tilt", "gripper")
    assert np.abs(_distances(slider, simulated)).max() < 1e-9
    assert np.ptp(simulated.position[:, 1]) > 0.01  # the slide really kept the contact
    np.testing.assert_array_equal(simulated.position[:, 3], 0.01)


def test_noise_matches_noise_deg_revolute_and_prismatic(puma, slider):
    noise_deg = 0.1
    simulated = simulate(puma, _truth(**CASES["edge-point"]),
                         SimulationOptions(samples=2000, noise_deg=noise_deg, seed=7))
    noise = simulated.position - simulated.clean_position
    np.testing.assert_allclose(noise.std(axis=0), math.radians(noise_deg), rtol=0.10)
    assert abs(noise.mean()) < 4 * math.radians(noise_deg) / math.sqrt(noise.size)
    truth = _truth(environment={"touch": {"normal": [1, 0, 1]}},
                   motion={"start": {"tilt": 0.2}, "sweep": {"tilt": [-0.3, 0.3]}})
    slid = simulate(slider, truth, SimulationOptions(samples=2000, noise_deg=noise_deg, seed=7))
    noise = slid.position - slid.clean_position
    # Prismatic joints: noise_deg millimetres.
    np.testing.assert_allclose(noise[:, 1].std(), noise_deg * 1e-3, rtol=0.10)
    np.testing.assert_allclose(noise[:, [0, 2]].std(axis=0), math.radians(noise_deg), rtol=0.10)


def test_seed_makes_it_reproducible(puma, tmp_path):
    truth = _truth(**CASES["edge-point"])
    options = SimulationOptions(samples=200, noise_deg=0.05, seed=3, outliers=0.05,
                                approach_s=0.5)
    paths = []
    for name, seed in (("a.csv", 3), ("b.csv", 3), ("c.csv", 4)):
        simulated = simulate(puma, truth, SimulationOptions(**{**options.__dict__, "seed": seed}))
        paths.append(sim.write_simulated(simulated, tmp_path / name))
    assert paths[0].read_bytes() == paths[1].read_bytes()
    assert paths[0].read_bytes() != paths[2].read_bytes()


def test_approach_outliers_and_stamps(puma):
    truth = truth_from_dict({"lcest": 1, "rate_hz": 50, "start_time": 1600000000.5,
                             "sessions": [CASES["face-point"]]})
    options = SimulationOptions(samples=400, noise_deg=0.0, outliers=0.05, approach_s=1.0, seed=1)
    simulated = simulate(puma, truth, options)
    n = 450
    assert simulated.stamps_ns.shape == (n,)
    assert simulated.stamps_ns[0] == 1_600_000_000_500_000_000
    np.testing.assert_array_equal(np.diff(simulated.stamps_ns), 20_000_000)
    assert simulated.in_contact.sum() == 400 and not simulated.in_contact[:50].any()
    clean = np.abs(_distances(puma, simulated))
    # Approach: starts APPROACH_DISTANCE-ish away, never touches, closes in monotonically.
    approach = clean[:50]
    assert approach.min() > 0 and approach[0] > 0.5 * sim.APPROACH_DISTANCE
    assert np.all(np.diff(approach) < 0)
    assert clean[50:].max() < 1e-9
    # Outliers: exactly 5 % of the contact samples, each far from the contact.
    assert simulated.outlier.sum() == 20 and not simulated.outlier[:50].any()
    noisy = np.abs(_distances(puma, simulated, clean=False))
    assert np.all(noisy[simulated.outlier] > 1e-3)
    assert np.all(noisy[~simulated.outlier & simulated.in_contact] < 1e-9)


def test_long_logs_are_interpolated_with_small_error(puma, monkeypatch):
    monkeypatch.setattr(sim, "POLISH_LIMIT", 1000)
    simulated = simulate(puma, _truth(**CASES["edge-point"]),
                         SimulationOptions(samples=20_000, noise_deg=0))
    distances = np.abs(_distances(puma, simulated))
    assert distances.max() < 1e-6
    assert simulated.max_contact_error == pytest.approx(distances.max(), rel=0.5)


def test_estimate_recovers_the_true_point(puma):
    from lcest.solve import solve_contact

    simulated = simulate(puma, _truth(**CASES["edge-point"]),
                         SimulationOptions(samples=1500, noise_deg=0.02, seed=11))
    robot = puma.robot
    values = simulated.model_values(robot, puma.joint_names)
    rotations, translations = robot.frame_poses("link3", robot.q_from_joint_values(values))
    estimate = solve_contact(simulated.spec, rotations, translations)
    error = estimate.position - simulated.environment.point
    assert estimate.identifiable
    assert np.all(np.abs(error) < 4 * estimate.std + 1e-6)
    assert np.linalg.norm(error) < 1e-3


def test_unreachable_sweep_is_a_solver_error(puma):
    # The wrist joint alone moves the probe tip by at most 10 cm; the shoulder sweep needs more.
    session = dict(CASES["point-plane"],
                   motion={"start": PROBE_START, "sweep": {"joint2": [-0.5, 0.5]},
                           "solve": ["joint5"]})
    with pytest.raises(SolverError, match=r"cannot be kept|solution jumps"):
        simulate(puma, _truth(**session), SimulationOptions(samples=100, noise_deg=0))


def _write(tmp_path: Path, document: dict) -> Path:
    path = tmp_path / "truth.yaml"
    path.write_text(yaml.safe_dump(document))
    return path


def _valid() -> dict:
    return copy.deepcopy({"lcest": 1, "sessions": [{"name": "s", **CASES["edge-point"]}]})


@pytest.mark.parametrize(
    "edit,message",
    [
        (lambda d: d.update(rate=100),
         r"rate: unknown key \(did you mean rate_hz\?\); expected one of lcest, rate_hz"),
        (lambda d: d["sessions"][0].update(enviroment={}), r"sessions\[0\]\.enviroment: unknown"),
        (lambda d: d["sessions"][0]["motion"].update(sweeps={}),
         r"sessions\[0\]\.motion\.sweeps: unknown key"),
        (lambda d: d["sessions"][0]["motion"].update(sweep={"joint2": [0.1, 0.2]}),
         r"sessions\[0\]\.motion\.sweep\.joint2: offsets .* low <= 0 <= high"),
        (lambda d: d["sessions"][0].update(environment={"point": [0, 0]}),
         r"sessions\[0\]\.environment\.point: expected a list of 3 numbers"),
        (lambda d: d["sessions"][0].update(environment={"point": [0, 0, 0], "touch": {}}),
         r"sessions\[0\]\.environment: give exactly one"),
        (lambda d: d["sessions"][0].update(shape={"type": "edge", "point": [0, 0, 0],
                                                  "direction": [0, 0, 0]}),
         r"sessions\[0\]\.shape\.direction: zero-length direction"),
        (lambda d: d["sessions"][0].update(shape={"type": "blob"}),
         r"sessions\[0\]\.shape\.type: unknown shape type 'blob'"),
        (lambda d: d.update(sessions=[]), r"sessions: expected a non-empty list"),
        (lambda d: d.pop("sessions"), r"missing required key 'sessions'"),
        (lambda d: d.update(lcest=2), r"lcest: unsupported"),
    ],
)
def test_truth_file_errors_name_file_and_key(tmp_path, edit, message):
    document = _valid()
    edit(document)
    path = _write(tmp_path, document)
    with pytest.raises(GeometryError, match=message) as info:
        load_truth(path)
    assert info.value.path == str(path)


@pytest.mark.parametrize(
    "change,message",
    [
        ({"contact": "forearm_edj"}, r"sessions\[0\]\.contact: no contact named 'forearm_edj'"),
        ({"motion": {"start": {"joint9": 1.0}, "sweep": {"joint2": [-0.1, 0.1]}}},
         r"motion\.start\.joint9: 'joint9' is not a joint of robot puma560"),
        ({"motion": {"start": FOREARM_START, "sweep": {"joint5": [-0.1, 0.1]}}},
         r"motion\.sweep\.joint5: does not move link3"),
        ({"motion": {"start": FOREARM_START, "sweep": {"joint1": [-0.1, 0.1],
                                                       "joint2": [-0.1, 0.1],
                                                       "joint3": [-0.1, 0.1]}}},
         r"no joint is left to keep the contact"),
        ({"environment": {"plane": {"normal": [0, 0, 1], "offset": 0.5}}},
         r"environment: a plane, but contact forearm_edge is against a point"),
        ({"contact": "forearm_face", "environment": {"touch": {"along": 0.1}}},
         r"touch\.along: only for edges"),
        ({"contact": "probe", "environment": {"touch": {}}},
         r"a plane environment needs normal"),
        ({"environment": {"point": [3.0, 3.0, 3.0]}},
         r"motion\.start: the start configuration cannot be moved onto the contact"),
    ],
)
def test_truth_that_does_not_fit_the_geometry(puma, tmp_path, change, message):
    document = _valid()
    document["sessions"][0].update(change)
    truth = load_truth(_write(tmp_path, document))
    with pytest.raises(GeometryError, match=message) as info:
        simulate(puma, truth, SimulationOptions(samples=20, noise_deg=0))
    assert info.value.path == str(tmp_path / "truth.yaml")


def test_session_choice(puma):
    truth = truth_from_dict({"lcest": 1, "sessions": [
        {"name": "edge", **CASES["edge-point"]},
        {"name": "face", **CASES["face-point"]},
    ]})
    assert truth.session("face").contact == "forearm_face"
    assert truth.session(contact="forearm_edge").name == "edge"
    with pytest.raises(GeometryError, match="2 sessions match; pick one"):
        truth.session()
    with pytest.raises(GeometryError, match="no session with session 'x'"):
        truth.session("x")
    simulated = simulate(puma, truth, SimulationOptions(samples=20, noise_deg=0), session="face")
    assert simulated.spec.name == "forearm_face" and simulated.session == "face"


def test_true_shape_overrides_the_geometry_file(puma):
    session = dict(CASES["edge-point"],
                   shape={"type": "edge", "point": [0.08, -0.045, 0.0], "direction": [0, 0, 1]})
    simulated = simulate(puma, _truth(**session), SimulationOptions(samples=50, noise_deg=0))
    np.testing.assert_array_equal(simulated.spec.shape.point, [0.08, -0.045, 0.0])
    assert np.abs(_distances(puma, simulated)).max() < 1e-9


# ------------------------------------------------------------------ the bundled sample logs
def _sample_dir() -> Path:
    from importlib.resources import files

    return Path(str(files("lcest.sample_logs")))


def test_make_samples_reproduces_the_bundled_files(tmp_path):
    from lcest.sample_logs import make_samples

    make_samples.make_samples(tmp_path)
    shipped = _sample_dir()
    made = sorted(p.relative_to(tmp_path) for p in tmp_path.rglob("*") if p.is_file())
    assert len(made) == 13  # 4 YAML files, 2 CSV, 2 ROS 1 bags, 1 mcap, 2 ROS 2 bags (2 files each)
    for relative in made:
        assert (tmp_path / relative).read_bytes() == (shipped / relative).read_bytes(), relative
    total = sum(p.stat().st_size for p in shipped.rglob("*") if p.is_file())
    assert total < 5_000_000


def test_sample_logs_give_the_paper_picture():
    """True geometry: sub-millimetre; ruler geometry: centimetres off (the paper's 3.4 cm)."""
    from lcest.estimate import estimate_log

    folder = _sample_dir()
    truth = load_truth(folder / "puma_truth.yaml")
    true_geometry = load_geometry(folder / "puma_true.yaml")
    ruler = load_geometry(folder / "puma_ruler.yaml")
    assert len(truth.sessions) >= 4
    formats = set()
    for session in truth.sessions:
        point = session.environment.point
        for log_name in session.logs:
            formats.add(Path(log_name).suffix)
            good = estimate_log(folder / log_name, true_geometry).contacts[0]
            assert good.identifiable
            assert np.linalg.norm(good.position - point) < 2e-4, log_name
            off = estimate_log(folder / log_name, ruler).contacts[0]
            assert 0.02 < np.linalg.norm(off.position - point) < 0.06, log_name
    assert formats == {".csv", ".bag", ".mcap", ""}
    reference = yaml.safe_load((folder / "puma_reference.yaml").read_text())["references"][0]
    ref_point = truth.session("ref").environment.point
    assert reference["log"] in truth.session("ref").logs
    assert np.linalg.norm(np.array(reference["point"]) - ref_point) < 3 * reference["std"]


def test_few_samples_are_solved_on_a_fine_grid_and_keep_the_contact():
    """A 10-sample log takes the same continuation steps as a long one (no false branch jump)."""
    from lcest.demo import samples_dir
    from lcest.geometry import load_geometry
    from lcest.simulate import SimulationOptions, load_truth, simulate

    folder = samples_dir()
    geometry = load_geometry(folder / "puma_true.yaml")
    truth = load_truth(folder / "puma_truth.yaml")
    for samples in (3, 10, 20):
        sim = simulate(geometry, truth, SimulationOptions(samples=samples, noise_deg=0.0),
                       session="ref")
        assert sim.position.shape[0] == samples
        assert sim.max_contact_error < 1e-9
