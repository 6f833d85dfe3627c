"""lcest.impact: point Jacobians, the static force model, the force error over the position
ellipsoid, the paper's assumed-point comparison on the PUMA samples, contact frames in a URDF."""

from __future__ import annotations

import math
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from scipy.stats import chi2

from lcest.estimate import EstimateOptions, estimate_log
from lcest.geometry import load_geometry
from lcest.impact import (
    CONFIDENCE,
    RMS_DRAWS,
    ImpactRequest,
    actual_forces,
    compare_assumed,
    contact_frames_urdf,
    contact_normal,
    direction_required,
    ellipsoid_radius,
    force_error_at,
    point_jacobian,
    shifted_jacobians,
    uncertainty_force_error,
)
from lcest.report import estimate_document

SAMPLES = Path(__file__).resolve().parents[1] / "sample_logs"
#: The sample sessions and their true arm-rest points (sample_logs/puma_truth.yaml).
TRUTH = {
    "puma_ref.csv": [0.660062975124, -0.19505, 0.712039984337],
    "puma_b.bag": [0.678063886594, 0.148169698995, 0.760731915001],
    "puma_c_ros2": [0.489520754309, -0.453080092423, 0.573277631385],
    "puma_d.csv": [0.640178161082, 0.492943801052, 0.6989885017],
    "puma_e.mcap": [0.248743658834, -0.627238335075, 0.884271806706],
}


@pytest.fixture(scope="module")
def puma():
    return load_geometry(SAMPLES / "puma_true.yaml")


@pytest.fixture(scope="module")
def ref_estimate(puma):
    return estimate_log(SAMPLES / "puma_ref.csv", puma, EstimateOptions(impact=ImpactRequest(10.0)))


def _fk_point(robot, values, link, link_point):
    q = robot.q_from_joint_values(np.atleast_2d(values))
    rotations, translations = robot.frame_poses(link, q)
    return np.einsum("nij,j->ni", rotations, link_point) + translations


def test_point_jacobian_is_the_derivative_of_the_point_position(puma, stage_urdf, tmp_path):
    """Central differences of lcest's forward kinematics (an independent path) give the same
    3 x joints matrix, on the PUMA forearm and on a stage with prismatic and revolute joints."""
    rng = np.random.default_rng(3)
    (tmp_path / "stage.urdf").write_text(stage_urdf)
    (tmp_path / "stage.yaml").write_text(
        "lcest: 1\nrobot: stage.urdf\ncontacts:\n  - name: tip\n    link: tool\n"
        "    shape: {type: point, point: [0.1, 0.02, -0.03]}\n    environment: point\n"
    )
    stage = load_geometry(tmp_path / "stage.yaml")
    for geometry, link in ((puma, "link3"), (stage, "tool")):
        robot = geometry.require_robot()
        values = rng.uniform(-1.0, 1.0, len(robot.joint_names))
        link_point = np.array([0.06, -0.045, 0.25])
        q = robot.q_from_joint_values(values[None, :])[0]
        linear, angular = point_jacobian(robot, q, link, link_point)
        step = 1e-6
        numeric = np.column_stack([
            (_fk_point(robot, values + step * e, link, link_point)
             - _fk_point(robot, values - step * e, link, link_point))[0] / (2 * step)
            for e in np.eye(len(values))
        ])
        np.testing.assert_allclose(linear, numeric, atol=1e-8)
        # the angular part is the same for every point of the link: a shift moves only linear
        shift = np.array([[0.0, 0.0, 0.2], [0.01, -0.03, 0.0]])
        moved = shifted_jacobians(linear, angular, shift)
        rotation = robot.frame_poses(link, q[None, :])[0][0]
        for offset, jac in zip(shift, moved):
            direct, _ = point_jacobian(robot, q, link, link_point + rotation.T @ offset)
            np.testing.assert_allclose(jac, direct, atol=1e-12)


