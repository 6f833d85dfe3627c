"""lcest.follow: online estimates equal batch estimates; partial input waits; bad streams fail."""

from __future__ import annotations

import io
import itertools
import math
import os
import threading
import time

import numpy as np
import pytest
from lcest.formats.incremental import CsvIncremental, McapIncremental
from lcest.formats.writers import write_log

from lcest.errors import LogReadError, ModelError, SolverError
from lcest.estimate import estimate_joint_log, estimate_log
from lcest.follow import (
    FollowOptions,
    FollowUpdate,
    OnlineEstimator,
    _FileFeed,
    follow,
)
from lcest.geometry import load_geometry
from lcest.jointlog import JointLog, LogSource
from lcest.simulate import SimulationOptions, simulate, truth_from_dict

SAMPLES = 3000
NOISE_DEG = 0.05
LINEAR = ("forearm_edge", "forearm_face", "probe")


@pytest.fixture(scope="module")
def geometry_text(forearm_edge_geometry, forearm_face_and_probe):
    """The forearm edge and face against points and the wrist probe against a plane."""
    return forearm_edge_geometry + forearm_face_and_probe


@pytest.fixture(scope="module")
def geometry(tmp_path_factory, geometry_text):
    folder = tmp_path_factory.mktemp("follow_geometry")
    (folder / "geometry.yaml").write_text(geometry_text)
    return load_geometry(folder / "geometry.yaml")


@pytest.fixture(scope="module")
def simulated(geometry, forearm_edge_sweep):
    return simulate(geometry, truth_from_dict(forearm_edge_sweep),
                    SimulationOptions(samples=SAMPLES, noise_deg=NOISE_DEG, seed=3))


@pytest.fixture(scope="module")
def logs(tmp_path_factory, simulated):
    """The simulated sweep as a wide CSV and a bare mcap file (the writers' own output)."""
    folder = tmp_path_factory.mktemp("follow_logs")
    out = {}
    for fmt in ("csv", "mcap"):
        path = folder / f"sweep.{fmt}"
        write_log(path, simulated.stamps_ns, simulated.joint_names, simulated.position,
                  format=fmt)
        out[fmt] = path
    return out


def _options(**kwargs) -> FollowOptions:
    kwargs.setdefault("timeout_s", 0.2)
    kwargs.setdefault("poll_s", 0.01)
    return FollowOptions(**kwargs)


def _assert_same(online, batch):
    """The same contact: positions to 1e-9 m, figures from cancelling sums to 1e-6 relative.

    Chunked and one-shot sums differ in rounding only; the covariance and the std come from the
    meat ``c - 2 p.b + p.S.p`` whose terms cancel to the residual size, so they keep fewer digits.
    When the contact is not identifiable the position is whatever rounding makes of a near-zero
    eigenvalue: then only the verdict, the eigenvalues and which stds are infinite are compared.
    """
    assert online.name == batch.name
    assert online.samples_used == batch.samples_used
    assert online.identifiable == batch.identifiable
    assert online.identifiability == batch.identifiability
    # finished the one way (lcest.estimate.finish_accumulator): the misfit test too
    assert (online.fit is None) == (batch.fit is None)
    if batch.fit is not None:
        assert online.fit.consistent == batch.fit.consistent
        assert online.fit.pairs == batch.fit.pairs
        assert online.fit.statistic == pytest.approx(batch.fit.statistic, rel=1e-6, abs=1e-9)
    np.testing.assert_allclose(online.eigenvalues, batch.eigenvalues, rtol=1e-9, atol=1e-15)
    determined = np.isfinite(batch.std)
    np.testing.assert_array_equal(np.isfinite(online.std), determined)
    if not batch.identifiable:
        return  # e.g. a robot at rest: the figures are rounding noise of a near-singular matrix
    if batch.position is not None:
        np.testing.assert_allclose(online.position, batch.position, rtol=0, atol=1e-9)
    if batch.plane is not None:
        np.testing.assert_allclose(online.plane[0], batch.plane[0], rtol=0, atol=1e-9)
        assert online.plane[1] == pytest.approx(batch.plane[1], abs=1e-9)
    if batch.link_point is not None:
        np.testing.assert_allclose(online.link_point, batch.link_point, rtol=0, atol=1e-9)
    np.testing.assert_allclose(online.std, batch.std, rtol=1e-6, atol=0)
    np.testing.assert_allclose(online.covariance, batch.covariance, rtol=1e-6, atol=1e-20)
    assert online.rms_residual == pytest.approx(batch.rms_residual, rel=1e-6)
    assert online.sigma == pytest.approx(batch.sigma, rel=1e-6)
    # the errors-in-variables correction: the same, from the same reservoir
    assert online.bias_corrected == batch.bias_corrected
    assert online.bias_note == batch.bias_note
    if batch.bias is not None:
        np.testing.assert_allclose(online.bias, batch.bias, rtol=0, atol=1e-9)
        np.testing.assert_allclose(online.bias_std, batch.bias_std, rtol=1e-6, atol=1e-15)
        assert online.joint_noise == pytest.approx(batch.joint_noise, rel=1e-6)


