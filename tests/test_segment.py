"""lcest.segment: contact episodes of long simulated logs against the simulator's truth."""

from __future__ import annotations

import copy
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from lcest.errors import GeometryError
from lcest.geometry import load_geometry
from lcest.jointlog import JointLog, LogSource
from lcest.linear import accumulate
from lcest.segment import (
    SegmentOptions,
    WindowCosts,
    format_segmentations,
    robust_sigma,
    segment_joint_log,
)
from lcest.simulate import SimulationOptions, free_motion, load_truth, simulate, truth_from_dict
from tests.conftest import free_waypoints

REPO = Path(__file__).resolve().parents[1]
PUMA = REPO / "sample_logs" / "puma_true.yaml"

#: Start configurations of the bundled sample sessions (the motions that made sample_logs/).
PUMA_STARTS = [dict(session.motion.start)
               for session in load_truth(REPO / "sample_logs" / "puma_truth.yaml").sessions]


def puma_episode(start: float, end: float, configuration: dict[str, float],
                 slip: dict[str, Any] | None = None) -> dict[str, Any]:
    episode: dict[str, Any] = {
        "start": start, "end": end, "environment": {"touch": {"along": 0.25}},
        "motion": {"start": configuration, "sweep": {"joint2": [-0.15, 0.15]},
                   "solve": ["joint3"], "cycles": 2},
    }
    if slip is not None:
        episode["slip"] = slip
    return episode


def long_truth(episodes: list[dict[str, Any]], contact: str = "forearm_edge") -> dict[str, Any]:
    return {"lcest": 1, "rate_hz": 100, "sessions": [
        {"name": "long", "contact": contact, "episodes": episodes}]}


def as_log(sim: Any) -> JointLog:
    return JointLog(sim.stamps_ns, sim.joint_names, sim.position, None, None,
                    LogSource(path="long", format="simulated"))


def true_pieces(sim: Any) -> list[tuple[int, int, Any]]:
    """(start, stop, environment) of every stationary contact (a slip cuts an episode)."""
    pieces = []
    for episode in sim.episodes:
        cuts = [episode.start_index, *([episode.slip_index] if episode.slip_index else []),
                episode.stop_index]
        pieces += [(cuts[k], cuts[k + 1], episode.environments[k]) for k in range(len(cuts) - 1)]
    return pieces


def check_against_truth(segmentation: Any, sim: Any, geometry: Any = None) -> None:
    """Every true piece found once: boundaries within 10 samples, points within 3 std (planes:
    normal within 3 tilt std, offset at the swept points' centroid within 3 offset std)."""
    truth = true_pieces(sim)
    found = segmentation.episodes
    assert len(found) == len(truth), [(e.start_index, e.stop_index) for e in found]
    boundaries = np.array([(e.start_index, e.stop_index) for e in found])
    assert np.abs(boundaries - np.array([(a, b) for a, b, _ in truth])).max() <= 10
    for (_, _, environment), episode in zip(truth, found, strict=True):
        contact = episode.estimate.contacts[0]
        assert contact.identifiable
        assert episode.confirmed, contact.fit
        if environment.kind == "point":
            assert np.all(np.abs(contact.position - environment.point) <= 3 * contact.std)
        else:
            from lcest.estimate import link_poses

            normal, offset = contact.plane
            tilt = float(np.arccos(np.clip(normal @ environment.normal, -1, 1)))
            assert tilt <= 3 * float(np.hypot(contact.std[0], contact.std[1]))
            # the offset parameter is the plane's position along its normal at the centroid
            spec = geometry.contact(segmentation.contact)
            rotations, translations = link_poses(
                as_log(sim).take(np.arange(episode.start_index, episode.stop_index)), geometry,
                spec)
            centroid = (rotations @ spec.shape.point + translations).mean(axis=0)
            error = (offset - normal @ centroid) - (environment.offset
                                                    - environment.normal @ centroid)
            assert abs(error) <= 3 * contact.std[2]
    kinds = [s.kind for s in segmentation.segments]
    assert kinds[0] == "free" and kinds[-1] == "free"


@pytest.fixture(scope="module")
def puma():
    return load_geometry(PUMA)