def test_actual_force_balances_the_torques(puma, stage_urdf, tmp_path):
    """Three joints moving the link: J_true^T F_actual = tau exactly, and F_actual = F when the
    point is right.  Six joints (stage tool): the least-squares normal equations hold."""
    robot = puma.require_robot()
    q = robot.q_from_joint_values(np.array([[0.1, 0.3, -1.9, 0.2, 0.3, 0.1]]))[0]
    force = np.array([0.0, -6.0, -8.0])
    right, _ = point_jacobian(robot, q, "link3", np.array([0.06, -0.045, 0.25]))
    wrong, _ = point_jacobian(robot, q, "link3", np.array([0.06, -0.045, 0.45]))
    torques = wrong.T @ force
    actual = actual_forces(right[None], torques)[0]
    np.testing.assert_allclose(right.T @ actual, torques, atol=1e-12)
    assert np.linalg.norm(actual - force) > 1.0  # 20 cm along the forearm matters
    np.testing.assert_allclose(actual_forces(right[None], right.T @ force)[0], force, atol=1e-12)

    (tmp_path / "stage.urdf").write_text(stage_urdf)
    (tmp_path / "stage.yaml").write_text(
        "lcest: 1\nrobot: stage.urdf\ncontacts:\n  - name: tip\n    link: tool\n"
        "    shape: {type: point, point: [0.1, 0, 0]}\n    environment: point\n"
        "  - name: carriage\n    link: sz\n"
        "    shape: {type: point, point: [0.1, 0, 0]}\n    environment: point\n"
    )
    stage = load_geometry(tmp_path / "stage.yaml").require_robot()
    qs = stage.q_from_joint_values(np.array([[0.1, -0.2, 0.3, 0.4, 0.5, 0.6]]))[0]
    tip_true, _ = point_jacobian(stage, qs, "tool", np.array([0.1, 0.0, 0.0]))
    tip_assumed, _ = point_jacobian(stage, qs, "tool", np.array([0.3, 0.05, 0.0]))
    tau = tip_assumed.T @ force
    actual = actual_forces(tip_true[None], tau)[0]
    np.testing.assert_allclose(tip_true @ (tip_true.T @ actual - tau), 0.0, atol=1e-12)
    assert np.linalg.norm(tip_true.T @ actual - tau) > 1e-3  # over-determined: not balanced
    # a pure translation stage has no lever arm: any assumed point gives the exact force
    carriage_true, _ = point_jacobian(stage, qs, "sz", np.array([0.1, 0.0, 0.0]))
    carriage_assumed, _ = point_jacobian(stage, qs, "sz", np.array([0.4, -0.3, 0.2]))
    np.testing.assert_allclose(
        actual_forces(carriage_true[None], carriage_assumed.T @ force)[0], force, atol=1e-12
    )


def _gain(spec, link_point, rotation, linear, angular, force):
    """d(force error vector)/d(environment shift), by central differences of the exact model."""
    step = 1e-7
    torques = linear.T @ force
    columns = []
    for e in np.eye(3):
        forces = []
        for sign in (1, -1):
            seen = link_point + rotation.T @ (sign * step * e)
            moved = spec.shape.point + ((seen - spec.shape.point) @ spec.shape.direction) \
                * spec.shape.direction
            offset = rotation @ (moved - link_point)
            forces.append(actual_forces(shifted_jacobians(linear, angular, offset[None]),
                                        torques)[0])
        columns.append((forces[0] - forces[1]) / (2 * step))
    return np.column_stack(columns)


@pytest.mark.parametrize("scale", [1.0, 9.0])
def test_force_error_matches_the_linearised_ellipsoid(puma, scale):
    """For a small covariance the error is linear in the shift: worst = r sigma_max(G C^1/2),
    rms^2 = tr(G C G^T) E[chi2_3 | chi2_3 <= r^2] / 3, both closed forms, at two covariance
    scales (a wrong radius, scale or truncation fails either way: too large or too small)."""
    robot = puma.require_robot()
    spec = puma.contacts[0]
    values = np.array([0.0, 0.3, -1.9, 0.0, 0.3, 0.0])
    q = robot.q_from_joint_values(values[None, :])
    rotation = robot.frame_poses("link3", q)[0][0]
    link_point = np.array([0.06, -0.045, 0.25])
    linear, angular = point_jacobian(robot, q[0], "link3", link_point)
    force = 10.0 * rotation @ np.array([0.8, -0.6, 0.0])
    # sub-0.1 mm: the second-order term (shift / lever arm, 25 cm) stays below 1e-3 relative
    covariance = scale * (np.diag([4e-10, 1e-10, 2.5e-11]) + 1e-11)
    found = uncertainty_force_error(spec, link_point, covariance, rotation, linear, angular, force)
    gain = _gain(spec, link_point, rotation, linear, angular, force) / np.linalg.norm(force)
    values_c, vectors_c = np.linalg.eigh(covariance)
    root = vectors_c * np.sqrt(values_c)
    radius = math.sqrt(chi2.ppf(CONFIDENCE, 3))
    assert radius == pytest.approx(ellipsoid_radius())
    worst = radius * np.linalg.svd(gain @ root, compute_uv=False)[0]
    assert found.worst == pytest.approx(worst, rel=1e-3)
    truncated = chi2.cdf(radius**2, 5) / chi2.cdf(radius**2, 3)  # E[chi2_3 | inside] / 3
    rms = math.sqrt(np.trace(gain @ covariance @ gain.T) * truncated)
    # the rms comes from RMS_DRAWS * 0.95 draws: its relative std is about 1/sqrt(2 N) for a
    # one-dimensional error (an edge moves the contact along itself only)
    tolerance = 4.0 / math.sqrt(2 * RMS_DRAWS * CONFIDENCE)
    assert abs(found.rms / rms - 1.0) < tolerance
    assert found.rms < found.worst


