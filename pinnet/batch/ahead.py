"""Work on the next frames while the current one is used.

    for item, result in ahead(frames, describe_frame, workers=2):
        value = result.result()          # the value, or fn's exception raised here

``ahead`` yields each item with a finished :class:`concurrent.futures.Future`, in the order of
``items``, keeping up to ``workers`` calls of ``fn`` running at once in threads (``workers <=
1``: one after the other in the caller's thread, nothing started ahead). At most ``workers``
results wait beyond the one being used, so memory stays bounded on long sequences.

Why threads: a batch tool's frames are independent until they reach the database, and PinNet's
``describe`` is many small torch kernels that release the GIL but gain little from a second
intra-op thread; two scans described side by side, each on one thread, finish in about half
the time of one after the other on two threads (docs/BENCHMARKS.md, "Two scans at once"). The
outputs are those of the sequential run: each frame's work is the same call, only its start
is earlier.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Callable, Iterable, Iterator
from concurrent.futures import Future, ThreadPoolExecutor
from typing import TypeVar

__all__ = ["ahead"]

T = TypeVar("T")
R = TypeVar("R")


def _done(fn: Callable[[T], R], item: T) -> Future:
    future: Future = Future()
    try:
        future.set_result(fn(item))
    except Exception as exc:  # noqa: BLE001 - handed to the caller, as a pool's future would
        future.set_exception(exc)
    return future


def ahead(items: Iterable[T], fn: Callable[[T], R], workers: int) -> Iterator[tuple[T, Future]]:
    """(item, finished future of ``fn(item)``) in order, ``workers`` calls at once (module docstring)."""
    if workers <= 1:
        for item in items:
            yield item, _done(fn, item)
        return
    pending: deque[tuple[T, Future]] = deque()
    with ThreadPoolExecutor(max_workers=workers, thread_name_prefix="ahead") as pool:
        try:
            for item in items:
                pending.append((item, pool.submit(fn, item)))
                if len(pending) > workers:
                    item0, future = pending.popleft()
                    future.exception()           # wait; the caller gets value or exception
                    yield item0, future
            while pending:
                item0, future = pending.popleft()
                future.exception()
                yield item0, future
        finally:                                 # the caller stopped early: drop what has not started
            for _, future in pending:
                future.cancel()
