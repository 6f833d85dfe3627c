"""Normalisation: every fix is applied and counted, nothing usable is silently lost."""

from __future__ import annotations

import numpy as np
import pytest

from lcest.errors import LogReadError
from lcest.jointlog import JointBatch, LogSource, column_extremes, normalise

T0 = 1_700_000_000_000_000_000  # header stamps of zero mean "unset"
SOURCE = LogSource(path="test.bag", format="rosbag1", topic="/joint_states")


def batch(names, stamps, positions, log_ns=None, velocity=None):
    stamps = np.asarray(stamps, dtype=np.int64) + T0
    return JointBatch(
        names=tuple(names),
        header_ns=stamps,
        log_ns=stamps + 5 if log_ns is None else np.asarray(log_ns, dtype=np.int64),
        position=np.asarray(positions, dtype=np.float64),
        velocity=None if velocity is None else np.asarray(velocity, dtype=np.float64),
    )


def test_single_batch_passes_through_exactly():
    rng = np.random.default_rng(1)
    pos = rng.normal(size=(50, 3))
    out = normalise([batch("abc", np.arange(50) * 10, pos)], SOURCE)
    assert out.joint_names == ("a", "b", "c")
    np.testing.assert_array_equal(out.position, pos)
    np.testing.assert_array_equal(out.stamps_ns, T0 + np.arange(50) * 10)
    assert out.time_source == "header"
    assert out.warnings == ()
    assert out.velocity is None


def test_reordered_names_are_mapped_by_name():
    first = batch("ab", [0, 20], [[1.0, 2.0], [1.1, 2.1]])
    second = batch("ba", [10], [[2.05, 1.05]])
    out = normalise([first, second], SOURCE)
    assert out.joint_names == ("a", "b")
    np.testing.assert_array_equal(out.stamps_ns - T0, [0, 10, 20])
    np.testing.assert_array_equal(out.column("a"), [1.0, 1.05, 1.1])
    # logged in stamp order (log time 5, 15, 25): a name-order change is not an out-of-order
    # sample (issue 14, section 7)
    assert out.counts.out_of_order == 0 and not out.warnings


def test_out_of_order_sorted_and_duplicates_counted():
    pos = [[0.0], [2.0], [1.0], [1.0], [3.0], [3.5]]
    out = normalise([batch("a", [0, 20, 10, 10, 30, 30], pos)], SOURCE)
    np.testing.assert_array_equal(out.stamps_ns - T0, [0, 10, 20, 30])
    np.testing.assert_array_equal(out.column("a"), [0.0, 1.0, 2.0, 3.0])
    assert out.counts.out_of_order == 1  # one descent: 20 -> 10
    assert out.counts.duplicates == 1
    assert out.counts.conflicting_duplicates == 1
    assert any("duplicate" in w for w in out.warnings)


def test_non_finite_rows_dropped_and_counted():
    pos = [[0.0, 1.0], [np.nan, 1.0], [0.2, np.inf], [0.3, 1.0]]
    out = normalise([batch("ab", [0, 1, 2, 3], pos)], SOURCE)
    np.testing.assert_array_equal(out.stamps_ns - T0, [0, 3])
    assert out.counts.non_finite == 2


def test_all_non_finite_is_an_error_naming_the_file():
    with pytest.raises(LogReadError, match=r"test.bag: .*no finite samples"):
        normalise([batch("a", [0, 1], [[np.nan], [np.inf]])], SOURCE)


def test_zero_header_stamps_fall_back_to_log_time():
    out = normalise([batch("a", [-T0] * 3, [[1.0], [2.0], [3.0]], log_ns=[7, 8, 9])], SOURCE)
    assert out.time_source == "log"
    np.testing.assert_array_equal(out.stamps_ns, [7, 8, 9])
    assert out.counts.zero_stamps == 3


def test_header_time_source_refuses_all_zero_stamps():
    with pytest.raises(LogReadError, match='use time_source="log"'):
        normalise([batch("a", [-T0, -T0], [[1.0], [2.0]], log_ns=[1, 2])], SOURCE,
                  time_source="header")