def test_default_direction_follows_the_shape(puma, forearm_edge_geometry, forearm_face_and_probe,
                                             tmp_path, ref_estimate):
    """Edge: normal to the edge, outward from the link axis; face: the outward normal; a point
    against a point: none (--force-direction required)."""
    robot = puma.require_robot()
    contact = ref_estimate.contacts[0]
    impact = contact.impact
    q = robot.q_from_joint_values(impact.joint_values[None, :])
    rotation, translation = (a[0] for a in robot.frame_poses("link3", q))
    np.testing.assert_allclose(impact.force / 10.0, rotation @ np.array([0.8, -0.6, 0.0]),
                               atol=1e-12)
    (tmp_path / "g.yaml").write_text(
        forearm_edge_geometry + forearm_face_and_probe
        + "  - name: tip\n    link: link6\n    shape: {type: point, point: [0, 0, 0.1]}\n"
        "    environment: point\n"
        "  - name: through_axis\n    link: link3\n"
        "    shape: {type: edge, point: [0, 0, 0.1], direction: [0, 0, 1]}\n"
        "    environment: point\n"
    )
    geometry = load_geometry(tmp_path / "g.yaml")
    face = geometry.contact("forearm_face")
    found = contact_normal(face, replace(contact, name="forearm_face"), np.zeros(3), rotation,
                           translation)
    assert found is not None
    np.testing.assert_allclose(found[0], rotation[:, 0], atol=1e-12)
    assert [direction_required(c) for c in geometry.contacts] == [False, False, False, True, True]
    # a robot point on a plane pushes into the plane, from the link frame origin's side
    probe = geometry.contact("probe")
    up = np.array([0.0, 0.0, 1.0])
    for offset, expected in ((translation[2] + 1.0, up), (translation[2] - 1.0, -up)):
        on_plane = replace(contact, environment="plane", position=None, plane=(up, offset))
        found = contact_normal(probe, on_plane, probe.shape.point, rotation, translation)
        assert found is not None
        np.testing.assert_allclose(found[0], expected)


def test_solid_shapes_push_along_their_outward_normal(forearm_edge_geometry, forearm_capsule,
                                                      tmp_path, ref_estimate):
    (tmp_path / "g.yaml").write_text(forearm_edge_geometry + forearm_capsule)
    capsule = load_geometry(tmp_path / "g.yaml").contact("forearm_capsule")
    rotation = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    outward = np.array([0.6, 0.8, 0.0])
    surface = np.array([0.0, 0.0, 0.2]) + capsule.shape.radius * outward
    found = contact_normal(capsule, ref_estimate.contacts[0], surface, rotation, np.zeros(3))
    assert found is not None
    np.testing.assert_allclose(found[0], rotation @ outward, atol=1e-12)