@pytest.fixture(scope="module")
def slip_log(puma):
    """Three forearm-edge episodes, the first slipping 2 cm upwards half way, free motion
    between them."""
    truth = truth_from_dict(long_truth([
        puma_episode(1.0, 9.0, PUMA_STARTS[0], {"at": 5.0, "shift": [0.0, 0.0, 0.02]}),
        puma_episode(11.0, 17.0, PUMA_STARTS[1]),
        puma_episode(19.0, 25.0, PUMA_STARTS[2]),
    ]))
    return simulate(puma, truth, SimulationOptions(noise_deg=0.02, seed=3))


def test_simulated_truth_records_every_boundary(slip_log):
    sim = slip_log
    assert [(e.approach_index, e.start_index, e.slip_index, e.stop_index, e.release_index)
            for e in sim.episodes] == [(50, 100, 500, 900, 950), (1050, 1100, None, 1700, 1750),
                                       (1850, 1900, None, 2500, 2550)]
    contact = np.zeros(len(sim.stamps_ns), dtype=bool)
    for episode in sim.episodes:
        contact[episode.start_index:episode.stop_index] = True
    np.testing.assert_array_equal(sim.in_contact, contact)
    before, after = sim.episodes[0].environments
    np.testing.assert_allclose(after.point - before.point, [0.0, 0.0, 0.02], atol=1e-12)
    assert len(sim.stamps_ns) == 2550 + 100  # one second at rest after the last release


def test_slip_and_free_motion_on_the_puma_edge(puma, slip_log):
    segmentation = segment_joint_log(as_log(slip_log), puma)[0]
    check_against_truth(segmentation, slip_log)
    assert [e.span.group for e in segmentation.episodes] == [0, 1, 2, 3]
    # the slip cuts the first episode without free motion in between
    assert segmentation.episodes[0].stop_index == segmentation.episodes[1].start_index
    assert [s.kind for s in segmentation.segments] == [
        "free", "contact", "contact", "free", "contact", "free", "contact", "free"]


@pytest.mark.parametrize(("count", "seed"), [(1, 11), (5, 12)])
def test_one_to_five_episodes(puma, count, seed):
    episodes = [puma_episode(1.0 + 7.0 * k, 6.0 + 7.0 * k, PUMA_STARTS[k]) for k in range(count)]
    sim = simulate(puma, truth_from_dict(long_truth(episodes)),
                   SimulationOptions(noise_deg=0.02, seed=seed))
    segmentation = segment_joint_log(as_log(sim), puma)[0]
    check_against_truth(segmentation, sim)


def test_the_same_point_again_shares_a_group_and_others_do_not(puma):
    episodes = [puma_episode(1.0, 6.0, PUMA_STARTS[0]), puma_episode(8.0, 13.0, PUMA_STARTS[1]),
                puma_episode(15.0, 20.0, PUMA_STARTS[0])]
    sim = simulate(puma, truth_from_dict(long_truth(episodes)),
                   SimulationOptions(noise_deg=0.02, seed=5))
    segmentation = segment_joint_log(as_log(sim), puma)[0]
    check_against_truth(segmentation, sim)
    assert [e.span.group for e in segmentation.episodes] == [0, 1, 0]
    assert segmentation.groups() == [[0, 2], [1]]


@pytest.mark.parametrize("seed", range(4))
def test_no_episode_in_pure_free_motion(puma, seed):
    segmentation = segment_joint_log(free_motion(puma, free_waypoints(seed), 200, seed=seed),
                                     puma)[0]
    assert segmentation.episodes == ()
    assert [s.kind for s in segmentation.segments] == ["free"]


def with_prior(geometry: Any, prior: Any) -> Any:
    """``geometry`` with every contact's ``prior`` replaced (None: no prior)."""
    from dataclasses import replace

    return replace(geometry, contacts=tuple(replace(c, prior=prior) for c in geometry.contacts))


@pytest.mark.parametrize("seed", [28, 38])
def test_free_motion_that_keeps_the_edge_still_is_not_an_episode(puma, seed):
    # these legs turn the forearm in one plane about the joint-3 axis: the edge stays within
    # the noise of one point, so the search takes a leg for a contact; its residuals are smooth
    # in time, and with a geometry taken as exact that makes it free motion, with a note
    joint_log = free_motion(puma, free_waypoints(seed), 200, seed=seed)
    segmentation = segment_joint_log(joint_log, puma)[0]
    assert segmentation.episodes == ()
    assert [s.kind for s in segmentation.segments] == ["free"]
    (stretch,) = segmentation.rejected
    assert stretch.statistic > 5
    assert 150 <= stretch.stop_index - stretch.start_index <= 260  # one 2 s leg at 100 Hz
    document = segmentation.to_json()
    assert document["misfit_decides"] is True and document["geometry_uncertainty"] == "exact"
    assert document["rejected"][0]["samples"] == stretch.stop_index - stretch.start_index
    assert any(w.startswith(f"contact-like motion at {stretch.start_s:.3f}") and
               "not an episode" in w and "prior:" in w for w in segmentation.warnings)
    assert "(not an episode)" in format_segmentations([segmentation])