# ----------------------------------------------------------------------------------------------
# Incremental equals batch


@pytest.mark.parametrize("fmt", ["csv", "mcap"])
@pytest.mark.parametrize("contact", LINEAR)
def test_final_estimate_equals_batch_estimate(geometry, logs, fmt, contact):
    path = logs[fmt]
    updates: list[FollowUpdate] = []
    result = follow(path, geometry, _options(contact=contact, every_n=997), updates.append)
    batch = estimate_log(path, geometry, _batch_options(contact))
    assert result.final.samples == SAMPLES
    assert result.stopped == ("end" if fmt == "mcap" else "timeout")
    _assert_same(result.estimate.contacts[0], batch.contacts[0])
    # The edge is corrected (the simulation has joint noise); the plane cannot be, nor the face,
    # which this sweep does not make identifiable.
    assert batch.contacts[0].bias_corrected is (contact == "forearm_edge")
    # One update every 997 samples, then the final one.
    assert [u.samples for u in updates] == [997, 1994, 2991, SAMPLES]
    assert [u.final for u in updates] == [False, False, False, True]
    assert updates[-1].time_s == pytest.approx(int(SIMULATED_LAST_NS(path)) * 1e-9, abs=1e-6)


def _batch_options(contact):
    from lcest.estimate import EstimateOptions

    return EstimateOptions(contact=contact)  # with the errors-in-variables correction


def SIMULATED_LAST_NS(path):  # noqa: N802 - reads like the constant it stands for
    from lcest.formats import read_log

    return read_log(path).stamps_ns[-1]


def test_intermediate_updates_equal_batch_on_the_samples_so_far(geometry, logs, simulated):
    updates: list[FollowUpdate] = []
    stream = io.BytesIO(logs["csv"].read_bytes())
    follow("-", geometry, FollowOptions(contact="forearm_edge", every_n=700), updates.append,
           stdin=stream)
    assert [u.samples for u in updates] == [700, 1400, 2100, 2800, SAMPLES]
    # The bias is recomputed when the samples double (and at the end), carried over otherwise.
    assert [u.contacts[0].bias_samples for u in updates] == [700, 1400, 1400, 2800, SAMPLES]
    for update in updates:
        head = _joint_log(simulated, update.samples)
        batch = estimate_joint_log(head, geometry, _batch_options("forearm_edge")).contacts[0]
        online = update.contacts[0].estimate
        assert online.bias_corrected and batch.bias_corrected
        if not update.bias_carried:
            _assert_same(online, batch)
            continue
        # Carried over from 1400 to 2100 samples while the sweep widens (the bias shrinks to a
        # sixth): the carried correction stays a small fraction of a std from the recomputed one.
        assert "carried over from 1400 samples" in online.bias_note
        assert np.all(np.abs(online.position - batch.position) < 0.1 * batch.std)
        np.testing.assert_allclose(online.std, batch.std, rtol=0.02)
        assert np.all(np.abs(online.bias - batch.bias) <= 0.1 * np.abs(batch.bias) + 0.02 * batch.std)


def test_carried_bias_of_the_same_samples_is_the_recomputed_one(geometry, simulated):
    """Carrying a bias over to the samples it was computed from changes nothing: the carry
    (per-sample means, the current normal matrix, the moved link point) is exact."""
    online = OnlineEstimator(geometry, [geometry.contact("forearm_edge")])
    online.add(simulated.joint_names, simulated.stamps_ns[:1800], simulated.position[:1800])
    fresh = online.estimates(strict=True, fresh=True)
    carried = online.estimates(strict=True)  # not due: 0 samples since the recomputation
    for a, b in zip(carried, fresh):
        assert a.bias_samples == b.bias_samples == 1800
        assert b.estimate.bias_corrected and a.estimate.bias_corrected
        assert "carried over from 1800 samples" in a.estimate.bias_note
        np.testing.assert_allclose(a.estimate.position, b.estimate.position, rtol=0, atol=1e-12)
        np.testing.assert_allclose(a.estimate.link_point, b.estimate.link_point, atol=1e-12)
        np.testing.assert_allclose(a.estimate.bias, b.estimate.bias, rtol=1e-9, atol=1e-15)
        np.testing.assert_allclose(a.estimate.covariance, b.estimate.covariance, rtol=1e-9,
                                   atol=1e-22)
        np.testing.assert_allclose(a.estimate.std, b.estimate.std, rtol=1e-9)
        assert a.estimate.weak_std == pytest.approx(b.estimate.weak_std, rel=1e-9)


