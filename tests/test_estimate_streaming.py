"""`estimate_log` streams linear contacts chunk by chunk: identical to the whole-log estimate on a
log of one chunk, equal to 1e-9 m over many chunks, same windows, warnings, verdicts and errors."""

from __future__ import annotations

from pathlib import Path

import lcest.formats
import numpy as np
import pytest
from lcest.formats import ReadOptions, read_log
from lcest.formats.writers import write_log

from lcest.errors import GeometryError, LcestError
from lcest.estimate import (
    EstimateOptions,
    estimate_joint_log,
    estimate_log,
    load_window,
    motion_note,
    motion_note_from_ranges,
)
from lcest.geometry import Geometry, load_geometry
from lcest.results import LogEstimate

SAMPLES = Path(__file__).resolve().parents[1] / "sample_logs"
LOGS = ["puma_ref.csv", "puma_ref.bag", "puma_ref_ros2", "puma_b.bag", "puma_c_ros2",
        "puma_d.csv", "puma_e.mcap"]


@pytest.fixture(scope="module")
def geometry() -> Geometry:
    return load_geometry(SAMPLES / "puma_true.yaml")


def whole_log_estimate(path: Path | str, geometry: Geometry,
                       options: EstimateOptions | None = None) -> LogEstimate:
    """What `estimate_log` computed before it streamed: read everything, then solve."""
    options = options or EstimateOptions()
    result = estimate_joint_log(load_window(path, options), geometry, options)
    return LogEstimate(log=str(path), topic=result.topic, samples_used=result.samples_used,
                       contacts=result.contacts, warnings=result.warnings)


@pytest.mark.parametrize("name", LOGS)
def test_a_log_of_one_chunk_gives_the_identical_report(name: str, geometry: Geometry) -> None:
    path = SAMPLES / name
    assert estimate_log(path, geometry).to_json() == whole_log_estimate(path, geometry).to_json()


@pytest.mark.parametrize("name", LOGS)
def test_many_chunks_equal_the_whole_log_estimate(name: str, geometry: Geometry) -> None:
    path = SAMPLES / name
    whole = whole_log_estimate(path, geometry)
    streamed = estimate_log(path, geometry, chunk_messages=97)  # 13 chunks of the 1200 samples
    assert streamed.samples_used == whole.samples_used
    assert streamed.warnings == whole.warnings and streamed.topic == whole.topic
    for ours, theirs in zip(streamed.contacts, whole.contacts, strict=True):
        assert ours.position is not None and theirs.position is not None
        np.testing.assert_allclose(ours.position, theirs.position, rtol=0, atol=1e-9)
        np.testing.assert_allclose(ours.covariance, theirs.covariance, rtol=1e-6, atol=1e-18)
        assert ours.identifiable == theirs.identifiable
        assert ours.identifiability == theirs.identifiability


def test_the_stream_goes_through_the_chunks(geometry: Geometry,
                                            monkeypatch: pytest.MonkeyPatch) -> None:
    """The estimate really is fed chunk by chunk, never from one whole read."""
    sizes: list[int] = []
    real = lcest.formats.iter_log_chunks

    def spy(*args: object, **kwargs: object):  # type: ignore[no-untyped-def]
        for chunk in real(*args, **kwargs):  # type: ignore[arg-type]
            sizes.append(len(chunk))
            yield chunk

    def refuse(*args: object, **kwargs: object) -> None:
        raise AssertionError("the streaming path must not read the whole log")

    monkeypatch.setattr(lcest.formats, "iter_log_chunks", spy)
    monkeypatch.setattr("lcest.estimate.read_log", refuse)
    result = estimate_log(SAMPLES / "puma_e.mcap", geometry, chunk_messages=500)
    assert sizes == [500, 500, 200] and result.samples_used == 1200


def test_windows_are_measured_from_the_first_sample(geometry: Geometry) -> None:
    path = SAMPLES / "puma_ref.csv"
    for start, end in ((None, 5.0), (2.5, None), (1.234, 7.89), (3.0, 3.04)):
        options = EstimateOptions(start_s=start, end_s=end)
        whole = whole_log_estimate(path, geometry, options)
        streamed = estimate_log(path, geometry, options, chunk_messages=50)
        assert streamed.samples_used == whole.samples_used
        one_chunk = estimate_log(path, geometry, options)
        assert one_chunk.to_json() == whole.to_json()
        if whole.contacts[0].identifiable:
            assert streamed.contacts[0].position is not None
            assert whole.contacts[0].position is not None
            np.testing.assert_allclose(streamed.contacts[0].position,
                                       whole.contacts[0].position, rtol=0, atol=1e-9)