def test_paper_comparison_on_the_puma_samples(puma, ref_estimate):
    """The paper's experiment: assuming the contact 20 cm along the edge from the true one misses
    the commanded force by over 50 % (the paper measured over 50 %); the estimate's own 95 %
    uncertainty implies well under 1 %, and the error it really makes is within that."""
    document = estimate_document([ref_estimate])
    impact = ref_estimate.contacts[0].impact
    robot = puma.require_robot()
    q = robot.q_from_joint_values(impact.joint_values[None, :])
    rotation = robot.frame_poses("link3", q)[0][0]
    edge = rotation @ puma.contacts[0].shape.direction
    truth = np.array(TRUTH["puma_ref.csv"])
    for along in (0.2, -0.2):
        off = compare_assumed(puma, document, truth + along * edge, source="est.json")
        assert off.offset == pytest.approx(0.2, abs=0.002)
        assert 0.5 < off.force_error < 2.0
        assert off.residual_torque < 1e-9
    own = impact.force_error
    assert own is not None and own.worst < 0.01 and own.rms < own.worst
    # the error the estimate really makes (commanded at it, contact at the truth)
    assert force_error_at(puma.contacts[0], robot, ref_estimate.contacts[0], truth) <= own.worst
    # a controller told the estimate's own point gets the commanded force back
    exact = compare_assumed(puma, document, impact.point, source="est.json")
    assert exact.force_error < 1e-9


def test_impact_at_a_chosen_time_and_outside_the_window(puma):
    from lcest.errors import LcestError

    options = EstimateOptions(start_s=2.0, end_s=8.0, impact=ImpactRequest(5.0, (0, 0, -1), 3.0))
    result = estimate_log(SAMPLES / "puma_ref.csv", puma, options)
    impact = result.contacts[0].impact
    assert impact.time_s == pytest.approx(3.0, abs=0.006) and impact.direction_source == "given"
    np.testing.assert_allclose(impact.force, [0.0, 0.0, -5.0])
    np.testing.assert_allclose(impact.torques, impact.jacobian.T @ impact.force)
    with pytest.raises(LcestError, match="outside the window"):
        estimate_log(SAMPLES / "puma_ref.csv", puma,
                     replace(options, impact=ImpactRequest(5.0, (0, 0, -1), 9.0)))


def test_contact_frames_keep_the_source_text_and_load_in_pinocchio(puma, ref_estimate, tmp_path):
    """The frame's world position at every logged configuration is the estimated link point's,
    its z axis the edge's outward normal, its x axis the edge; the source text is kept."""
    import pinocchio as pin
    from lcest.formats import read_log

    source = (Path(__file__).resolve().parents[1] / "lcest" / "data" / "puma560.urdf").read_text()
    source = source.replace('<robot name="puma560"',
                            '<robot xmlns:xacro="http://www.ros.org/wiki/xacro" name="puma560"', 1)
    assert "xmlns:xacro" in source
    text, warnings = contact_frames_urdf(puma, ref_estimate, source, "puma560.urdf")
    assert not warnings
    head = source[: source.rfind("</robot>")]
    assert text.startswith(head) and text.endswith(source[len(head):])
    path = tmp_path / "with_contact.urdf"
    path.write_text(text)
    model = pin.buildModelFromUrdf(str(path))
    data = model.createData()
    frame = model.getFrameId("contact_forearm_edge")
    robot = puma.require_robot()
    joint_log = read_log(SAMPLES / "puma_ref.csv")
    q = robot.configurations(joint_log)[::100]
    rotations, translations = robot.frame_poses("link3", q)
    link_point = ref_estimate.contacts[0].link_point
    normal = np.array([0.8, -0.6, 0.0])
    for qi, rotation, translation in zip(q, rotations, translations):
        pin.framesForwardKinematics(model, data, qi)
        placement = data.oMf[frame]
        np.testing.assert_allclose(placement.translation, rotation @ link_point + translation,
                                   atol=1e-12)
        np.testing.assert_allclose(placement.rotation[:, 2], rotation @ normal, atol=1e-9)
        np.testing.assert_allclose(placement.rotation[:, 0], rotation @ [0, 0, 1], atol=1e-9)


@pytest.mark.parametrize("log", ["puma_e.mcap", "puma_ref.csv"])
def test_configuration_is_found_in_chunks_as_in_the_whole_log(puma, log):
    """Streamed in chunks of 97 messages, the chosen sample is the whole log's, at the window's
    end and at a time inside it."""
    from lcest.formats import read_log

    from lcest.impact import configuration_at

    whole = read_log(SAMPLES / log)
    times = (whole.stamps_ns - whole.stamps_ns[0]) * 1e-9
    robot = puma.require_robot()
    for at_s, window in ((None, (1.0, 7.0)), (4.321, (1.0, 7.0)), (None, (None, None))):
        options = EstimateOptions(start_s=window[0], end_s=window[1])
        values, time_s, sample = configuration_at(SAMPLES / log, puma, options, at_s,
                                                  chunk_messages=97)
        inside = np.flatnonzero((times >= (window[0] or 0)) & (times <= (window[1] or np.inf)))
        k = inside[-1] if at_s is None else inside[np.argmin(np.abs(times[inside] - at_s))]
        assert time_s == pytest.approx(times[k]) and sample == k - inside[0]
        expected = robot.joint_values_from_q(robot.configurations(whole.take(np.array([k]))))[0]
        np.testing.assert_array_equal(values, expected)


