"""``--follow`` uses the efficient (weighted) closed form: its final answer is batch's weighted one.

Follow feeds the same accumulator as batch (`lcest.estimate.feed_accumulator`), so each weighting
epoch's samples are weighted at the running estimate from the samples before it, exactly as batch
weighs them (`lcest.linear.WEIGHT_EPOCH`, made small here so that a 3000-sample session spans six
epochs and the updates fall inside epochs).  Sessions: the PUMA forearm edge against a point (the
sample logs' session c) and, on
the UR5 (example-robot-data), a probe against a plane.  Both directions: follow's answer lies
within 0.05 std of batch's weighted one, and batch's unweighted answer does not (so an unweighted
follow would fail the same test).
"""

from __future__ import annotations

import io
from pathlib import Path

import numpy as np
import pytest
import yaml
from lcest.formats.writers import write_log

import lcest.linear
from lcest.estimate import EstimateOptions, estimate_log
from lcest.follow import FollowOptions, FollowUpdate, follow
from lcest.geometry import load_geometry
from lcest.simulate import SimulationOptions, simulate, truth_from_dict

SAMPLE_LOGS = Path(__file__).resolve().parents[1] / "sample_logs"
SAMPLES = 3000
EPOCH = 500
TOLERANCE = 0.05  # in the weighted estimate's std, per axis or parameter

UR5_START = {"shoulder_pan_joint": 0.0, "shoulder_lift_joint": -1.2, "elbow_joint": 1.5,
             "wrist_1_joint": -1.9, "wrist_2_joint": -1.57, "wrist_3_joint": 0.0}


def _ur5_plane(example_robot_data: Path) -> tuple[str, dict[str, object]]:
    urdf = example_robot_data / "ur_description/urdf/ur5_robot.urdf"
    geometry = (f"lcest: 1\nrobot: {urdf}\ncontacts:\n  - name: c\n    link: tool0\n"
                "    shape: {type: point, point: [0, 0, 0.12]}\n    environment: plane\n")
    session = {"name": "s", "contact": "c", "environment": {"touch": {"normal": [0.0, 0.0, 1.0]}},
               "motion": {"start": UR5_START,
                          "sweep": {"shoulder_pan_joint": [-0.3, 0.3],
                                    "wrist_1_joint": [-0.3, 0.3], "wrist_2_joint": [-0.3, 0.3]},
                          "solve": ["shoulder_lift_joint"], "cycles": 2}}
    return geometry, session


@pytest.fixture(scope="module", params=["puma_edge", "ur5_plane"])
def session_log(request: pytest.FixtureRequest, tmp_path_factory: pytest.TempPathFactory,
                example_robot_data: Path) -> tuple[object, Path, str]:
    folder = tmp_path_factory.mktemp(request.param)
    if request.param == "puma_edge":  # the sample logs' session c
        text = (SAMPLE_LOGS / "puma_true.yaml").read_text()
        truth_file = yaml.safe_load((SAMPLE_LOGS / "puma_truth.yaml").read_text())
        session = next(s for s in truth_file["sessions"] if s["name"] == "c")
        session = {k: v for k, v in session.items() if k != "logs"}
        contact, noise = "forearm_edge", 0.05
    else:
        (text, session), contact, noise = _ur5_plane(example_robot_data), "c", 0.05
    (folder / "geometry.yaml").write_text(text)
    geometry = load_geometry(folder / "geometry.yaml")
    truth = session if "sessions" in session else {"lcest": 1, "sessions": [session]}
    sim = simulate(geometry, truth_from_dict(truth),
                   SimulationOptions(samples=SAMPLES, noise_deg=noise, seed=17))
    path = folder / "log.csv"
    write_log(path, sim.stamps_ns, sim.joint_names, sim.position, format="csv")
    return geometry, path, contact


def _off(estimate: object, reference: object) -> np.ndarray:
    """How far ``estimate`` is from ``reference``, in ``reference``'s std: a point per world
    axis; a plane by its normal's turn (over the smaller tilt std: the tilts' axes are the
    plane's own) and its offset."""
    std = reference.std  # type: ignore[attr-defined]
    if reference.position is not None:  # type: ignore[attr-defined]
        return np.abs(estimate.position - reference.position) / std  # type: ignore[attr-defined,no-any-return]
    (normal, offset), (normal_0, offset_0) = estimate.plane, reference.plane  # type: ignore[attr-defined]
    return np.array([np.linalg.norm(normal - normal_0) / min(std[0], std[1]),
                     abs(offset - offset_0) / std[2]])