def test_an_empty_window_is_the_same_error(geometry: Geometry) -> None:
    path = SAMPLES / "puma_ref.csv"
    options = EstimateOptions(start_s=100.0, end_s=200.0)
    with pytest.raises(LcestError) as whole:
        load_window(path, options)
    with pytest.raises(LcestError) as streamed:
        estimate_log(path, geometry, options, chunk_messages=100)
    assert str(streamed.value) == str(whole.value)
    assert "the log spans 0 to 11.990 s" in str(streamed.value)


def _rest_log(tmp_path: Path) -> Path:
    """The robot at rest: the first sample of puma_ref with 1e-5 rad of noise (seeded)."""
    sample = read_log(SAMPLES / "puma_ref.csv")
    rng = np.random.default_rng(7)
    n = 600
    position = sample.position[:1] + rng.normal(scale=1e-5, size=(n, sample.position.shape[1]))
    stamps = sample.stamps_ns[0] + np.arange(n, dtype=np.int64) * 10_000_000
    return write_log(tmp_path / "rest.mcap", stamps, sample.joint_names, position,
                     format="mcap")


def test_a_robot_at_rest_is_not_identifiable_in_both_paths(tmp_path: Path,
                                                            geometry: Geometry) -> None:
    path = _rest_log(tmp_path)
    whole = whole_log_estimate(path, geometry)
    streamed = estimate_log(path, geometry, chunk_messages=64)
    contact = streamed.contacts[0]
    assert not contact.identifiable and not whole.contacts[0].identifiable
    assert contact.identifiability == whole.contacts[0].identifiability
    np.testing.assert_array_equal(np.isinf(contact.std), np.isinf(whole.contacts[0].std))


def test_motion_note_from_running_ranges_equals_the_whole_log_note(tmp_path: Path,
                                                                   geometry: Geometry) -> None:
    """Per-joint min/max over chunks give `motion_note` exactly what the whole log gives it."""
    contact = geometry.contacts[0]
    for path in (_rest_log(tmp_path), SAMPLES / "puma_ref.csv"):
        chunks = list(lcest.formats.iter_log_chunks(path, chunk_messages=70))
        low = np.min([c.position.min(axis=0) for c in chunks], axis=0)
        high = np.max([c.position.max(axis=0) for c in chunks], axis=0)
        ranges = {name: float(high[i] - low[i]) for i, name in enumerate(chunks[0].joint_names)}
        whole_note = motion_note(read_log(path), geometry, contact)
        assert motion_note_from_ranges(ranges, geometry, contact) == whole_note
    assert whole_note is None  # puma_ref moves
    assert motion_note(read_log(_rest_log(tmp_path)), geometry, contact) is not None


def test_cross_chunk_disorder_is_dropped_and_reported(tmp_path: Path,
                                                      geometry: Geometry) -> None:
    sample = read_log(SAMPLES / "puma_ref.csv")
    stamps = sample.stamps_ns.copy()
    stamps[150] = stamps[20]  # belongs 130 samples earlier: chunk 0 is already summed
    # CSV: the stamp is the file's only clock, so the late row is read where it stands.
    path = write_log(tmp_path / "late.csv", stamps, sample.joint_names, sample.position,
                     format="csv")
    streamed = estimate_log(path, geometry, chunk_messages=100)
    assert streamed.samples_used == 1199
    assert any("not newer than the end of the previous chunk" in w for w in streamed.warnings)
    # The same samples, solved whole, give the same point.
    kept = np.delete(np.arange(1200), 150)
    clean = write_log(tmp_path / "clean.csv", stamps[kept], sample.joint_names,
                      sample.position[kept], format="csv")
    whole = whole_log_estimate(clean, geometry)
    assert streamed.contacts[0].position is not None and whole.contacts[0].position is not None
    np.testing.assert_allclose(streamed.contacts[0].position, whole.contacts[0].position,
                               rtol=0, atol=1e-9)


