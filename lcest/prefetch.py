"""Run an iterator one step ahead in a background thread (overlap reading with computing).

`Prefetched` hands out the items of an iterator in the same order, while a background thread
already produces the next ones (at most ``depth`` waiting), so a consumer that spends its time
in numpy (which releases the GIL) overlaps with a producer that spends its time reading and
decompressing a log.  The items are the iterator's own objects: what the consumer computes from
them is bit-identical to the serial loop.  An exception in the producer is raised in the consumer
at the point in the sequence where it happened; when the consumer stops early (an exception, a
``break``), the producer is told to stop and its iterator is closed in its own thread.
"""

from __future__ import annotations

import queue
import threading
from collections.abc import Iterator
from typing import TypeVar, cast

T = TypeVar("T")

#: How long a blocked producer waits between checks whether the consumer has stopped.
_POLL_S = 0.05


class _End:
    """The producer finished (``error`` None) or failed with ``error``."""

    def __init__(self, error: BaseException | None) -> None:
        self.error = error


class Prefetched(Iterator[T]):
    """The items of ``items``, in order, produced ahead in a daemon thread started at once.

    At most ``depth`` (>= 1) items wait in the queue, one more is being produced and one is with
    the consumer.  Use it as a context manager (or call `close`) so an early stop ends the thread
    and closes ``items``; the thread starts in the constructor, so work the consumer does before
    its first ``next`` (loading a robot model) overlaps with producing the first item.
    """

    def __init__(self, items: Iterator[T], depth: int = 1, *, name: str = "lcest-prefetch"
                 ) -> None:
        if depth < 1:
            raise ValueError(f"depth must be at least 1, got {depth}")
        self._items = items
        self._ready: queue.Queue[T | _End] = queue.Queue(maxsize=depth)
        self._stop = threading.Event()
        self._done = False
        self._worker = threading.Thread(target=self._produce, name=name, daemon=True)
        self._worker.start()

    def _put(self, item: T | _End) -> bool:
        """Queue ``item``; False if the consumer stopped first."""
        while not self._stop.is_set():
            try:
                self._ready.put(item, timeout=_POLL_S)
                return True
            except queue.Full:
                continue
        return False

    def _produce(self) -> None:
        try:
            for item in self._items:
                if not self._put(item):
                    return
        except BaseException as exc:  # handed to the consumer, raised there
            self._put(_End(exc))
            return
        finally:
            close = getattr(self._items, "close", None)
            if close is not None:
                close()
        self._put(_End(None))

    def __next__(self) -> T:
        if self._done:
            raise StopIteration
        item = self._ready.get()
        if isinstance(item, _End):
            self.close()
            if item.error is not None:
                raise item.error
            raise StopIteration
        return cast(T, item)

    def close(self) -> None:
        """Stop the producer (after the item it is producing) and wait for it to finish."""
        self._done = True
        self._stop.set()
        self._worker.join()

    def __enter__(self) -> Prefetched[T]:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