def test_bias_recomputation_schedule(geometry, logs, monkeypatch):
    """Recomputed when the samples double or grow by BIAS_REFRESH_SAMPLES, and at the end."""
    import lcest.follow

    monkeypatch.setattr(lcest.follow, "BIAS_REFRESH_SAMPLES", 600)
    updates: list[FollowUpdate] = []
    follow("-", geometry, FollowOptions(contact="forearm_edge", every_n=400), updates.append,
           stdin=io.BytesIO(logs["csv"].read_bytes()))
    assert [u.samples for u in updates] == [400, 800, 1200, 1600, 2000, 2400, 2800, SAMPLES]
    assert [u.contacts[0].bias_samples for u in updates] == [
        400, 800, 800, 1600, 1600, 2400, 2400, SAMPLES
    ]
    assert [u.bias_carried for u in updates] == [False, False, True, False, True, False, True,
                                                 False]


def _joint_log(simulated, n):
    return JointLog(stamps_ns=simulated.stamps_ns[:n], joint_names=simulated.joint_names,
                    position=simulated.position[:n], velocity=None, effort=None,
                    source=LogSource("sim", "csv"))


class _Trickle(io.RawIOBase):
    """A pipe that hands out its bytes in random small pieces (lines split anywhere)."""

    def __init__(self, data: bytes, seed: int, largest: int = 3000) -> None:
        self._data = data
        self._pos = 0
        self._rng = np.random.default_rng(seed)
        self._largest = largest

    def readable(self) -> bool:
        return True

    def read1(self, size: int = -1) -> bytes:
        step = int(self._rng.integers(1, self._largest))
        piece = self._data[self._pos : self._pos + min(step, size if size > 0 else step)]
        self._pos += len(piece)
        return piece


def test_read_sizes_do_not_change_any_update(geometry, logs):
    data = logs["csv"].read_bytes()
    whole: list[FollowUpdate] = []
    pieces: list[FollowUpdate] = []
    options = FollowOptions(every_n=450)
    follow("-", geometry, options, whole.append, stdin=io.BytesIO(data))
    follow("-", geometry, options, pieces.append, stdin=_Trickle(data, seed=5))
    assert [u.samples for u in pieces] == [u.samples for u in whole]
    for a, b in zip(pieces, whole):
        assert a.time_s == b.time_s
        for ca, cb in zip(a.contacts, b.contacts):
            _assert_same(ca.estimate, cb.estimate)


def test_mcap_records_split_anywhere_wait_for_the_rest(geometry, logs):
    data = logs["mcap"].read_bytes()
    whole = McapIncremental("x.mcap", None)
    batches_whole = whole.feed(data)
    assert whole.finished
    parser = McapIncremental("x.mcap", None)
    got = []
    for start in range(0, len(data), 777):
        got.extend(parser.feed(data[start : start + 777]))
    assert parser.finished
    stamps = np.concatenate([b.header_ns for b in got])
    np.testing.assert_array_equal(stamps, np.concatenate([b.header_ns for b in batches_whole]))
    np.testing.assert_array_equal(np.concatenate([b.position for b in got]),
                                  np.concatenate([b.position for b in batches_whole]))
    assert stamps.size == SAMPLES


# ----------------------------------------------------------------------------------------------
# Partial lines, cadence, stop rules


def test_partial_last_line_waits_for_its_newline():
    parser = CsvIncremental("log.csv")
    first = parser.feed(b"time,joint1\n1.000000001,0.25\n2.0,0.")
    assert len(first) == 1 and first[0].log_ns.tolist() == [1_000_000_001]
    assert parser.pending_bytes == len(b"2.0,0.")
    second = parser.feed(b"75\n")
    assert second[0].log_ns.tolist() == [2_000_000_000]
    assert second[0].position.tolist() == [[0.75]]  # not 0.0: the line was completed first
    assert parser.feed(b"3.0,1.5") == []
    last = parser.finish()  # EOF completes a line without newline
    assert last[0].position.tolist() == [[1.5]]


def test_header_split_across_reads_and_crlf():
    parser = CsvIncremental("log.csv")
    assert parser.feed(b"ti") == []
    assert parser.feed(b"me,jo") == []
    got = parser.feed(b"int1\r\n0.5,1\r\n0.6,2\r")
    assert [b.position.tolist() for b in got] == [[[1.0]]]
    got = parser.feed(b"\n")
    assert got[0].position.tolist() == [[2.0]]


def test_bad_row_names_its_line():
    parser = CsvIncremental("log.csv")
    parser.feed(b"time,joint1,joint2\n1.0,0.1,0.2\n")
    with pytest.raises(LogReadError, match=r"log\.csv: line 3: 2 cells but the header has 3"):
        parser.feed(b"2.0,0.1\n")
    parser = CsvIncremental("log.csv")
    parser.feed(b"time,joint1\n1.0,0.1\n")
    with pytest.raises(LogReadError, match=r"line 3, column 'joint1': 'abc' is not a number"):
        parser.feed(b"2.0,abc\n")