def test_follow_ends_at_the_weighted_batch_estimate(session_log: tuple[object, Path, str],
                                                   monkeypatch: pytest.MonkeyPatch) -> None:
    geometry, path, contact = session_log
    monkeypatch.setattr(lcest.linear, "WEIGHT_EPOCH", EPOCH)
    updates: list[FollowUpdate] = []
    result = follow("-", geometry, FollowOptions(contact=contact, every_n=777),  # type: ignore[arg-type]
                    updates.append, stdin=io.BytesIO(path.read_bytes()))
    online = result.estimate.contacts[0]
    weighted = estimate_log(path, geometry, EstimateOptions(contact=contact)).contacts[0]  # type: ignore[arg-type]
    plain = estimate_log(path, geometry,  # type: ignore[arg-type]
                         EstimateOptions(contact=contact, weighted=False)).contacts[0]
    assert online.identifiable and weighted.identifiable
    assert result.final.samples == SAMPLES and len(updates) == SAMPLES // 777 + 1
    # the efficient closed form in both, with its Cramer-Rao bound (in the JSON lines too)
    assert online.crlb_std is not None and weighted.crlb_std is not None
    assert plain.crlb_std is None
    np.testing.assert_allclose(online.crlb_std, weighted.crlb_std, rtol=1e-6)
    line = updates[-1].to_json()["contacts"][0]
    np.testing.assert_allclose(line["crlb_std"], online.crlb_std, rtol=1e-12)
    online_off = _off(online, weighted)
    plain_off = _off(plain, weighted)
    assert np.all(online_off < TOLERANCE), online_off
    np.testing.assert_allclose(online.std, weighted.std, rtol=1e-6)
    # an unweighted follow would fail the test above: the plain answer is further off (measured
    # 0.09 std on the PUMA edge's z, 0.5 and 0.8 std on the UR5 plane's normal and offset)
    assert np.max(plain_off) > TOLERANCE, plain_off



def test_frequent_updates_weigh_the_first_epoch_afresh_only_as_it_doubles(
        session_log: tuple[object, Path, str], monkeypatch: pytest.MonkeyPatch,
        tmp_path: Path) -> None:
    """A follow's updates inside the first weighting epoch (here the whole log) used to weigh
    every pending sample afresh each time: quadratic in the samples.  Now new samples join the
    last weighing and the epoch is weighed afresh as the samples double (and at the end), so
    the final answer is still batch's; the updates between stay close to batch on the same
    samples."""
    geometry, path, contact = session_log
    calls: list[int] = []
    original = lcest.linear.LinearAccumulator._weigh_first_epoch

    def counting(self: lcest.linear.LinearAccumulator) -> object:
        calls.append(self.count)
        return original(self)

    monkeypatch.setattr(lcest.linear.LinearAccumulator, "_weigh_first_epoch", counting)
    updates: list[FollowUpdate] = []
    result = follow("-", geometry, FollowOptions(contact=contact, every_n=100),  # type: ignore[arg-type]
                    updates.append, stdin=io.BytesIO(path.read_bytes()))
    assert len(updates) == SAMPLES // 100 + 1
    # afresh at 100, 200, 400, ..., 2400 samples and at the end: 7 or 8, not one per update
    assert 5 <= len(calls) <= 9, calls
    online = result.estimate.contacts[0]
    weighted = estimate_log(path, geometry, EstimateOptions(contact=contact)).contacts[0]  # type: ignore[arg-type]
    assert online.crlb_std is not None and weighted.crlb_std is not None
    np.testing.assert_allclose(online.crlb_std, weighted.crlb_std, rtol=1e-9)
    assert np.all(_off(online, weighted) < 1e-6)
    # between weighings: the bound of the samples so far within 2 % of batch's on them
    text = path.read_text().splitlines()
    for update in updates[9:-1:5]:
        prefix = tmp_path / f"prefix_{update.samples}.csv"
        prefix.write_text("\n".join(text[:update.samples + 1]) + "\n")
        batch = estimate_log(prefix, geometry, EstimateOptions(contact=contact)).contacts[0]  # type: ignore[arg-type]
        seen = update.contacts[0].estimate
        assert seen is not None and seen.crlb_std is not None and batch.crlb_std is not None
        np.testing.assert_allclose(seen.crlb_std, batch.crlb_std, rtol=0.02)