#: An arm with a continuous shoulder (two q entries, one velocity) and a finger coupled to the
#: elbow by a mimic joint (no column of its own).
MIMIC_ARM = """<?xml version="1.0"?>
<robot name="gripper_arm">
  <link name="base"/><link name="upper"/><link name="lower"/><link name="finger"/>
  <joint name="shoulder" type="continuous"><parent link="base"/><child link="upper"/>
    <origin xyz="0 0 0.2"/><axis xyz="0 0 1"/></joint>
  <joint name="elbow" type="revolute"><parent link="upper"/><child link="lower"/>
    <origin xyz="0.3 0 0"/><axis xyz="0 1 0"/><limit lower="-2" upper="2" effort="1" velocity="1"/>
  </joint>
  <joint name="coupled" type="revolute"><parent link="lower"/><child link="finger"/>
    <origin xyz="0.25 0 0"/><axis xyz="0 1 0"/><limit lower="-2" upper="2" effort="1" velocity="1"/>
    <mimic joint="elbow" multiplier="-0.5" offset="0.1"/></joint>
</robot>
"""


def test_point_jacobian_with_continuous_and_mimic_joints(tmp_path):
    """One column per logged joint; the mimic finger's motion is in the elbow's column."""
    (tmp_path / "arm.urdf").write_text(MIMIC_ARM)
    (tmp_path / "arm.yaml").write_text(
        "lcest: 1\nrobot: arm.urdf\ncontacts:\n  - name: tip\n    link: finger\n"
        "    shape: {type: point, point: [0.1, 0.0, 0.02]}\n    environment: point\n"
    )
    robot = load_geometry(tmp_path / "arm.yaml").require_robot()
    assert robot.joint_names == ("shoulder", "elbow") and robot.nq == 3
    values, link_point, step = np.array([0.4, 0.3]), np.array([0.1, 0.0, 0.02]), 1e-6
    numeric = np.column_stack([
        (_fk_point(robot, values + step * e, "finger", link_point)
         - _fk_point(robot, values - step * e, "finger", link_point))[0] / (2 * step)
        for e in np.eye(2)
    ])
    q = robot.q_from_joint_values(values[None, :])[0]
    linear, _ = point_jacobian(robot, q, "finger", link_point)
    np.testing.assert_allclose(linear, numeric, atol=1e-8)


def test_predicted_force_error_matches_the_real_one_over_seeded_sessions(puma, tmp_path):
    """The real force error (controller at the estimate, contact at the truth) over 16 seeded
    simulations of the ref session has the rms the estimate's uncertainty predicts (its rms is
    over the Gaussian truncated to the 95 % ellipsoid: for an edge's 1-D error 0.936 of the
    plain rms).  The tolerance is 3 standard errors of an rms of 16 draws, both ways.
    bench/bench_impact.py --runs 200 is the full version."""
    from lcest.formats.writers import write_log

    from lcest.impact import force_error_at
    from lcest.simulate import SimulationOptions, load_truth, simulate

    robot = puma.require_robot()
    spec = puma.contacts[0]
    truth = load_truth(SAMPLES / "puma_truth.yaml")
    runs = 16
    real, predicted = [], []
    for seed in range(500, 500 + runs):
        simulated = simulate(puma, truth, SimulationOptions(samples=600, seed=seed), session="ref")
        path = tmp_path / f"run_{seed}.csv"
        write_log(path, simulated.stamps_ns, simulated.joint_names, simulated.position,
                  format="csv")
        result = estimate_log(path, puma, EstimateOptions(impact=ImpactRequest(10.0)))
        estimate = result.contacts[0]
        real.append(force_error_at(spec, robot, estimate, simulated.environment.point))
        predicted.append(estimate.impact.force_error.rms / 0.936)
    ratio = math.sqrt(np.mean(np.square(real))) / math.sqrt(np.mean(np.square(predicted)))
    assert abs(ratio - 1.0) < 3.0 / math.sqrt(2 * runs), ratio