def test_log_time_source_on_request():
    out = normalise([batch("a", [100, 200], [[1.0], [2.0]], log_ns=[5, 6])], SOURCE,
                    time_source="log")
    np.testing.assert_array_equal(out.stamps_ns, [5, 6])
    assert out.time_source == "log"


def test_partial_name_lists_merged_by_interpolation():
    # Publisher 1 sends arm joints at even stamps, publisher 2 the gripper at odd stamps; both are
    # linear in time, so interpolation onto the union of stamps is exact.
    t1 = np.arange(0, 100, 10)
    t2 = np.arange(5, 100, 10)
    arm = np.column_stack([t1 * 0.01, t1 * -0.02])
    grip = (t2 * 0.003)[:, None]
    out = normalise([batch("ab", t1, arm), batch("g", t2, grip)], SOURCE)
    assert out.joint_names == ("a", "b", "g")
    rel = out.stamps_ns - T0
    assert rel[0] == 5 and rel[-1] == 90
    np.testing.assert_allclose(out.column("a"), rel * 0.01, atol=1e-9)
    np.testing.assert_allclose(out.column("g"), rel * 0.003, atol=1e-9)
    assert out.counts.merged_messages == 20  # every message of both publishers
    assert any("partial joint lists" in w for w in out.warnings)


def test_degrees_converted():
    out = normalise([batch("a", [0, 1], [[180.0], [90.0]])], SOURCE, angle_unit="deg")
    np.testing.assert_allclose(out.column("a"), [np.pi, np.pi / 2])


def test_empty_velocity_gives_none_and_partial_velocity_kept():
    out = normalise([batch("a", [0, 1], [[1.0], [2.0]], velocity=[[np.nan], [np.nan]])], SOURCE)
    assert out.velocity is None
    out = normalise([batch("a", [0, 1], [[1.0], [2.0]], velocity=[[0.5], [np.nan]])], SOURCE)
    assert out.velocity is not None and out.velocity[0, 0] == 0.5


def test_window_and_take():
    out = normalise([batch("a", np.arange(10) * 1_000_000_000, np.arange(10.0)[:, None])], SOURCE)
    win = out.window(2.0, 4.5)
    np.testing.assert_array_equal(win.column("a"), [2.0, 3.0, 4.0])
    assert out.rate_hz == pytest.approx(1.0)


def test_partial_merge_interpolates_across_the_pi_seam_and_ignores_nan():
    t1 = np.array([0, 10, 20, 30])
    wheel = np.array([[3.0], [3.1], [-3.1], [-3.0]])  # continuous joint crossing +-pi
    t2 = np.array([5, 15, 25])
    other = np.array([[1.0], [np.nan], [3.0]])
    out = normalise([batch("w", t1, wheel), batch("o", t2, other)], SOURCE)
    rel = (out.stamps_ns - T0).tolist()
    assert rel == [5, 10, 15, 20, 25]
    w = out.column("w")
    # at 15 the wheel is half way from 3.1 to -3.1 the short way round: at +-pi, not at 0
    assert abs(abs(w[rel.index(15)]) - np.pi) < 1e-9
    # the NaN at 15 is skipped: joint o interpolates between its finite neighbours
    np.testing.assert_allclose(out.column("o"), [1.0, 1.5, 2.0, 2.5, 3.0])


@pytest.mark.parametrize("rows", [0, 1, 63, 64, 65, 1000, 65536 + 17])
def test_column_extremes_equal_numpy_min_max(rows: int) -> None:
    values = np.random.default_rng(rows).normal(size=(rows, 6)) * 10.0
    if rows == 0:
        values = np.zeros((1, 6))
    if rows > 100:
        values[rows // 3, 2] = np.nan  # NaN propagates, as in numpy's min and max
        values[-1, 4] = 1e9  # an extreme in the tail past the last full block
    low, high = column_extremes(values)
    np.testing.assert_array_equal(low, values.min(axis=0))
    np.testing.assert_array_equal(high, values.max(axis=0))