@pytest.mark.parametrize("seed", [28, 38])
def test_a_measured_geometry_keeps_the_same_stretch_as_an_unconfirmed_episode(puma, seed):
    # the other direction of the rule: the same log with the geometry stated as measured (a
    # prior): the misfit may be the geometry's, so the stretch stays, marked not confirmed
    from lcest.shapes import Prior

    measured = with_prior(puma, Prior(point=0.03, direction_deg=5.0))
    segmentation = segment_joint_log(free_motion(puma, free_waypoints(seed), 200, seed=seed),
                                     measured)[0]
    assert segmentation.rejected == () and segmentation.to_json()["misfit_decides"] is False
    (episode,) = segmentation.episodes
    assert episode.confirmed is False and episode.to_json()["confirmed"] is False
    assert episode.estimate.contacts[0].fit.statistic > 5
    assert any("episode 0: contact-like motion, not confirmed" in w and "prior" in w
               for w in segmentation.warnings)
    assert "not confirmed" in format_segmentations([segmentation])


def test_a_ruler_geometry_keeps_every_episode_unconfirmed(slip_log):
    # with a wrong geometry every real episode fails the misfit test: its prior keeps them
    # (calibrate needs them), and the warning names the geometry as the likely cause
    ruler = load_geometry(REPO / "sample_logs" / "puma_ruler.yaml")
    segmentation = segment_joint_log(as_log(slip_log), ruler)[0]
    assert segmentation.episodes and segmentation.rejected == ()
    assert all(e.confirmed is False for e in segmentation.episodes)
    assert any("every episode fails it" in w for w in segmentation.warnings)
    # the same shape without its prior is taken as exact: the test decides, nothing is left
    exact = segment_joint_log(as_log(slip_log), with_prior(ruler, None))[0]
    assert exact.episodes == ()

    def covered(spans: Any) -> set[int]:
        return {i for span in spans for i in range(span.start_index, span.stop_index)}

    # the same samples (without the prior's std the slip's halves are not joined, so the pieces
    # differ)
    assert covered(exact.rejected) == covered(segmentation.episodes)


def test_a_calibrated_geometry_lets_the_misfit_test_decide(puma):
    # calibrate's covariance (sub-millimetre) replaces the prior it keeps: the shape was fitted
    # to contact logs, so smooth residuals are not the geometry's
    from dataclasses import replace

    from lcest.shapes import Prior

    spec = puma.contacts[0]
    covariance = {"parameters": ["point.x", "point.y", "direction.x", "direction.y"],
                  "matrix": (np.eye(4) * 1e-8).tolist()}
    calibrated = replace(puma, contacts=(replace(spec, prior=Prior(point=0.03, direction_deg=5.0),
                                                 metadata={"covariance": covariance}),))
    segmentation = segment_joint_log(free_motion(puma, free_waypoints(28), 200, seed=28),
                                     calibrated)[0]
    assert segmentation.to_json()["geometry_uncertainty"] == "calibrated"
    assert segmentation.episodes == () and len(segmentation.rejected) == 1
    assert any("the geometry is calibrated" in w for w in segmentation.warnings)


def test_min_duration_drops_shorter_episodes(puma, slip_log):
    log = as_log(slip_log)
    # the pieces last 4, 4, 6 and 6 s
    longer = segment_joint_log(log, puma, SegmentOptions(min_duration_s=5.0))[0]
    assert [e.span.samples for e in longer.episodes] == pytest.approx([600, 600], abs=12)


