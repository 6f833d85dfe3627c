"""Per-log work on a ``dask.distributed`` scheduler (``--dask ADDRESS``), in input order.

``dask[distributed]`` is an optional extra (``pip install 'lcest[dask]'``), imported only here
and only when a scheduler address is given.  The workers must be able to import lcest and read
the logs and geometry files by the paths given (a shared file system, or the same paths on every
worker).
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Iterator, Sequence
from typing import Any, TypeVar

from lcest.errors import LcestError, MessagePart, Setting, Spelling, current_spelling, use_spelling

log = logging.getLogger(__name__)

T = TypeVar("T")
R = TypeVar("R")

#: Seconds to wait for the scheduler before giving up with a clear error.
CONNECT_TIMEOUT_S = 10.0

MISSING_EXTRA: tuple[MessagePart, ...] = (
    Setting("dask"), " needs dask.distributed, which is not installed; install it with "
    "pip install 'lcest[dask]'"
)


def _client(address: str) -> Any:
    """A ``distributed.Client`` connected to ``address``; `LcestError` when it cannot be."""
    try:
        from distributed import Client
    except ImportError:
        raise LcestError(None, MISSING_EXTRA) from None
    try:
        _probe(address)
        return Client(address, timeout=CONNECT_TIMEOUT_S, set_as_default=False)
    except (OSError, TimeoutError, ValueError, TypeError) as exc:
        raise LcestError(
            address, f"cannot connect to the dask scheduler ({exc}); is it running?"
        ) from None


def _probe(address: str) -> None:
    """Open and close a plain TCP connection to a ``tcp://`` scheduler first.

    A ``Client`` that fails to connect lingers and, when collected, spends another 20 s trying
    to close and prints a traceback; a refused or unresolvable address is better caught here.
    """
    import socket

    from distributed.comm.addressing import parse_address, parse_host_port

    scheme, location = parse_address(address)
    if scheme != "tcp":
        return
    host, port = parse_host_port(location)
    with socket.create_connection((host, port), timeout=CONNECT_TIMEOUT_S):
        pass


def dask_map(
    func: Callable[..., R], items: Sequence[T], address: str, **shared: Any
) -> Iterator[R]:
    """``func(item, **shared)`` of every item, run on the scheduler at ``address``, yielded in
    input order.

    ``shared`` values (a geometry, options) are sent to every worker once (``scatter`` with
    broadcast), not once per task.  Every item is submitted at once (the scheduler balances them
    over its workers); results come back one by one in input order, each released once yielded.
    An exception raised by ``func`` on a worker is raised here (lcest's per-log tasks return
    error records instead).
    """
    client = _client(address)
    try:
        log.info("dask: %d tasks on %s (%d workers)", len(items), address,
                 len(client.scheduler_info().get("workers", {})))
        # scatter a one-item list: a bare list or dict would be scattered item by item
        scattered = {
            key: client.scatter([value], broadcast=True, hash=False)[0]
            for key, value in shared.items()
        }
        # the workers' warnings name settings as this process does (a CLI: its flags)
        futures = client.map(_spelled, list(items), pure=False, task=func,
                             spelling=current_spelling(), **scattered)
        for future in futures:
            result = future.result()
            future.release()
            yield result
    finally:
        client.close()


def _spelled(item: T, *, task: Callable[..., R], spelling: Spelling, **shared: Any) -> R:
    """``task(item, **shared)`` on a worker that spells settings as the submitting process does
    (set for the worker process: its tasks all come from lcest with the same spelling)."""
    use_spelling(spelling)
    return task(item, **shared)


def ordered_map(
    func: Callable[..., R], items: Sequence[T], address: str | None, **shared: Any
) -> Iterator[R]:
    """``func(item, **shared)`` per item in input order: here when ``address`` is None, else on
    the dask scheduler there (`dask_map`)."""
    if address is None:
        return (func(item, **shared) for item in items)
    return dask_map(func, items, address, **shared)