def test_logs_needing_the_whole_read_fall_back(tmp_path: Path, geometry: Geometry) -> None:
    """Zero header stamps found after chunks were summed: the estimate starts over whole."""
    sample = read_log(SAMPLES / "puma_ref.csv")
    rows = ["%time,field.header.stamp," + ",".join(f"field.name{i}" for i in range(6)) + ","
            + ",".join(f"field.position{i}" for i in range(6))]
    for i, (stamp, values) in enumerate(zip(sample.stamps_ns.tolist(), sample.position)):
        header = 0 if i == 1000 else stamp
        rows.append(f"{stamp + 3000},{header}," + ",".join(sample.joint_names) + ","
                    + ",".join(repr(float(v)) for v in values))
    path = tmp_path / "echo.csv"
    path.write_text("\n".join(rows) + "\n")
    streamed = estimate_log(path, geometry, chunk_messages=100)
    whole = whole_log_estimate(path, geometry)
    assert streamed.to_json() == whole.to_json()
    assert any("header stamps were zero" in w for w in streamed.warnings)


def test_nonlinear_or_robust_estimates_read_the_whole_log(geometry: Geometry,
                                                          monkeypatch: pytest.MonkeyPatch) -> None:
    def refuse(*args: object, **kwargs: object) -> None:
        raise AssertionError("only the plain linear estimate streams")

    monkeypatch.setattr(lcest.formats, "iter_log_chunks", refuse)
    path = SAMPLES / "puma_ref.csv"
    for options in (EstimateOptions(loss="huber"), EstimateOptions(keep_residuals=True)):
        result = estimate_log(path, geometry, options, chunk_messages=10)
        assert result.to_json() == whole_log_estimate(path, geometry, options).to_json()


def test_errors_are_those_of_the_whole_log_path(tmp_path: Path, geometry: Geometry) -> None:
    path = SAMPLES / "puma_ref.csv"
    with pytest.raises(GeometryError) as unknown:
        estimate_log(path, geometry, EstimateOptions(contact="nope"), chunk_messages=10)
    assert "nope" in str(unknown.value)
    bag = SAMPLES / "puma_ref.bag"
    bad_topic = EstimateOptions(read=ReadOptions(topic="/nope"))
    with pytest.raises(LcestError) as whole:
        load_window(bag, bad_topic)
    with pytest.raises(LcestError) as streamed:
        estimate_log(bag, geometry, bad_topic, chunk_messages=10)
    assert str(streamed.value) == str(whole.value)
    sample = read_log(path)
    # joint 3 moves link 3: a log without it cannot be estimated (joints 4-6 are not needed)
    partial = write_log(tmp_path / "two.mcap", sample.stamps_ns, sample.joint_names[:2],
                        sample.position[:, :2], format="mcap")
    with pytest.raises(LcestError) as whole:
        whole_log_estimate(partial, geometry)
    with pytest.raises(LcestError) as streamed:
        estimate_log(partial, geometry, chunk_messages=10)
    assert str(streamed.value) == str(whole.value) and "lacks model joint" in str(whole.value)
    with pytest.raises(LcestError) as whole:
        whole_log_estimate(path, geometry, EstimateOptions(sigma=-1.0))
    with pytest.raises(LcestError) as streamed:
        estimate_log(path, geometry, EstimateOptions(sigma=-1.0), chunk_messages=10)
    assert str(streamed.value) == str(whole.value)


def test_chunks_of_the_pose_block_size_give_the_identical_report(tmp_path: Path,
                                                                 geometry: Geometry) -> None:
    """With the default chunk size (`CHUNK_SAMPLES`, also the pose block size) a long clean log
    is summed in the same pose blocks as the whole-log estimate: identical, not just close."""
    from lcest.formats import CHUNK_SAMPLES

    sample = read_log(SAMPLES / "puma_ref.csv")
    repeats = -(-(2 * CHUNK_SAMPLES + 1000) // len(sample))
    position = np.tile(sample.position, (repeats, 1))
    stamps = sample.stamps_ns[0] + np.arange(len(position), dtype=np.int64) * 10_000_000
    path = write_log(tmp_path / "long.mcap", stamps, sample.joint_names, position, format="mcap")
    streamed = estimate_log(path, geometry)
    assert streamed.samples_used == len(position) > 2 * CHUNK_SAMPLES
    assert streamed.to_json() == whole_log_estimate(path, geometry).to_json()