def test_every_s_updates_at_the_first_sample_past_each_step(geometry, logs, simulated):
    period_s = (simulated.stamps_ns[1] - simulated.stamps_ns[0]) * 1e-9
    assert period_s == pytest.approx(0.01)
    updates: list[FollowUpdate] = []
    follow("-", geometry, FollowOptions(contact="forearm_edge", every_s=7.5), updates.append,
           stdin=io.BytesIO(logs["csv"].read_bytes()))
    # Samples at t0 + 0.01 i: t0 + 7.5 s is sample 750, so 751 samples are in that update.
    assert [u.samples for u in updates] == [751, 1501, 2251, SAMPLES]
    t0 = simulated.stamps_ns[0] * 1e-9
    assert updates[0].time_s - t0 == pytest.approx(7.5, abs=1e-6)


def test_until_std_stops_at_the_first_update_that_meets_it(geometry, logs, simulated):
    every = 100
    updates: list[FollowUpdate] = []
    follow("-", geometry, FollowOptions(contact="forearm_edge", every_n=every), updates.append,
           stdin=io.BytesIO(logs["csv"].read_bytes()))
    worst = [float(np.max(u.contacts[0].estimate.std)) for u in updates]
    # Pick a target the (corrected) std reaches half-way through the sweep.
    target = worst[len(worst) // 2]
    stopped: list[FollowUpdate] = []
    result = follow("-", geometry,
                    FollowOptions(contact="forearm_edge", every_n=every, until_std=target),
                    stopped.append, stdin=io.BytesIO(logs["csv"].read_bytes()))
    assert result.reached_target and result.stopped == "target"
    assert result.final.samples < SAMPLES
    assert stopped[-1].final and not any(u.final for u in stopped[:-1])
    assert [u.samples for u in stopped] == [every * (i + 1) for i in range(len(stopped))]
    # It stops at the first update that meets the target: every earlier one printed a larger
    # std, the stopping one a recomputed (not carried-over) correction that meets it.
    assert all(max(u.contacts[0].estimate.std) > target for u in stopped[:-1])
    assert max(result.final.contacts[0].estimate.std) <= target
    assert not result.final.bias_carried
    # The stopping estimate is the batch estimate of the samples seen so far.
    batch = estimate_joint_log(_joint_log(simulated, result.final.samples), geometry,
                               _batch_options("forearm_edge"))
    _assert_same(result.estimate.contacts[0], batch.contacts[0])
    # It is right: within 4 sigma of the simulated truth on every axis.
    estimate = result.estimate.contacts[0]
    error = np.abs(estimate.position - simulated.environment.point)
    assert (error < 4 * estimate.std).all(), (error, estimate.std)


def test_stream_that_ends_before_the_target_is_reported(geometry, logs):
    result = follow("-", geometry,
                    FollowOptions(contact="forearm_edge", every_n=500, until_std=1e-7),
                    stdin=io.BytesIO(logs["csv"].read_bytes()))
    assert result.stopped == "eof" and not result.reached_target
    assert result.final.samples == SAMPLES and result.final.final


def test_timeout_ends_a_file_that_stops_growing(geometry, logs, tmp_path):
    path = tmp_path / "growing.csv"
    path.write_bytes(logs["csv"].read_bytes())
    begin = time.monotonic()
    result = follow(path, geometry, FollowOptions(contact="forearm_edge", timeout_s=0.3,
                                                  poll_s=0.02))
    waited = time.monotonic() - begin
    assert result.stopped == "timeout" and result.final.samples == SAMPLES
    assert 0.3 <= waited < 5.0


def test_follows_a_file_while_it_is_written(geometry, logs, tmp_path):
    """Lines arrive in pieces, some split mid-number; the answer is the batch answer."""
    data = logs["csv"].read_bytes()
    path = tmp_path / "live.csv"
    path.write_bytes(b"")
    cuts = [0, 100, 20_000, 20_007, 150_000, 333_333, len(data)]

    def writer() -> None:
        with path.open("ab") as handle:
            for lo, hi in itertools.pairwise(cuts):
                handle.write(data[lo:hi])
                handle.flush()
                time.sleep(0.05)

    thread = threading.Thread(target=writer)
    thread.start()
    try:
        result = follow(path, geometry, FollowOptions(contact="forearm_edge", timeout_s=1.0,
                                                      poll_s=0.01))
    finally:
        thread.join()
    batch = estimate_log(logs["csv"], geometry, _batch_options("forearm_edge"))
    _assert_same(result.estimate.contacts[0], batch.contacts[0])


# ----------------------------------------------------------------------------------------------
# What the stream does wrong


def test_out_of_order_duplicate_and_nan_rows_are_dropped_and_counted(geometry, simulated):
    n = 1200
    stamps = simulated.stamps_ns[:n].copy()
    position = simulated.position[:n].copy()
    order = np.arange(n)
    order[[500, 501]] = order[[501, 500]]  # one swapped pair: 500 arrives after 501
    rows = [(stamps[i], position[i]) for i in order]
    rows.insert(800, rows[799])  # exact duplicate
    rows.insert(900, (rows[899][0], rows[899][1] + 0.01))  # same stamp, other values
    bad = rows[1000][1].copy()
    bad[1] = np.nan
    rows[1000] = (rows[1000][0], bad)
    text = ["time," + ",".join(simulated.joint_names)]
    text += [f"{t // 10**9}.{t % 10**9:09d}," + ",".join(repr(float(v)) for v in p) for t, p in rows]
    result = follow("-", geometry, FollowOptions(contact="forearm_edge"),
                    stdin=io.BytesIO(("\n".join(text) + "\n").encode()))
    dropped = result.final.dropped
    assert (dropped.stale_across_chunks, dropped.non_finite, dropped.zero_stamps) == (3, 1, 0)
    kept = np.ones(n, dtype=bool)
    kept[[500, 1000 - 2]] = False  # the late row of the swap; the NaN row (two rows were added)
    expected = estimate_joint_log(_joint_log_rows(simulated, kept), geometry,
                                  _batch_options("forearm_edge"))
    _assert_same(result.estimate.contacts[0], expected.contacts[0])


def _joint_log_rows(simulated, keep):
    n = keep.size
    return JointLog(stamps_ns=simulated.stamps_ns[:n][keep], joint_names=simulated.joint_names,
                    position=simulated.position[:n][keep], velocity=None, effort=None,
                    source=LogSource("sim", "csv"))


def test_robot_at_rest_is_not_identifiable_as_in_batch(geometry, simulated):
    rng = np.random.default_rng(11)
    n = 400
    position = np.repeat(simulated.position[:1], n, axis=0) + rng.normal(0, 1e-5, (n, 6))
    rest = JointLog(stamps_ns=simulated.stamps_ns[:n], joint_names=simulated.joint_names,
                    position=position, velocity=None, effort=None, source=LogSource("r", "csv"))
    online = OnlineEstimator(geometry, [geometry.contact("forearm_edge")])
    online.add(rest.joint_names, rest.stamps_ns[:150], rest.position[:150])
    online.add(rest.joint_names, rest.stamps_ns[150:], rest.position[150:])
    estimate = online.estimates(strict=True)[0].estimate
    batch = estimate_joint_log(rest, geometry, _batch_options("forearm_edge")).contacts[0]
    assert not batch.identifiable
    _assert_same(estimate, batch)


def test_too_few_samples_is_a_note_then_an_error(geometry, simulated):
    online = OnlineEstimator(geometry, [geometry.contact("forearm_edge")])
    online.add(simulated.joint_names, simulated.stamps_ns[:2], simulated.position[:2])
    update = online.estimates(strict=False)[0]
    assert update.estimate is None and "at least 4" in update.note
    assert update.to_json() == {"name": "forearm_edge", "std": None, "crlb_std": None,
                                "identifiable": False,
                                "bias": None, "bias_corrected": False, "bias_samples": None,
                                "bias_note": "no estimate yet", "note": update.note}
    with pytest.raises(SolverError, match="forearm_edge"):
        online.estimates(strict=True)


def test_nonlinear_contacts_are_refused(logs, tmp_path, geometry_text, forearm_capsule):
    (tmp_path / "capsule.yaml").write_text(geometry_text + forearm_capsule)
    geometry = load_geometry(tmp_path / "capsule.yaml")
    with pytest.raises(SolverError, match=r"forearm_capsule \(capsule against point\)"):
        follow(logs["csv"], geometry, _options())  # all contacts: the capsule is among them
    with pytest.raises(SolverError, match="closed-form solution"):
        follow(logs["csv"], geometry, _options(contact="forearm_capsule"))
    # Linear contacts of the same file can be followed.
    assert follow(logs["csv"], geometry, _options(contact="probe")).final.samples == SAMPLES


def test_joint_names_that_change_mid_stream_are_an_error(geometry, simulated):
    online = OnlineEstimator(geometry, [geometry.contact("forearm_edge")])
    names = simulated.joint_names
    online.add(names, simulated.stamps_ns[:5], simulated.position[:5])
    renamed = (*names[:5], "gripper")
    with pytest.raises(LogReadError, match=r"joint names changed .* to .*gripper"):
        online.add(renamed, simulated.stamps_ns[5:9], simulated.position[5:9])


def test_missing_model_joint_is_named(geometry):
    stream = io.BytesIO(b"time,joint1,joint2\n1.0,0.1,0.2\n2.0,0.1,0.2\n")
    with pytest.raises(ModelError, match=r"<stdin>: the log lacks model joint\(s\) joint3"):
        follow("-", geometry, FollowOptions(), stdin=stream)


def test_empty_stream_is_an_error(geometry):
    with pytest.raises(LogReadError, match="no joint samples arrived before the end of the input"):
        follow("-", geometry, FollowOptions(), stdin=io.BytesIO(b"time,joint1\n"))


def test_finished_log_of_another_format_is_refused(geometry, simulated, tmp_path):
    bag = tmp_path / "sweep.bag"
    write_log(bag, simulated.stamps_ns[:10], simulated.joint_names, simulated.position[:10],
              format="bag")
    with pytest.raises(LogReadError, match=r"is a rosbag1 log; follow reads a growing CSV"):
        follow(bag, geometry, _options())
    with pytest.raises(LogReadError, match="is a folder"):
        follow(tmp_path, geometry, _options())
    with pytest.raises(LogReadError, match="no such file"):
        follow(tmp_path / "absent.csv", geometry, _options())


def test_mcap_topic_choice(geometry, simulated, tmp_path):
    path = tmp_path / "topic.mcap"
    write_log(path, simulated.stamps_ns[:50], simulated.joint_names, simulated.position[:50],
              format="mcap", topic="/arm/joint_states")
    result = follow(path, geometry, _options(contact="forearm_edge", topic="/arm/joint_states"))
    assert result.final.samples == 50 and result.estimate.topic == "/arm/joint_states"
    with pytest.raises(LogReadError, match=r"no joint samples arrived .*topics: /arm/joint_states"):
        follow(path, geometry, _options(contact="forearm_edge", topic="/other"))


# ----------------------------------------------------------------------------------------------
# The writer truncating or replacing the file


def test_truncation_rewrite_and_replacement_are_errors(tmp_path):
    path = tmp_path / "log.csv"
    path.write_bytes(b"time,joint1\n1.0,0.1\n2.0,0.2\n")
    feed = _FileFeed(path)
    assert feed.read(0) == b"time,joint1\n1.0,0.1\n2.0,0.2\n"
    assert feed.read(0) == b""
    with path.open("r+b") as handle:
        handle.truncate(12)
    with pytest.raises(LogReadError, match=r"log\.csv: the file shrank from 28 to 12 bytes"):
        feed.read(0)
    feed.close()

    path.write_bytes(b"time,joint1\n1.0,0.1\n")
    feed = _FileFeed(path)
    feed.read(0)
    with path.open("r+b") as handle:  # truncated and written again, longer than before
        handle.write(b"time,joint9\n5.0,0.5\n6.0,0.6\n")
    with pytest.raises(LogReadError, match="rewritten while being followed"):
        feed.read(0)
    feed.close()

    path.write_bytes(b"time,joint1\n1.0,0.1\n2.0,0.2\n")
    feed = _FileFeed(path)
    feed.read(0)
    with path.open("r+b") as handle:  # same header, new rows, already past our offset
        handle.write(b"time,joint1\n7.0,0.7\n8.0,0.8\n9.0,0.9\n")
    with pytest.raises(LogReadError, match="rewritten while being followed"):
        feed.read(0)
    feed.close()

    feed = _FileFeed(path)
    feed.read(0)
    replacement = tmp_path / "new.csv"
    replacement.write_bytes(b"time,joint1\n")
    os.replace(replacement, path)
    with pytest.raises(LogReadError, match="replaced by another one"):
        feed.read(0)
    feed.close()

    feed = _FileFeed(path)
    path.unlink()
    with pytest.raises(LogReadError, match="removed or renamed"):
        feed.read(0)
    feed.close()


def test_truncation_while_following_stops_with_an_error(geometry, logs, tmp_path):
    path = tmp_path / "rotating.csv"
    path.write_bytes(logs["csv"].read_bytes())

    def truncate() -> None:
        time.sleep(0.3)
        with path.open("r+b") as handle:
            handle.truncate(100)

    thread = threading.Thread(target=truncate)
    thread.start()
    try:
        with pytest.raises(LogReadError, match="shrank"):
            follow(path, geometry, FollowOptions(contact="forearm_edge", timeout_s=10,
                                                 poll_s=0.01))
    finally:
        thread.join()


# ----------------------------------------------------------------------------------------------
# Real third-party data


def test_rostopic_echo_export_follows_like_the_batch_reader(real_logs, tmp_path):
    """PlotJuggler's rostopic-echo CSV: header stamps, string columns, names per row."""
    geometry_file = tmp_path / "pj.yaml"
    geometry_file.write_text(
        "lcest: 1\nrobot: puma560\n"
        "joint_names: {joint_0: joint1, joint_1: joint2, joint_2: joint3, joint_3: joint4, "
        "joint_4: joint5, joint_5: joint6}\n"
        "contacts:\n  - name: tip\n    link: link6\n    shape: {type: point, point: [0, 0, 0.1]}\n"
        "    environment: point\n"
    )
    geometry = load_geometry(geometry_file)
    path = real_logs / "csv" / "plotjuggler_fake_joints.csv"
    batch = estimate_log(path, geometry, _batch_options(None))
    stream = _Trickle(path.read_bytes(), seed=2, largest=40_000)
    result = follow("-", geometry, FollowOptions(every_n=1000), stdin=stream)
    from lcest.formats import read_log

    joint_log = read_log(path)
    assert joint_log.counts.out_of_order == 0 and joint_log.counts.duplicates == 0
    assert result.final.samples == len(joint_log) == 2725
    assert result.final.dropped.stale_across_chunks == 0
    assert result.final.time_s == pytest.approx(joint_log.end_s, abs=1e-6)
    _assert_same(result.estimate.contacts[0], batch.contacts[0])


def test_update_json_layout(geometry, logs):
    updates: list[FollowUpdate] = []
    follow("-", geometry, FollowOptions(every_n=1500), updates.append,
           stdin=io.BytesIO(logs["csv"].read_bytes()))
    first, last = updates[0].to_json(), updates[-1].to_json()
    assert set(first) == {"time", "samples", "contacts", "final"}
    assert set(last) == {"time", "samples", "contacts", "final", "stopped", "dropped"}
    assert [c["name"] for c in first["contacts"]] == list(LINEAR)  # every contact of the file
    bias_keys = {"bias", "bias_corrected", "bias_samples", "bias_note"}
    for line in (first, last):
        edge, _face, probe = line["contacts"]
        assert set(edge) == {"name", "position", "std", "crlb_std", "identifiable"} | bias_keys
        assert set(probe) == {"name", "plane", "std", "crlb_std", "identifiable"} | bias_keys
        assert edge["bias_corrected"] is True and len(edge["bias"]) == 3
        assert probe["bias_corrected"] is False and probe["bias"] is None
        assert probe["bias_samples"] is None
        assert "not estimated for an environment plane" in probe["bias_note"]
    assert first["contacts"][0]["bias_samples"] == 1500
    assert last["contacts"][0]["bias_samples"] == SAMPLES
    assert len(edge["std"]) == 3 and all(math.isfinite(s) for s in edge["std"])
    assert last["stopped"] == "eof" and last["dropped"] == {"stale": 0, "non_finite": 0,
                                                            "zero_stamps": 0}



# ----------------------------------------------------------------------------------------------
# More of what writers do


def test_mcap_file_written_while_followed_ends_at_data_end(geometry, logs, tmp_path):
    """The bytes of a finished mcap appear in pieces cut mid-record, as a live writer's would."""
    data = logs["mcap"].read_bytes()
    path = tmp_path / "live.mcap"
    path.write_bytes(data[:5])  # not even the whole magic yet
    cuts = [5, 4000, 4003, len(data) // 2, len(data) - 30, len(data)]

    def writer() -> None:
        with path.open("ab") as handle:
            for lo, hi in itertools.pairwise(cuts):
                time.sleep(0.05)
                handle.write(data[lo:hi])
                handle.flush()

    thread = threading.Thread(target=writer)
    thread.start()
    try:
        result = follow(path, geometry, FollowOptions(contact="forearm_edge", timeout_s=5,
                                                      poll_s=0.01))
    finally:
        thread.join()
    assert result.stopped == "end"
    batch = estimate_log(logs["mcap"], geometry, _batch_options("forearm_edge"))
    _assert_same(result.estimate.contacts[0], batch.contacts[0])


def test_blank_and_comment_lines_are_skipped_with_true_line_numbers(geometry):
    parser = CsvIncremental("log.csv")
    assert parser.feed(b"# written by a logger\n\n") == []
    got = parser.feed(b"time,joint1\n" + b"\n" * 100 + b"1.0,0.5\n   \n2.0,0.75\n")
    assert np.concatenate([b.position for b in got]).tolist() == [[0.5], [0.75]]
    with pytest.raises(LogReadError, match="line 108: 1 cells but the header has 2"):
        parser.feed(b"\n3.0\n")


class _Interrupted(io.RawIOBase):
    """A pipe whose writer pauses after some data; the user presses Ctrl-C while we wait."""

    def __init__(self, data: bytes) -> None:
        self._data = data

    def readable(self) -> bool:
        return True

    def read1(self, size: int = -1) -> bytes:
        if self._data:
            data, self._data = self._data, b""
            return data
        raise KeyboardInterrupt


def test_ctrl_c_while_waiting_ends_with_the_final_update(geometry, logs):
    data = logs["csv"].read_bytes()
    updates: list[FollowUpdate] = []
    result = follow("-", geometry, FollowOptions(contact="forearm_edge", every_n=1000),
                    updates.append, stdin=_Interrupted(data[: len(data) // 2]))
    assert result.stopped == "interrupted" and updates[-1].final
    assert 0 < result.final.samples < SAMPLES


def test_rostopic_echo_time_source(geometry):
    names = ("joint1", "joint2", "joint3", "joint4", "joint5", "joint6")
    header = ["%time", "field.header.seq", "field.header.stamp", "field.header.frame_id"]
    header += [f"field.name{i}" for i in range(6)] + [f"field.position{i}" for i in range(6)]
    rows = []
    for i in range(50):
        values = [0.2 + 0.01 * i, 0.3, -1.9, 0.0, 0.0, 0.0]
        rows.append([str(5_000_000_000 + i * 10_000_000), str(i), str(1_000_000_000 + i * 10_000_000),
                     "", *names, *(repr(v) for v in values)])
    text = "\n".join(",".join(r) for r in [header, *rows]) + "\n"
    by_header = follow("-", geometry, FollowOptions(contact="forearm_edge"),
                       stdin=io.BytesIO(text.encode()))
    by_log = follow("-", geometry, FollowOptions(contact="forearm_edge", time_source="log"),
                    stdin=io.BytesIO(text.encode()))
    assert by_header.final.time_s == pytest.approx(1.49)
    assert by_log.final.time_s == pytest.approx(5.49)
    assert by_header.final.samples == by_log.final.samples == 50


def _json_mcap(path, simulated, n, joint_topics):
    """A JSON-encoded mcap: per sample i, a JointState message on each topic of
    ``joint_topics`` (topic -> first sample it sends), then a String message on /chatter."""
    import json

    from mcap.writer import Writer

    with path.open("wb") as handle:
        writer = Writer(handle, chunk_size=4096)
        writer.start()
        schema = writer.register_schema("sensor_msgs/msg/JointState", "jsonschema", b"{}")
        joints = {topic: writer.register_channel(topic, "json", schema) for topic in joint_topics}
        other_schema = writer.register_schema("std_msgs/msg/String", "jsonschema", b"{}")
        other = writer.register_channel("/chatter", "json", other_schema)
        for i in range(n):
            stamp = int(simulated.stamps_ns[i])
            message = {
                "header": {"stamp": {"sec": stamp // 10**9, "nanosec": stamp % 10**9}},
                "name": list(simulated.joint_names),
                "position": simulated.position[i].tolist(),
            }
            for topic, channel in joints.items():
                if i >= joint_topics[topic]:
                    writer.add_message(channel, stamp, json.dumps(message).encode(), stamp)
            writer.add_message(other, stamp, b'{"data": "hi"}', stamp)
        writer.finish()
    return path


def test_json_encoded_mcap_with_two_topics(geometry, simulated, tmp_path):
    """JSON JointState (the mcap reader's decoder), plus a second, non-joint topic to skip."""
    n = 300
    path = _json_mcap(tmp_path / "json.mcap", simulated, n, {"/joint_states": 0})
    result = follow(path, geometry, _options(contact="forearm_edge"))
    assert result.stopped == "end" and result.final.samples == n
    assert result.estimate.topic == "/joint_states"
    batch = estimate_log(path, geometry, _batch_options("forearm_edge"))
    _assert_same(result.estimate.contacts[0], batch.contacts[0])


def test_mcap_topic_choice_is_the_batch_readers(geometry, simulated, tmp_path):
    """Two JointState topics and a String topic: --follow chooses (or refuses) as `read_log`
    does, with the same words (`lcest.formats.base.choose_topic`)."""
    from lcest.formats import ReadOptions, read_log

    from lcest.errors import TopicError

    n = 60
    path = _json_mcap(tmp_path / "topics.mcap", simulated, n, {"/left": 0, "/right": 10})
    with pytest.raises(TopicError) as batch_error:
        read_log(path)
    with pytest.raises(TopicError) as follow_error:
        follow(path, geometry, _options(contact="forearm_edge"))
    assert "several JointState topics (/left, /right); pick one" in str(follow_error.value)
    assert str(follow_error.value) == str(batch_error.value)
    with pytest.raises(TopicError) as batch_error:
        read_log(path, ReadOptions(topic="/chatter"))
    with pytest.raises(TopicError) as follow_error:
        follow(path, geometry, _options(contact="forearm_edge", topic="/chatter"))
    words = "topic /chatter is std_msgs/msg/String, not sensor_msgs/JointState; JointState topics: "
    # a stream names the JointState topics seen so far: /right has not sent a message yet
    assert str(follow_error.value).endswith(words + "/left")
    assert str(batch_error.value).endswith(words + "/left, /right")
    result = follow(path, geometry, _options(contact="forearm_edge", topic="/right"))
    assert result.final.samples == n - 10 and result.estimate.topic == "/right"