def test_sigma_follows_the_noise_both_ways(puma, slip_log):
    """The robust sigma matches the residual sigma of the true episodes, and doubles with the
    joint noise (so neither a too small nor a too large estimate passes)."""
    from lcest.estimate import estimate_joint_log, link_poses

    truth = truth_from_dict(long_truth([puma_episode(1.0, 9.0, PUMA_STARTS[0]),
                                        puma_episode(11.0, 17.0, PUMA_STARTS[1])]))
    spec = puma.contacts[0]
    for noise in (0.02, 0.04):
        sim = simulate(puma, truth, SimulationOptions(noise_deg=noise, seed=21))
        log = as_log(sim)
        rotations, translations = link_poses(log, puma, spec)
        costs = WindowCosts(spec, rotations, translations)
        estimated = robust_sigma(costs, 100)
        residual = [estimate_joint_log(log.take(np.arange(e.start_index, e.stop_index)),
                                       puma).contacts[0].sigma for e in sim.episodes]
        assert estimated == pytest.approx(float(np.mean(residual)), rel=0.2)


def _linear_specs() -> str:
    return """\
lcest: 1
robot: puma560
contacts:
  - {name: edge, link: link3, environment: point,
     shape: {type: edge, point: [0.06, -0.045, 0], direction: [0, 0, 1]}}
  - {name: face, link: link3, shape: {type: face, point: [0.06, 0, 0], normal: [1, 0, 0]}, environment: point}
  - {name: tip, link: link6, shape: {type: point, point: [0, 0, 0.1]}, environment: point}
  - {name: probe, link: link6, shape: {type: point, point: [0, 0, 0.1]}, environment: plane}
  - {name: rail, link: link6, shape: {type: point, point: [0, 0, 0.1]}, environment: line}
"""


def test_window_sums_equal_the_accumulators(tmp_path, puma):
    """Any window's SSE and feature from the prefix sums equal `lcest.linear`'s closed form."""
    from lcest.estimate import link_poses

    path = tmp_path / "g.yaml"
    path.write_text(_linear_specs())
    geometry = load_geometry(path)
    rng = np.random.default_rng(0)
    waypoints = [{f"joint{j}": rng.uniform(-1, 1) for j in range(1, 7)} for _ in range(3)]
    log = free_motion(geometry, waypoints, 3000, seed=1)
    for spec in geometry.contacts:
        rotations, translations = link_poses(log, geometry, spec)
        costs = WindowCosts(spec, rotations, translations)
        for start, stop in [(0, 6000), (1234, 4321), (10, 200)]:
            window = accumulate(spec, rotations[start:stop], translations[start:stop]).estimate()
            n = stop - start
            closed_form = n * window.rms_residual**2
            assert costs.sse(start, stop) == pytest.approx(closed_form, rel=1e-6)
            feature = costs.best_feature(start, stop)
            if window.position is not None:
                np.testing.assert_allclose(feature[0] + costs.origin, window.position, atol=1e-9)
            elif window.plane is not None:
                normal = feature[0] * np.sign(feature[0] @ window.plane[0])
                np.testing.assert_allclose(normal, window.plane[0], atol=1e-9)
            against = costs.sse_against(np.array([start]), np.array([stop]), feature)[0]
            assert against == pytest.approx(costs.sse(start, stop), rel=1e-6)


UR5_DOWN = {"shoulder_lift_joint": -1.7, "elbow_joint": 1.7, "wrist_1_joint": -1.57,
            "wrist_2_joint": -1.57}


def ur5_episode(start: float, end: float, pan: float, environment: dict[str, Any],
                sweep: dict[str, list[float]], slip: dict[str, Any] | None = None) -> dict:
    episode = {"start": start, "end": end, "environment": environment,
               "motion": {"start": dict(UR5_DOWN, shoulder_pan_joint=pan), "sweep": sweep,
                          "solve": ["shoulder_lift_joint"], "cycles": 2}}
    if slip is not None:
        episode["slip"] = slip
    return episode


@pytest.fixture(scope="module")
def ur5(tmp_path_factory, example_robot_data):
    folder = tmp_path_factory.mktemp("ur5")
    (folder / "geo.yaml").write_text(f"""\
lcest: 1
robot: {example_robot_data / "ur_description" / "urdf" / "ur5_robot.urdf"}
contacts:
  - name: plate
    link: tool0
    shape: {{type: face, point: [0, 0, 0.05], normal: [0, 0, 1]}}
    environment: point
  - name: probe
    link: tool0
    shape: {{type: point, point: [0, 0, 0.1]}}
    environment: plane
""")
    return load_geometry(folder / "geo.yaml")


