"""lcest.prefetch: the same items in the same order, errors where they happened, a bounded queue,
and a producer that stops and closes its source when the consumer stops early."""

from __future__ import annotations

import threading
from collections.abc import Iterator

import numpy as np
import pytest

from lcest.errors import LogReadError
from lcest.jointlog import column_extremes
from lcest.prefetch import Prefetched

#: A hang guard for waits on the producer thread, not a speed limit.
HANG_S = 30.0


class Source:
    """A generator of numbered arrays that records how far it got and whether it was closed."""

    def __init__(self, count: int, fail_at: int | None = None) -> None:
        self.count, self.fail_at = count, fail_at
        self.produced = 0
        self.closed = threading.Event()
        self.first = threading.Event()

    def __iter__(self) -> Iterator[np.ndarray]:
        try:
            for i in range(self.count):
                if i == self.fail_at:
                    raise LogReadError("log.mcap", f"chunk {i} is damaged")
                self.produced += 1
                self.first.set()
                yield np.full(4, float(i))
        finally:
            self.closed.set()


@pytest.mark.parametrize("depth", [1, 3])
def test_same_items_in_the_same_order(depth: int) -> None:
    source = Source(25)
    with Prefetched(iter(source), depth) as items:
        got = [item[0] for item in items]
    assert got == list(range(25))
    assert source.closed.is_set()


def test_producer_error_is_raised_after_the_items_before_it() -> None:
    source = Source(10, fail_at=6)
    got = []
    with pytest.raises(LogReadError, match="chunk 6 is damaged"), Prefetched(iter(source)) as items:
        for item in items:
            got.append(item[0])
    assert got == [0, 1, 2, 3, 4, 5]


def test_early_stop_ends_the_producer_and_closes_its_source() -> None:
    source = Source(1000)
    with Prefetched(iter(source), depth=2) as items:
        assert next(items)[0] == 0
        # The queue is bounded: the producer waits with at most depth items queued, one in its
        # hands and the one the consumer holds.
        assert source.first.wait(HANG_S)
    assert source.closed.wait(HANG_S)
    assert source.produced <= 1 + 2 + 1
    assert list(items) == []  # a closed prefetcher is exhausted


def test_producer_starts_before_the_first_next() -> None:
    source = Source(3)
    items = Prefetched(iter(source))
    try:
        assert source.first.wait(HANG_S)  # the first item was made without anyone asking
    finally:
        items.close()


def test_depth_must_be_positive() -> None:
    with pytest.raises(ValueError, match="depth must be at least 1"):
        Prefetched(iter(()), depth=0)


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