def test_ur5_face_with_a_slip(ur5):
    sweep = {"wrist_1_joint": [-0.2, 0.2], "wrist_2_joint": [-0.2, 0.2]}
    truth = truth_from_dict(long_truth([
        ur5_episode(1.0, 7.0, 0.0, {"touch": {}}, sweep, {"at": 4.0, "shift": [0, 0, 0.01]}),
        ur5_episode(9.0, 15.0, 0.6, {"touch": {}}, sweep)], contact="plate"))
    sim = simulate(ur5, truth, SimulationOptions(noise_deg=0.02, seed=7))
    segmentation = segment_joint_log(as_log(sim), ur5, SegmentOptions())[0]
    assert segmentation.contact == "plate"
    check_against_truth(segmentation, sim)


def test_ur5_plane_touched_twice_is_one_group(ur5):
    sweep = {"shoulder_pan_joint": [-0.2, 0.2], "wrist_1_joint": [-0.2, 0.2]}
    table = {"plane": {"normal": [0, 0, 1], "offset": 0.3}}
    truth = truth_from_dict(long_truth([ur5_episode(1.0, 7.0, 0.0, table, sweep),
                                        ur5_episode(9.0, 15.0, 0.6, table, sweep)],
                                       contact="probe"))
    sim = simulate(ur5, truth, SimulationOptions(noise_deg=0.02, seed=8))
    segmentation = next(s for s in segment_joint_log(as_log(sim), ur5) if s.contact == "probe")
    check_against_truth(segmentation, sim, ur5)
    assert [e.span.group for e in segmentation.episodes] == [0, 0]


# ------------------------------------------------------------------- truth-file validation
BASE = long_truth([puma_episode(1.0, 6.0, PUMA_STARTS[0]),
                   puma_episode(8.0, 13.0, PUMA_STARTS[1])])


def edited(change) -> dict[str, Any]:
    data = copy.deepcopy(BASE)
    change(data["sessions"][0])
    return data


@pytest.mark.parametrize(("change", "key", "words"), [
    (lambda s: s["episodes"][0].update(until=3), "sessions[0].episodes[0].until", "unknown key"),
    (lambda s: s["episodes"][0].update(end=0.5), "sessions[0].episodes[0].end", "after start"),
    (lambda s: s["episodes"][1].update(start=6.5), "sessions[0].episodes[1].start",
     "no room for the 0.5 s approach"),
    (lambda s: s["episodes"][0].update(start=0.2), "sessions[0].episodes[0].start",
     "after the log start"),
    (lambda s: s["episodes"][0].update(slip={"at": 7.0, "shift": [0, 0, 0.01]}),
     "sessions[0].episodes[0].slip.at", "inside the episode"),
    (lambda s: s["episodes"][0].update(slip={"at": 3.0}), "sessions[0].episodes[0].slip",
     "missing required key 'shift'"),
    (lambda s: s.update(episodes=[]), "sessions[0].episodes", "non-empty list"),
    (lambda s: s.update(duration=10.0), "sessions[0].duration", "before the last release"),
    (lambda s: s.update(approach=-1), "sessions[0].approach", "must not be negative"),
    (lambda s: s.update(motion={}), "sessions[0].motion", "per episode"),
])
def test_bad_episode_keys_name_the_key(change, key, words):
    with pytest.raises(GeometryError) as info:
        truth_from_dict(edited(change))
    assert key in str(info.value) and words in str(info.value)


def test_approach_without_episodes_is_refused():
    with pytest.raises(GeometryError, match=r"sessions\[0\].approach: only for a session with"):
        truth_from_dict({"lcest": 1, "sessions": [{
            "environment": {"touch": {}}, "approach": 1.0,
            "motion": {"start": {"joint2": 0.3}, "sweep": {"joint2": [-0.1, 0.1]}}}]})


def test_slip_needs_an_environment_point(puma, tmp_path):
    path = tmp_path / "probe.yaml"
    path.write_text("lcest: 1\nrobot: puma560\ncontacts:\n  - {name: probe, link: link6, shape: "
                    "{type: point, point: [0, 0, 0.1]}, environment: plane}\n")
    geometry = load_geometry(path)
    episode = {"start": 1.0, "end": 5.0, "slip": {"at": 3.0, "shift": [0, 0, 0.01]},
               "environment": {"touch": {"normal": [0, 0, 1]}},
               "motion": {"start": {"joint2": 0.785, "joint3": 3.14, "joint5": 0.785},
                          "sweep": {"joint1": [-0.2, 0.2]}, "solve": ["joint2"]}}
    truth = truth_from_dict(long_truth([episode], contact="probe"))
    with pytest.raises(GeometryError, match="a slip moves an environment point"):
        simulate(geometry, truth)
